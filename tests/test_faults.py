"""Faults injected into runs: two resumes of one run, flipped bytes and empty files in
checkpoints, a run that diverges but stays finite, an output path that cannot be a run
directory, a disk that fills (at each kind of write of a checkpoint, at metrics, TensorBoard,
config.json, curves and the other commands' outputs). Each is caught, said in one line, and
leaves the run's files as they were."""

from __future__ import annotations

import contextlib
import errno
import io
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time

import pytest

from _runs import (SMALL, assert_trees_bitwise_equal, cli_env, data_file, disk_full, fails, fills_at, flip_byte,
                   jaxsac_cmd, resign, restore_tree, snapshot, step_dir, trained_copy)
from jaxsac.cli import main
from jaxsac.run import checkpoint, driver, rundir


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    return trained_copy(tmp_path_factory)


@pytest.fixture(scope="module")
def env():
    return cli_env()


def _wait_for(predicate, proc, timeout=120.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert proc.poll() is None, f"jaxsac exited early with {proc.returncode}: {proc.stderr.read()}"
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def _holds_lock(run, pid: int) -> bool:
    try:
        return (run / rundir.LOCK_FILE).read_text().strip() == str(pid)
    except OSError:
        return False


@pytest.mark.slow
def test_a_second_resume_of_a_held_run_is_refused_and_changes_no_byte(trained, tmp_path, env, capsys):
    run = shutil.copytree(trained, tmp_path / "run")
    # A resume with a long way to go: it takes the run's lock before it reads anything.
    first = subprocess.Popen(jaxsac_cmd("train", "--resume", run, "--total-steps", 10**6), env=env, cwd=tmp_path,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: _holds_lock(run, first.pid), first)
        # Frozen while it holds the lock, it writes nothing: what changes now is the second's doing.
        first.send_signal(signal.SIGSTOP)
        before = snapshot(run)
        capsys.readouterr()
        second = main(["train", "--resume", str(run)]), capsys.readouterr()
        after = snapshot(run)
    finally:
        first.kill()
        first.wait(timeout=30)
        first.stderr.close()
    assert second[0] == 2 and second[1].out == ""
    assert second[1].err == (f"jaxsac: error: another process (pid {first.pid}) is training in {run}; wait for it to "
                             "finish or stop it first\n")
    assert after == before
    # Once the holder has exited, however it exited (killed here), the run is free again.
    assert main(["train", "--resume", str(run), "--total-steps", "400"]) == 0
    assert f"jaxsac: resuming {run} at env step 300 of 400" in capsys.readouterr().err


@pytest.mark.parametrize("item", ["state", "buffer"])
@pytest.mark.slow
def test_a_flipped_byte_is_caught_set_aside_and_the_run_resumes_from_the_older_checkpoint(trained, tmp_path, capsys,
                                                                                         item):
    run = shutil.copytree(trained, tmp_path / "run")
    newest = step_dir(run, 300)
    target = data_file(newest, item)
    flip_byte(target)
    name = os.path.relpath(target, newest)
    damaged = snapshot(newest)

    # eval refuses it, naming the file and its checksum, and changes nothing.
    before = snapshot(run)
    fails(capsys, ["eval", run], rf"^jaxsac: error: checkpoint {re.escape(newest)}: file {re.escape(name)} does not "
          r"match its checksum; older checkpoints: 200 \(choose one with --step\)$")
    assert snapshot(run) == before

    # A resume sets it aside, says so in one warning, and continues from step 200.
    capsys.readouterr()
    assert main(["train", "--resume", str(run)]) == 0
    err = capsys.readouterr().err
    aside = run / "checkpoints" / "damaged-step_300"
    assert [line for line in err.splitlines() if "warning" in line] == [
        f"jaxsac: warning: checkpoint {newest}: file {name} does not match its checksum; it is kept as {aside} and "
        "the run resumes from env step 200"], err
    assert f"jaxsac: resuming {run} at env step 200 of 300" in err
    assert snapshot(aside) == damaged
    checkpoint.verify(newest)  # written anew, intact
    assert [r["env_steps"] for r in rundir.read_rows(str(run))] == [100, 200, 300]
    # ... and exactly as the undamaged run had it.
    assert_trees_bitwise_equal(restore_tree(run)[0], restore_tree(trained)[0])


@pytest.fixture(scope="module")
def diverged(tmp_path_factory):
    """A run whose rewards, scaled by 1e8, make the critic's loss pass 1e17 from its first
    update on, while every value stays finite; its stdout and stderr (no terminal)."""
    run = tmp_path_factory.mktemp("diverged") / "run"
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = main(["train", *SMALL, "--total-steps", "300", "--reward-scale", "1e8", "--out", str(run)])
    return run, status, out.getvalue(), err.getvalue()


def test_a_run_that_diverges_but_stays_finite_warns_and_its_last_line_says_so(diverged):
    run, status, out, err = diverged
    assert status == 0, err
    warning = re.compile(r"jaxsac: warning: seed 0 is diverging: (\w+) is (\S+) at env step 100 \(no healthy run "
                         r"passes \|x\| > 1e\+10\)")
    found = [m for m in map(warning.fullmatch, err.splitlines()) if m]
    assert len(found) == 1, err  # said once, when it starts
    metric, value = found[0].group(1), float(found[0].group(2))
    assert 1e10 < value < 3.4e38
    last = out.strip().splitlines()[-1]
    assert re.fullmatch(rf"jaxsac: done: 300 env steps; eval return -?[\d.]+; warning: 1 agent diverged \({metric} is "
                        rf"\S+ at env step 100\); run directory {re.escape(str(run))}", last), out
    # It diverged, and stayed finite: every chunk logged, every checkpoint saved.
    rows = rundir.read_rows(str(run))
    assert [r["env_steps"] for r in rows] == [100, 200, 300]
    assert all(v is not None and abs(v) > 1e10 for r in rows for v in r[metric])
    assert [s for s, _ in checkpoint.list_steps(str(run / "checkpoints"))] == [200, 300]


def test_the_compile_starts_and_ends_with_a_line_where_stderr_is_no_terminal(diverged):
    err = diverged[3]
    lines = err.splitlines()
    start = lines.index("jaxsac: compiling SAC v1 on Pendulum-v1 (1 agent) ...")
    assert re.fullmatch(r"jaxsac: compiled in \d+\.\d s", lines[start + 1]), err
    assert lines[start - 1].startswith("jaxsac: training SAC v1 on Pendulum-v1 for 300 env steps")
    assert all(not line.startswith("SAC v1: ") for line in lines[:start]), err  # before any progress


def _without_lock(files: dict) -> dict:
    return {k: v for k, v in files.items() if k != os.path.join(".", rundir.LOCK_FILE)}


def _empty_files(path, keep_checksums: bool = False, resigned: bool = False) -> None:
    for d, _, names in os.walk(path):
        for name in names:
            if not (keep_checksums and name == checkpoint.CHECKSUMS):
                open(os.path.join(d, name), "w").close()
    if resigned:
        resign(path)


@pytest.mark.parametrize("how", ["empty", pytest.param("empty data", marks=pytest.mark.slow)])
def test_zero_length_checkpoint_files_give_one_line_and_nothing_of_orbax(trained, tmp_path, env, capsys, how):
    run = shutil.copytree(trained, tmp_path / "run")
    newest, older = step_dir(run, 300), step_dir(run, 200)
    if how == "empty":
        # The newest all empty, its checksums too; the older with checksums that match its empty
        # files, so that orbax itself reads them (and logs what it cannot parse).
        _empty_files(newest)
        _empty_files(older, resigned=True)
        first = r" has no readable checksums.json \(it was not completely written\)"
        second = r" cannot be read \(JSONDecodeError: .*\)"
    else:  # empty data files under intact checksums
        _empty_files(newest, keep_checksums=True)
        _empty_files(older, keep_checksums=True)
        first = second = r": file \S+ does not match its checksum"
    # The resume takes the run's lock first, which leaves its pid in .lock; nothing else may change.
    before = _without_lock(snapshot(run))
    commands = {"resume": ["train", "--resume", run], "eval": ["eval", run, "--step", "200"]}
    procs = {k: subprocess.Popen(jaxsac_cmd(*argv), env=env, cwd=tmp_path, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True) for k, argv in commands.items()}
    results = {k: (p.communicate(timeout=240), p.returncode) for k, p in procs.items()}
    expected = {"resume": rf"jaxsac: error: cannot resume: checkpoint {re.escape(newest)}{first} \(and 1 older\)",
                "eval": rf"jaxsac: error: checkpoint {re.escape(older)}{second}"}
    for k, ((out, err), status) in results.items():
        assert status == 2 and out == "", (k, out, err)
        assert len(err.splitlines()) == 1 and "absl" not in err, (k, err)
        assert re.fullmatch(expected[k], err.strip()), (k, err)
    # The newest, where eval goes by default: it never reaches orbax.
    fails(capsys, ["eval", run], rf"^jaxsac: error: checkpoint {re.escape(newest)}{first}; older checkpoints: 200 "
          r"\(choose one with --step\)$")
    assert _without_lock(snapshot(run)) == before


def test_an_out_that_is_a_file_or_under_one_fails_at_once(tmp_path, capsys, monkeypatch):
    afile = tmp_path / "afile.txt"
    afile.write_text("notes\n")

    def build(*args, **kwargs):
        raise AssertionError("the run was built before its --out was checked")

    monkeypatch.setattr(driver, "build", build)  # the one line comes before anything is built or compiled
    for out, message in ((afile, rf"--out {re.escape(str(afile))} is a file; give a directory$"),
                         (afile / "run", rf"--out {re.escape(str(afile / 'run'))} is under {re.escape(str(afile))}, "
                                         r"which is not a directory$")):
        fails(capsys, ["train", *SMALL, "--out", out], message)
    fails(capsys, ["eval", afile], rf"error: {re.escape(str(afile))} is a file, not a run directory$")
    fails(capsys, ["render", afile], rf"error: {re.escape(str(afile))} is a file, not a run directory$")
    fails(capsys, ["train", "--resume", afile], rf"error: {re.escape(str(afile))} is a file, not a run directory$")
    assert afile.read_text() == "notes\n" and os.listdir(tmp_path) == ["afile.txt"]


# ------------------------------------------------------------------ a full disk


@pytest.fixture(scope="module")
def save_stages(trained, tmp_path_factory):
    """(state, checkpoints/ of the trained run, every write of saving `state` as step 400 there)."""
    _, state, _, _, _ = driver.restore_run(str(trained), with_buffer=True)
    clean = shutil.copytree(trained / "checkpoints", tmp_path_factory.mktemp("stages") / "checkpoints")
    with disk_full(clean, lambda op, path: False) as seen:
        checkpoint.save(str(clean), state, {"env_steps": 400}, keep=3)
    stages = list(dict.fromkeys((op, os.path.relpath(path, clean)) for op, path in seen))
    assert {"mkdir", "open", "rename", "tensorstore"} <= {op for op, _ in stages} and len(stages) > 10, stages
    return state, trained / "checkpoints", stages


def _fills_at_each(stages, state, kept, tmp_path, capfd) -> None:
    """A save onto a disk that fills at each of `stages` raises an OSError, leaves the checkpoints
    as they were, no thread of orbax's running and nothing printed; the next save is whole."""
    capfd.readouterr()
    threads = set(threading.enumerate())
    for stage in stages:
        ckpts = shutil.copytree(kept, tmp_path / "ckpts")
        with disk_full(ckpts, fills_at(stage, ckpts)), pytest.raises(OSError) as error:
            checkpoint.save(str(ckpts), state, {"env_steps": 400}, keep=3)
        assert (error.value.errno, error.value.filename) == (errno.ENOSPC, str(ckpts / "step_400")), stage
        assert snapshot(ckpts) == snapshot(kept), stage
        # No thread the save started is left running (one that was already ending may be gone).
        assert not set(threading.enumerate()) - threads, stage
        # Orbax logs each failed write of its threads with a traceback; jaxsac's line is the caller's.
        assert capfd.readouterr() == ("", ""), stage
        shutil.rmtree(ckpts)
    ckpts = shutil.copytree(kept, tmp_path / "ckpts")
    checkpoint.verify(checkpoint.save(str(ckpts), state, {"env_steps": 400}, keep=3))


def test_a_save_that_fails_leaves_no_trace_and_prints_nothing(save_stages, tmp_path, capfd):
    state, kept, stages = save_stages
    # Before orbax's threads (its temporary directory), in them (array data, as in a full disk's
    # tracebacks), and jaxsac's checksums once orbax renamed the checkpoint into place.
    picked = [next(s for s in stages if s[0] == "mkdir"), next(s for s in stages if s[0] == "tensorstore"),
              ("open", os.path.join("step_400", checkpoint.CHECKSUMS + ".tmp"))]
    assert all(s in stages for s in picked), stages
    _fills_at_each(picked, state, kept, tmp_path, capfd)
    # Another reason a write fails, which tensorstore gives in its own words.
    ckpts = shutil.copytree(kept, tmp_path / "denied")
    with disk_full(ckpts, lambda op, path: op == "tensorstore", errno.EACCES), pytest.raises(PermissionError):
        checkpoint.save(str(ckpts), state, {"env_steps": 400}, keep=3)
    assert snapshot(ckpts) == snapshot(kept)
    # A run directory deleted under the run is not made anew.
    with pytest.raises(FileNotFoundError):
        checkpoint.save(str(tmp_path / "gone" / "checkpoints"), state, {"env_steps": 400}, keep=3)
    assert not (tmp_path / "gone").exists()


@pytest.mark.slow
def test_a_save_that_fails_at_any_kind_of_its_writes_leaves_no_trace(save_stages, tmp_path, capfd):
    state, kept, stages = save_stages
    kinds = {}  # one stage per kind of write: the items alike, a file's creation with its write
    for op, path in stages:
        key = (op if op in ("mkdir", "rename", "tensorstore") else "file", re.sub(r"(state|buffer|layout)", "I", path))
        if key not in kinds or op == "flush":
            kinds[key] = (op, path)
    _fills_at_each(list(kinds.values()), state, kept, tmp_path, capfd)


def _stopped(status, err, message) -> None:
    """The run stopped with exit status 74 and `message` as its one error line, after only its
    progress lines."""
    lines = err.strip().splitlines()
    assert status == 74 and "Traceback" not in err, err
    assert re.fullmatch(f"jaxsac: error: {message}", lines[-1]), err
    assert all(re.match(r"(jaxsac: (training|resuming|compiling|compiled|removed) |SAC v1: env step )", line)
               for line in lines[:-1]), err


@pytest.mark.slow
def test_a_full_disk_stops_the_run_in_one_line_and_it_resumes_bitwise_once_there_is_room(trained, tmp_path, env,
                                                                                           capsys):
    run, flushes = tmp_path / "run", []

    def complete() -> list[str]:
        names = sorted(os.listdir(run / "checkpoints"))
        for name in names:
            checkpoint.verify(str(run / "checkpoints" / name))
        return names

    def then(step) -> str:
        return (f"No space left on device; the newest complete checkpoint is env step {step}; resume from it with: "
                f"jaxsac train --resume {re.escape(str(run))}")

    # The disk fills while orbax writes the checkpoint of env step 300, in its threads. In a process
    # of its own: neither those threads nor the interpreter's exit may print anything.
    script = (f"import sys; sys.path.insert(0, {os.path.dirname(__file__)!r}); from _runs import disk_full; "
              "from jaxsac.cli import main\n"
              f"with disk_full({str(run)!r}, lambda op, path: op == 'tensorstore' and 'step_300' in path):\n"
              f"    status = main({['train', *SMALL, '--total-steps', '300', '--out', str(run)]!r})\n"
              "sys.exit(status)\n")
    proc = subprocess.run([sys.executable, "-c", script], env=env, cwd=tmp_path, capture_output=True, text=True,
                          timeout=240)
    assert proc.stdout == "", proc.stdout
    _stopped(proc.returncode, proc.stderr, rf"saving the checkpoint of env step 300 to {re.escape(step_dir(run, 300))} "
             "failed: " + then(200))
    assert complete() == ["step_200"]
    # A save killed mid-way leaves orbax's temporary directory: a resume removes it. Here the disk
    # is still full at the metrics row of env step 300 (the first of the resumed run).
    partial = run / "checkpoints" / "step_300.orbax-checkpoint-tmp"
    (partial / "state").mkdir(parents=True)
    (partial / "state" / "_METADATA").write_text("{")
    with disk_full(run, lambda op, path: op == "flush" and path.endswith(rundir.METRICS_FILE)):
        status = main(["train", "--resume", str(run)])
    err = capsys.readouterr().err
    _stopped(status, err, f"writing {re.escape(str(run / rundir.METRICS_FILE))} failed: " + then(200))
    assert f"jaxsac: removed {partial}, left by a save that did not finish" in err
    assert complete() == ["step_200"]
    # Then at TensorBoard's events of env step 300 (the event file's second flush: its first is its header).
    with disk_full(run, lambda op, path: op == "flush" and "tfevents" in path and flushes.append(path) is None
                   and len(flushes) == 2):
        status = main(["train", "--resume", str(run)])
    _stopped(status, capsys.readouterr().err,
             rf"writing {re.escape(str(run / rundir.TB_DIR))}/events\.out\.tfevents\.\S+ failed: " + then(200))
    assert complete() == ["step_200"]
    # The run ends, but its curves cannot be drawn: those of the run before stay whole.
    curves = snapshot(run)["./" + rundir.CURVES_FILE]
    with disk_full(run, lambda op, path: path.startswith(str(run / "curves"))):
        status = main(["train", "--resume", str(run)])
    _stopped(status, capsys.readouterr().err, f"writing {re.escape(str(run / rundir.CURVES_FILE))} failed: No space "
             "left on device; the run's last checkpoint \\(env step 300\\) is complete")
    assert complete() == ["step_200", "step_300"] and snapshot(run)["./" + rundir.CURVES_FILE] == curves
    assert not [p for p in run.rglob("*") if ".tmp" in p.name]
    # It ends as the run that never failed: every leaf of its state, every metric.
    assert_trees_bitwise_equal(restore_tree(run)[0], restore_tree(trained)[0])

    def rows(r):
        return [{k: v for k, v in row.items() if k not in ("wall_time", "steps_per_second")}
                for row in rundir.read_rows(str(r))]

    assert rows(run) == rows(trained)


def test_a_run_that_cannot_write_its_config_stops_in_one_line_and_leaves_nothing(tmp_path, capsys):
    run = tmp_path / "run"
    with disk_full(run, lambda op, path: path.startswith(str(run / "config."))):
        status = main(["train", *SMALL, "--total-steps", "300", "--out", str(run)])
    _stopped(status, capsys.readouterr().err, f"writing {re.escape(str(run / rundir.CONFIG_FILE))} failed: No space "
             "left on device; no checkpoint had been saved yet")
    assert os.listdir(tmp_path) == []


def test_eval_plot_and_render_outputs_that_cannot_be_written_say_so_and_keep_the_old_file(trained, tmp_path, capsys):
    outs = tmp_path / "outs"
    outs.mkdir()
    for command, name in (("eval", "eval.json"), ("plot", "curves.png"), ("render", "episode.gif")):
        (outs / name).write_text("the old one\n")
        flags = ["--episodes", "1"] if command == "eval" else []
        with disk_full(outs, lambda op, path: op in ("open", "flush")):
            status = main([command, str(trained), *flags, "--out", str(outs / name)])
        captured = capsys.readouterr()
        assert status == 74 and captured.out == "", captured
        assert captured.err == f"jaxsac: error: writing {outs / name} failed: No space left on device\n"
    assert {p.name: p.read_text() for p in outs.iterdir()} == dict.fromkeys(["eval.json", "curves.png", "episode.gif"],
                                                                          "the old one\n")


def test_the_run_files_are_replaced_whole_or_not_at_all(tmp_path, monkeypatch):
    run = tmp_path / "run"
    run.mkdir()
    rundir.write_json(str(run / rundir.CONFIG_FILE), {"old": 1})
    (run / rundir.METRICS_FILE).write_text('{"env_steps": 100}\n')
    before = snapshot(run)
    with disk_full(run, lambda op, path: op == "flush"):
        with pytest.raises(OSError) as error:
            rundir.write_json(str(run / rundir.CONFIG_FILE), {"new": 2})
        assert error.value.filename == str(run / rundir.CONFIG_FILE)  # not its temporary file
        with pytest.raises(OSError):
            rundir.keep_rows(str(run), [{"env_steps": 100}, {"env_steps": 200}])
    assert snapshot(run) == before
    # A full disk cannot stop a resume at the lock: the pid in it only names the holder.
    real_write = os.write

    def full(fd, data):
        if fd > 2:  # not stdout and stderr
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", full)
    with rundir.locked(str(run)):
        monkeypatch.undo()
        assert (run / rundir.LOCK_FILE).exists()
    # The metrics of a run whose directory was deleted under it fail rather than go nowhere.
    log = rundir.MetricsLog(str(run), 1)
    shutil.rmtree(run)
    with pytest.raises(FileNotFoundError):
        log.write({"env_steps": 100, "q_loss": [1.0]})
    log.close()
