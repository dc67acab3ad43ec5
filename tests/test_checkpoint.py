"""Checkpoints: exact resume after SIGKILL, Ctrl-C, extension, NaN stops, the checkpoint format."""

from __future__ import annotations

import asyncio
import gc
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
import types

import jax
import numpy as np
import pytest

from _runs import (TINY, assert_trees_bitwise_equal, cli_env, jaxsac_cmd, restore_tree, run_cli, shared_dir,
                   snapshot)
from jaxsac import checkpoint
from jaxsac.cli import load_run_config, main
from jaxsac.runlog import read_metrics
from jaxsac.train import make_train

# 4 updates per env step make the chunks after the first checkpoint long enough to be killed in.
EXACT = TINY + ["--updates-per-iteration", "4", "--checkpoint-every", "600"]
TOTAL = 3000


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    with shared_dir(tmp_path_factory, "jaxsac-checkpoint-tests") as root:
        return cli_env(root / "jax-cache")


@pytest.fixture(scope="module")
def whole(tmp_path_factory, env):
    """The reference: an uninterrupted run of TOTAL env steps, made once per session. Runs of
    the same config (and any total_steps with --buffer-size TOTAL) compile to the same program,
    which they then load from the compilation cache."""
    with shared_dir(tmp_path_factory, "jaxsac-checkpoint-tests") as root:
        run = root / "whole"
        if not (run / "checkpoints" / str(TOTAL)).is_dir():
            shutil.rmtree(run, ignore_errors=True)
            done = run_cli(["train", *EXACT, "--total-steps", TOTAL, "--out", run], env, root)
            assert done.returncode == 0, done.stderr
    return run


