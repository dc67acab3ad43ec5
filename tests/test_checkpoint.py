"""Checkpoints: exact resume after SIGKILL, Ctrl-C, extension, NaN stops, the checkpoint format."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import time

import jax
import numpy as np
import pytest

from _runs import (SMALL, TINY, assert_trees_bitwise_equal, cli_env, jaxsac_cmd, resign, restore_tree, run_cli, shared_dir,
                   snapshot, step_dir, trained_copy)
from jaxsac.cli import main
from jaxsac.run import checkpoint, driver, population, rundir

# 4 updates per env step make the chunks after the first checkpoint long enough to be killed in.
EXACT = TINY + ["--updates-per-iteration", "4", "--checkpoint-every", "600"]
TOTAL = 3000


@pytest.fixture(scope="module")
def env():
    return cli_env()


@pytest.fixture(scope="module")
def whole(tmp_path_factory, env):
    """The reference: an uninterrupted run of TOTAL env steps, made once per session. Runs of
    the same config (and any total_steps with --buffer-size TOTAL) compile to the same program,
    which they then load from the compilation cache."""
    with shared_dir(tmp_path_factory, "jaxsac-checkpoint-tests") as root:
        run = root / "whole"
        if not (run / "checkpoints" / f"step_{TOTAL}" / checkpoint.CHECKSUMS).is_file():
            shutil.rmtree(run, ignore_errors=True)
            assert main(["train", *map(str, EXACT), "--total-steps", str(TOTAL), "--out", str(run)]) == 0
    return run


def _wait_for(predicate, proc, timeout=180.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert proc.poll() is None, f"jaxsac exited early with {proc.returncode}: {proc.stderr.read()}"
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


def _rows(run_dir):
    strip = ("wall_time", "steps_per_second")
    return [{k: v for k, v in r.items() if k not in strip} for r in rundir.read_rows(str(run_dir))]


def _complete(run_dir) -> list[int]:
    """Steps of the checkpoints written to the end (their checksums are written last)."""
    return [s for s, path in checkpoint.list_steps(str(run_dir / "checkpoints"))
            if os.path.isfile(os.path.join(path, checkpoint.CHECKSUMS))]


@pytest.mark.slow
def test_resume_after_sigkill_mid_chunk_is_bitwise_exact(tmp_path, env, whole, capsys):
    killed = tmp_path / "killed"
    proc = subprocess.Popen(jaxsac_cmd("train", *EXACT, "--total-steps", TOTAL, "--out", killed), env=env,
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Orbax renames a checkpoint into place once it is complete; its checksums come last.
    _wait_for(lambda: os.path.isfile(os.path.join(step_dir(killed, 600), checkpoint.CHECKSUMS)), proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    proc.stdout.close(), proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    saved = _complete(killed)
    assert saved and saved[-1] < TOTAL, saved  # killed before the end

    capsys.readouterr()
    assert main(["train", "--resume", str(killed)]) == 0  # in this process: the lock died with the killed one
    resumed = capsys.readouterr().err

    a, meta_a = restore_tree(whole)
    b, meta_b = restore_tree(killed)
    assert meta_a["env_steps"] == meta_b["env_steps"] == TOTAL
    # Every leaf: parameters, targets, Adam states, alpha, buffer, env states, keys, counters.
    assert assert_trees_bitwise_equal(a, b) > 50
    # The metrics the killed run logged past its checkpoint were replaced by the replayed ones.
    assert _rows(killed) == _rows(whole)
    assert [r["env_steps"] for r in _rows(killed)] == list(range(100, TOTAL + 1, 100))
    assert f"resuming {killed} at env step {saved[-1]:,} of {TOTAL:,}" in resumed


@pytest.mark.slow
def test_extending_a_finished_run_equals_running_it_longer(tmp_path, env, whole):
    short = tmp_path / "short"
    # The short run's buffer has 1500 slots; resuming it to TOTAL steps grows it to TOTAL.
    assert main(["train", *map(str, EXACT), "--total-steps", str(TOTAL // 2), "--out", str(short)]) == 0
    assert main(["train", "--resume", str(short), "--total-steps", str(TOTAL)]) == 0
    assert json.loads((short / "config.json").read_text())["config"]["total_steps"] == TOTAL
    assert_trees_bitwise_equal(restore_tree(whole)[0], restore_tree(short)[0])
    assert _rows(short) == _rows(whole)


@pytest.mark.slow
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
    assert "interrupted: finishing the current chunk and saving a checkpoint" in err
    assert f"checkpoint saved. Resume with: jaxsac train --resume {run}" in err
    last = rundir.read_rows(str(run))[-1]["env_steps"]
    assert 100 <= last < 10**6
    tree, meta = restore_tree(run)
    assert meta["env_steps"] == last and int(tree.env_steps[0, 0]) == last
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(tree.agent.policy_params))


@pytest.mark.slow
def test_a_nan_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    saved = {}
    original_save = checkpoint.save

    def recording_save(directory, state, metadata, **kwargs):
        path = original_save(directory, state, metadata, **kwargs)
        saved[int(metadata["env_steps"])] = snapshot(run / "checkpoints")
        return path

    monkeypatch.setattr(checkpoint, "save", recording_save)
    # A learning rate of 1e38 overflows the first update, at env step 200; until then no
    # update runs and everything is finite.
    flags = [*TINY, "--learning-starts", "200", "--checkpoint-every", "100", "--lr", "1e38"]
    assert main(["train", *flags, "--total-steps", "600", "--out", str(run)]) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("jaxsac: error: ") and "Traceback" not in err
    assert ("policy_loss is nan at env step 200 (seed 0); the run stopped without saving it and the last good "
            f"checkpoint (env step 100) is kept in {run / 'checkpoints'}") in err, err
    assert list(saved) == [100]  # the bad state was not saved ...
    assert snapshot(run / "checkpoints") == saved[100]  # ... and the good one is as it was written
    assert [r["env_steps"] for r in rundir.read_rows(str(run))] == [100]
    tree, meta = restore_tree(run)
    assert meta["env_steps"] == 100
    assert all(np.isfinite(x).all() for x in jax.tree.leaves(tree.agent))
    assert (run / "curves.png").exists()


def test_an_interrupt_in_this_process_ends_the_run_after_its_chunk_with_a_checkpoint(tmp_path, capsys, monkeypatch):
    # The fast version of the test above: the first Ctrl-C arrives while the first chunk is logged.
    run = tmp_path / "run"
    write = rundir.MetricsLog.write

    def interrupted(self, row):
        write(self, row)
        if row["env_steps"] == 100:
            os.kill(os.getpid(), signal.SIGINT)

    monkeypatch.setattr(rundir.MetricsLog, "write", interrupted)
    assert main(["train", *SMALL, "--total-steps", str(10**6), "--out", str(run)]) == 0
    err = capsys.readouterr().err
    assert "jaxsac: interrupted: finishing the current chunk and saving a checkpoint (interrupt again to quit " \
           "without saving)" in err
    assert f"jaxsac: stopped at env step 100; checkpoint saved. Resume with: jaxsac train --resume {run}" in err
    assert [r["env_steps"] for r in rundir.read_rows(str(run))] == [100]
    assert [s for s, _ in checkpoint.list_steps(str(run / "checkpoints"))] == [100]
    assert restore_tree(run)[1]["env_steps"] == 100


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return trained_copy(tmp_path_factory, "small")


def test_save_keeps_the_last_k_and_can_leave_the_buffer_out(small, tmp_path):
    program, state, meta, record, cfg = driver.restore_run(str(small), with_buffer=True)
    hparams = driver.build(cfg, record["members"])[2]
    abstract = program.abstract_state(hparams[0])

    def like(meta):
        return abstract.replace(buffer=checkpoint.with_capacity(abstract.buffer, meta["buffer_capacity"]))

    start = int(meta["env_steps"])
    for _ in range(3):
        state = state.replace(env_steps=state.env_steps + 100)
        step = int(state.env_steps[0, 0])
        checkpoint.save(str(tmp_path / "full"), state, {"env_steps": step, "wall_time": 1.5}, keep=2)
        checkpoint.save(str(tmp_path / "small"), state, {"env_steps": step}, keep=2, with_buffer=False)
    expected = population.to_host(state)
    for name in ("full", "small"):
        assert [s for s, _ in checkpoint.list_steps(str(tmp_path / name))] == [start + 200, start + 300]
    newest = os.path.join(str(tmp_path / "full"), f"step_{start + 300}")
    # The checksums cover every file of the checkpoint.
    with open(os.path.join(newest, checkpoint.CHECKSUMS)) as f:
        listed = set(json.load(f))
    files = {os.path.relpath(os.path.join(d, n), newest) for d, _, names in os.walk(newest) for n in names}
    assert listed == files - {checkpoint.CHECKSUMS} and len(listed) > 10
    checkpoint.verify(newest)

    restored, meta = checkpoint.restore(newest, like)
    assert meta["wall_time"] == 1.5 and meta["has_buffer"] and meta["env_steps"] == start + 300
    assert assert_trees_bitwise_equal(population.to_host(restored), expected) > 50
    assert restored.key.dtype == state.key.dtype  # typed keys come back typed
    assert int(restored.buffer.size[0, 0]) == 100
    restored, _, skipped = checkpoint.restore_newest(str(tmp_path / "full"), like)
    assert skipped == [] and int(restored.env_steps[0, 0]) == start + 300
    # Without its buffer: the rest bitwise, the buffer None (the run refills it).
    lean, meta = checkpoint.restore(os.path.join(str(tmp_path / "small"), f"step_{start + 300}"), like)
    assert not meta["has_buffer"] and lean.buffer is None
    assert_trees_bitwise_equal(population.to_host(lean.replace(buffer=None)),
                               population.to_host(state.replace(buffer=None)))
    assert checkpoint.restore(newest, like, with_buffer=False)[0].buffer is None
    with pytest.raises(checkpoint.CheckpointError, match=r"no checkpoint at env step 100 in .*; saved steps: 200, 300"):
        driver.restore_run(str(small), 100)
    # Left out, the buffer takes no disk at all (totals differ by orbax's own file sizes, which
    # vary from save to save by more than this tiny buffer holds, so the buffer item is compared).
    step = f"step_{start + 300}"
    buffer_bytes = sum(f.stat().st_size for f in (tmp_path / "full" / step / "buffer").rglob("*") if f.is_file())
    assert buffer_bytes > 0 and not (tmp_path / "small" / step / "buffer").exists()


def test_grow_buffer_keeps_a_wrapped_ring_in_order():
    from jaxsac.buffer import ReplayBuffer
    from jaxsac.types import Transition

    example = Transition(*(np.zeros(s, np.float32) for s in ((2,), (1,), (), (2,), ())))
    buf = ReplayBuffer.create(4, example)
    for t in range(6):  # slots now hold steps 4, 5, 2, 3 with the oldest at position 2
        buf = buf.add(jax.tree.map(lambda x: np.full((1, *x.shape), t, np.float32), example))
    # [agents, replicas] first, as in a population's state.
    grown = checkpoint.grow_buffer(jax.tree.map(lambda x: x[None, None], buf), 7)
    assert grown.capacity == 7
    np.testing.assert_array_equal(grown.data.reward[0, 0], [2, 3, 4, 5, 0, 0, 0])
    np.testing.assert_array_equal(grown.data.obs[0, 0, :, 0], [2, 3, 4, 5, 0, 0, 0])
    assert int(grown.size[0, 0]) == 4 and int(grown.position[0, 0]) == 4
    # A ring that has not wrapped keeps its slots.
    young = ReplayBuffer.create(4, example).add(jax.tree.map(lambda x: np.full((3, *x.shape), 9, np.float32), example))
    grown = checkpoint.grow_buffer(jax.tree.map(lambda x: x[None, None], young), 6)
    np.testing.assert_array_equal(grown.data.reward[0, 0], [9, 9, 9, 0, 0, 0])
    assert int(grown.size[0, 0]) == 3 and int(grown.position[0, 0]) == 3


def _zero_state_blobs(step) -> None:
    for blob in (step / "state").rglob("d/*"):
        if blob.is_file():
            blob.write_bytes(b"\0" * 7)


@pytest.mark.parametrize("past_checksums", [pytest.param(False, marks=pytest.mark.slow), True],
                         ids=["seen-by-checksums", "past-checksums"])
@pytest.mark.slow
def test_restoring_damaged_data_prints_only_jaxsacs_own_line(small, tmp_path, past_checksums):
    # Damage the checksums see is refused before orbax reads a byte. Damage they cannot see
    # (checksums written over bad data) fails inside orbax, whose failed restore leaves reads of
    # the other arrays in flight: their late completions must not print over jaxsac's line.
    run = shutil.copytree(small, tmp_path / "run")
    for step in (200, 300):
        _zero_state_blobs(run / "checkpoints" / f"step_{step}")
        if past_checksums:
            resign(step_dir(run, step))
    proc = run_cli(["eval", run], cli_env(), tmp_path)
    assert proc.returncode == 2 and proc.stdout == ""
    assert len(proc.stderr.splitlines()) == 1, proc.stderr
    what = r" cannot be restored \(ValueError: .*\)" if past_checksums else r": file state/\S+ does not match its checksum"
    assert re.fullmatch(rf"jaxsac: error: checkpoint .*step_300{what}; older checkpoints: 200 "
                       r"\(choose one with --step\)\n", proc.stderr), proc.stderr


def test_stray_read_reports_are_dropped_and_others_kept():
    # asyncio's report of a read that failed inside tensorstore (no Python frames) after the
    # restore gave up, as a 2-core machine printed it; any other asyncio report still prints.
    import logging
    def record(message, error):
        return logging.LogRecord("asyncio", logging.ERROR, __file__, 1, message, None, (type(error), error, None))
    stray = ValueError('OUT_OF_RANGE: Error opening "cast" driver: Error reading "00036/.zarray" '
                       '[tensorstore_spec=\'{"driver":"zarr"}\']')
    assert not checkpoint._not_a_stray_read(record(f"Future exception was never retrieved\nfuture: <Future {stray!r}>", stray))
    assert not checkpoint._not_a_stray_read(record("Task exception was never retrieved\nfuture: <Task finished coro=<read() "
                                                   "defined at site-packages/orbax/checkpoint/serialization.py:1>>",
                                                   ValueError("read")))
    other = ValueError("a user's own coroutine failed")
    assert checkpoint._not_a_stray_read(record(f"Future exception was never retrieved\nfuture: <Future {other!r}>", other))
    assert checkpoint._not_a_stray_read(record("Unclosed client session", None))


def test_a_restore_silences_the_coroutines_a_failed_one_leaves_unrun(tmp_path):
    # The reads a failed restore abandons hold coroutines that never ran: freed whenever the
    # collector gets to them (during that restore, a later one, or after), each warned
    # "coroutine ... was never awaited" over jaxsac's lines (a 2-core machine printed it ahead
    # of a resume's warning). From a checkpoint read on these are dropped; others still print.
    import warnings
    import orbax.checkpoint as ocp

    async def abandoned():
        pass

    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        with pytest.raises(checkpoint.DamagedCheckpoint, match=r"checkpoint .*missing cannot be read \("):
            checkpoint._read(str(tmp_path / "missing"), "cannot be read", layout=ocp.args.JsonRestore())
        abandoned()
        warnings.warn("a warning of the user's own", RuntimeWarning)
    assert [str(w.message) for w in seen if w.category is RuntimeWarning] == ["a warning of the user's own"]


@pytest.mark.slow
def test_resume_past_a_damaged_checkpoint_prints_only_its_warning(small, tmp_path):
    # The resume reads the damaged checkpoint (past its checksums), sets it aside once the run
    # is checked, and resumes from the older one: its output is jaxsac's own lines, one warning.
    run = shutil.copytree(small, tmp_path / "run")
    _zero_state_blobs(run / "checkpoints" / "step_300")
    resign(step_dir(run, 300))
    proc = run_cli(["train", "--resume", run], cli_env(), tmp_path)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.splitlines()
    (warning,) = [line for line in lines if "warning" in line]
    assert warning.startswith("jaxsac: warning: checkpoint ") and "cannot be restored" in warning, proc.stderr
    assert all(line.startswith(("jaxsac: ", "SAC v1: ")) for line in lines), proc.stderr
    assert sorted(os.listdir(run / "checkpoints")) == ["damaged-step_300", "step_200", "step_300"]