def _wait_for(predicate, proc, timeout=180.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert proc.poll() is None, f"jaxsac exited early with {proc.returncode}: {proc.stderr.read()}"
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def _rows(run_dir):
    strip = ("wall_time", "steps_per_second")
    return [{k: v for k, v in r.items() if k not in strip} for r in read_metrics(str(run_dir))]


def test_resume_after_sigkill_mid_chunk_is_bitwise_exact(tmp_path, env, whole):
    killed = tmp_path / "killed"
    proc = subprocess.Popen(jaxsac_cmd("train", *EXACT, "--total-steps", TOTAL, "--out", killed), env=env,
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Orbax renames a checkpoint into place only once it is complete.
    _wait_for(lambda: (killed / "checkpoints" / "600").is_dir(), proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    proc.stdout.close(), proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    saved = sorted(int(s) for s in os.listdir(killed / "checkpoints") if s.isdigit())
    assert saved and saved[-1] < TOTAL, saved  # killed before the end

    resumed = run_cli(["train", "--resume", killed], env, tmp_path)
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming {killed} at env step {saved[-1]:,} of {TOTAL:,}" in resumed.stderr

    a, meta_a = restore_tree(whole)
    b, meta_b = restore_tree(killed)
    assert meta_a["env_steps"] == meta_b["env_steps"] == TOTAL
    # Every leaf: parameters, targets, Adam states, alpha, buffer, env states, keys, counters.
    assert assert_trees_bitwise_equal(a, b) > 50
    # The metrics the killed run logged past its checkpoint were replaced by the replayed ones.
    assert _rows(killed) == _rows(whole)
    assert [r["env_steps"] for r in _rows(killed)] == list(range(100, TOTAL + 1, 100))


def test_extending_a_finished_run_equals_running_it_longer(tmp_path, env, whole):
    short = tmp_path / "short"
    # The short run's buffer has 1500 slots; resuming it to TOTAL steps grows it to TOTAL.
    # Both halves compile their programs side by side first: the result is the same.
    done = run_cli(["train", *EXACT, "--total-steps", TOTAL // 2, "--parallel-compile", "--out", short], env, tmp_path)
    assert done.returncode == 0, done.stderr
    extended = run_cli(["train", "--resume", short, "--total-steps", TOTAL, "--parallel-compile"], env, tmp_path)
    assert extended.returncode == 0, extended.stderr
    assert json.loads((short / "config.json").read_text())["total_steps"] == TOTAL
    assert_trees_bitwise_equal(restore_tree(whole)[0], restore_tree(short)[0])
    assert _rows(short) == _rows(whole)


def test_ctrl_c_finishes_the_chunk_saves_and_exits_zero(tmp_path, env):
    run = tmp_path / "run"
    args = ["train", *EXACT, "--total-steps", 10**6, "--buffer-size", TOTAL, "--out", run]
    proc = subprocess.Popen(jaxsac_cmd(*args), env=env, cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for(lambda: (run / "metrics.jsonl").exists() and (run / "metrics.jsonl").stat().st_size > 0, proc)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    assert f"checkpoint saved. Resume with: jaxsac train --resume {run}" in err
    last = read_metrics(str(run))[-1]["env_steps"]
    assert 100 <= last < 10**6
    tree, meta = restore_tree(run)
    assert meta["env_steps"] == last and int(tree["env_steps"][0]) == last
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(tree["agent"]["policy_params"]))


def test_a_nan_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    saved = {}
    original_save = checkpoint.Checkpointer.save

    def recording_save(self, state, meta=None):
        step = original_save(self, state, meta)
        saved[step] = snapshot(run / "checkpoints")
        return step

    monkeypatch.setattr(checkpoint.Checkpointer, "save", recording_save)
    # A learning rate of 1e38 overflows the first update, at env step 200; until then no
    # update runs and everything is finite.
    flags = [*TINY, "--learning-starts", "200", "--checkpoint-every", "100", "--lr", "1e38"]
    assert main(["train", *flags, "--total-steps", "600", "--out", str(run)]) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("jaxsac: error: ") and "Traceback" not in err
    assert "policy_loss is nan at env step 200 (seed 0)" in err
    assert f"the last good checkpoint (env step 100) is kept in {run / 'checkpoints'}" in err
    assert list(saved) == [100]  # the bad state was not saved ...
    assert snapshot(run / "checkpoints") == saved[100]  # ... and the good one is as it was written
    assert [r["env_steps"] for r in read_metrics(str(run))] == [100]
    tree, meta = restore_tree(run)
    assert meta["env_steps"] == 100
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(tree["agent"]))
    assert (run / "curves.png").exists()


def test_checkpointer_keeps_the_last_k_and_can_leave_the_buffer_out(tmp_path, whole):
    cfg = load_run_config(str(whole))
    trainer = make_train(cfg)
    template = checkpoint.abstract_state(trainer)
    with checkpoint.Checkpointer(str(whole / "checkpoints"), read_only=True) as reader:
        state, _ = reader.restore(template)
    with checkpoint.Checkpointer(str(tmp_path / "full"), keep=2) as full, \
            checkpoint.Checkpointer(str(tmp_path / "small"), keep=2, save_buffer=False) as small:
        for _ in range(3):
            state = state.replace(env_steps=state.env_steps + 100)
            full.save(state, {"wall_time": 1.5})
            small.save(state)
        expected = jax.tree.map(np.asarray, checkpoint.to_tree(state))
        assert full.steps() == small.steps() == [TOTAL + 200, TOTAL + 300]
        restored, meta = full.restore(template)
        assert meta["wall_time"] == 1.5 and meta["has_buffer"] and meta["env_steps"] == TOTAL + 300
        assert_trees_bitwise_equal(jax.tree.map(np.asarray, checkpoint.to_tree(restored)), expected)
        assert restored.key.dtype == state.key.dtype  # typed keys come back typed
        assert int(restored.buffer.size[0]) == TOTAL
        lean, meta = small.restore(template)
        assert not meta["has_buffer"] and int(lean.buffer.size[0]) == 0
        assert not np.asarray(lean.buffer.data.obs).any()
        expected.pop("buffer")
        lean_tree = jax.tree.map(np.asarray, checkpoint.to_tree(lean))
        lean_tree.pop("buffer")
        assert_trees_bitwise_equal(lean_tree, expected)
        with pytest.raises(checkpoint.CheckpointError, match=r"no checkpoint at env step 100 .*saved steps: "):
            full.restore(template, 100)
    size = {name: sum(f.stat().st_size for f in (tmp_path / name).rglob("*") if f.is_file()) for name in ("full", "small")}
    assert size["small"] < size["full"]


def test_grow_buffer_keeps_a_wrapped_ring_in_order():
    from jaxsac.buffer import ReplayBuffer
    from jaxsac.types import Transition

    example = Transition(*(np.zeros(s, np.float32) for s in ((2,), (1,), (), (2,), ())))
    buf = ReplayBuffer.create(4, example)
    for t in range(6):  # slots now hold steps 4, 5, 2, 3 with the oldest at position 2
        buf = buf.add(jax.tree.map(lambda x: np.full((1, *x.shape), t, np.float32), example))
    grown = checkpoint.grow_buffer(jax.tree.map(lambda x: x[None], buf), 7)
    assert grown.capacity == 7
    np.testing.assert_array_equal(grown.data.reward[0], [2, 3, 4, 5, 0, 0, 0])
    assert int(grown.size[0]) == 4 and int(grown.position[0]) == 4


def test_a_restore_silences_only_the_stray_reads_report(monkeypatch):
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", seen.append)

    def damaged():
        raise ValueError("OUT_OF_RANGE:\n bad  chunk")

    with pytest.raises(checkpoint.DamagedCheckpoint) as error:
        checkpoint.orbax_restore("checkpoint x/300 cannot be restored", damaged)
    assert str(error.value) == "checkpoint x/300 cannot be restored (ValueError: OUT_OF_RANGE: bad chunk)"
    hook = sys.unraisablehook
    assert checkpoint.orbax_restore("again", lambda step, args: (step, args), 300, args="a") == (300, "a")
    assert sys.unraisablehook is hook  # installed once, not stacked per restore

    def report(exc, obj=None):
        sys.unraisablehook(types.SimpleNamespace(exc_type=type(exc), exc_value=exc, exc_traceback=None,
                                                 err_msg=None, object=obj))

    report(RuntimeError("Event loop is closed"))
    report(RuntimeError("Event loop is closed"), obj="<coroutine _read_array_index_and_device_put>")
    # The stray read's own error, as the coroutine that was reading reports it.
    report(Exception("Encountered error while reading array index: (slice(0, 1, 1),). See full "
                     "TensorStore details: <bound method spec of TensorStore({})>"), obj="<coroutine>")
    report(RuntimeError("something else"))
    report(ValueError("Event loop is closed"), obj="a finalizer")
    assert [(str(u.exc_value), u.object) for u in seen] == [("something else", None),
                                                           ("Event loop is closed", "a finalizer")]


def test_a_restore_silences_only_unretrieved_errors_of_orbax_reads(monkeypatch, caplog):
    # The other way a stray read of a failed restore reports itself: it failed before orbax gave
    # up, and asyncio logs the unretrieved exception when its task or future is garbage-collected.
    monkeypatch.setattr(logging.getLogger("asyncio"), "filters", [])
    checkpoint.orbax_restore("checkpoint x/300", lambda: None)
    checkpoint.orbax_restore("checkpoint x/300", lambda: None)
    assert len(logging.getLogger("asyncio").filters) == 1  # installed once
    read_error = "OUT_OF_RANGE: bad chunk [tensorstore_spec='{}']"

    async def stray_read():
        raise ValueError(read_error)

    async def ours():
        raise ValueError("our own task")

    loop = asyncio.new_event_loop()
    for make in (stray_read, ours):
        task = loop.create_task(make())
        loop.run_until_complete(asyncio.sleep(0.01))  # the task ends in its exception, unretrieved
        del task
        gc.collect()
    for error in (ValueError(read_error), ValueError("our own future")):
        future = loop.create_future()
        future.set_exception(error)
        del future, error
        gc.collect()
    loop.close()
    reports = [r.getMessage() for r in caplog.records if r.name == "asyncio"]
    assert len(reports) == 2, reports
    assert reports[0].startswith("Task exception was never retrieved") and "ours()" in reports[0]
    assert reports[1].startswith("Future exception was never retrieved") and "our own future" in reports[1]
