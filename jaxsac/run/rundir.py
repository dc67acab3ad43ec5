"""The run directory, the same for one agent or a sweep of many:

    config.json      {"format": 2, "config": {...}, "members": [{...}, ...], "replicas": D,
                     "agent": {"algo", "module", "distribution", "version"} (where the algo came from)}
    metrics.jsonl    one row a chunk: counters, and every metric as a list over the agents
                     (agent m * num_seeds + k is member m, seed config.seed + k)
    tb/              TensorBoard: means over the agents, and over each member's seeds in a sweep
    checkpoints/     step_<env_steps>/ (`jaxsac.run.checkpoint`)
    curves.png, eval.json, summary.md, summary.csv, ranking.png (sweeps), .lock
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import math
import os
import socket
import sys
import time
from typing import Any, Callable, Optional

import numpy as np

FORMAT = 2
CONFIG_FILE, METRICS_FILE, TB_DIR, LOCK_FILE = "config.json", "metrics.jsonl", "tb", ".lock"
CHECKPOINT_DIR, CURVES_FILE, EVAL_FILE = "checkpoints", "curves.png", "eval.json"
COUNTERS = ("env_steps", "grad_steps", "wall_time", "steps_per_second")


class RunDirError(Exception):
    """A run directory that cannot be used as asked; the message is one line."""


class WriteFailed(Exception):
    """A file could not be written (no space, a read-only or vanished directory, permission denied); one line."""


@contextlib.contextmanager
def writing(what: str, where: str, then: Callable[[], str] = lambda: ""):
    """An OSError of the writes inside becomes one WriteFailed line: `{what} {path} failed: {why}; {then()}`,
    the path the error names (`where` if none)."""
    try:
        yield
    except OSError as error:
        hint = then()
        why = error.strerror or " ".join(str(error).split()) or type(error).__name__
        raise WriteFailed(f"{what} {error.filename or where} failed: {why}" + (f"; {hint}" if hint else "")) from None


@contextlib.contextmanager
def naming(path: str):
    """An OSError inside that names no file (a failed flush) names `path`."""
    try:
        yield
    except OSError as error:
        if error.filename is None:
            error.filename = path
        raise


@contextlib.contextmanager
def replacing(path: str):
    """A temporary path beside `path` (with its extension, which some writers read the format from)
    that replaces `path` once written; where the write fails it is removed, `path` stays as it was,
    and the OSError names `path`."""
    root, ext = os.path.splitext(path)
    tmp = f"{root}.tmp{ext}"
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as error:
        error.filename, error.filename2 = path, None
        raise
    finally:
        with contextlib.suppress(OSError):
            os.remove(tmp)


def clean(value: Any) -> Any:
    """JSON-ready: numpy to Python, NaN and infinity to null."""
    if isinstance(value, dict):
        return {k: clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [clean(v) for v in (value.tolist() if isinstance(value, np.ndarray) else value)]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    return int(value) if isinstance(value, np.integer) else value


def write_json(path: str, value) -> None:
    """Atomic: the old file stays whole until the new one is complete."""
    with replacing(path) as tmp, open(tmp, "w") as f:
        json.dump(clean(value), f, indent=2)
        f.write("\n")


class RunLocked(RunDirError):
    """Another process holds the run directory's lock."""


_HELD: dict[str, int] = {}


@contextlib.contextmanager
def locked(run_dir: str):
    """Hold the run directory's lock (re-entrant): a flock on RUN_DIR/.lock, which the kernel drops
    however the holder exits. A second process gets a one-line RunLocked naming the holder's pid.
    A lock file this creates is removed again when the block raises."""
    import fcntl
    key, path = os.path.realpath(run_dir), os.path.join(run_dir, LOCK_FILE)
    if key in _HELD:
        yield
        return
    while True:
        created = not os.path.lexists(path)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.read(fd, 32).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunLocked(f"another process (pid {holder}) is training in {run_dir}; wait for it to finish or "
                            "stop it first") from None
        with contextlib.suppress(FileNotFoundError):
            if os.path.samestat(os.fstat(fd), os.stat(path)):
                break
        os.close(fd)  # a holder that failed removed the file it had created: lock the one there now
    os.ftruncate(fd, 0)
    with contextlib.suppress(OSError):  # the pid only names the holder; a full disk must not stop a resume
        os.write(fd, f"{os.getpid()}\n".encode())
    _HELD[key] = fd
    try:
        yield
    except BaseException:
        if created:
            with contextlib.suppress(FileNotFoundError):
                os.remove(path)
        raise
    finally:
        del _HELD[key]
        os.close(fd)


def check_out(run_dir: str, resume: bool = False) -> None:
    """A one-line RunDirError unless `run_dir` can be created for a new run (or, with `resume`,
    is a directory); writes nothing."""
    if os.path.exists(run_dir) and not os.path.isdir(run_dir):
        raise RunDirError(f"--out {run_dir} is a file; give a directory")
    if resume:
        if not os.path.isdir(run_dir):
            raise RunDirError(f"cannot resume: run directory {run_dir} does not exist")
        return
    if holds_files(run_dir):
        raise RunDirError(f"{run_dir} already exists and is not empty; continue it with --resume {run_dir} "
                          "or choose another --out")
    parent = missing_dirs(run_dir)[1]
    if not os.path.isdir(parent):
        raise RunDirError(f"--out {run_dir} is under {parent}, which is not a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise RunDirError(f"--out {run_dir} cannot be created: {parent} is not writable")


def missing_dirs(path: str) -> tuple[list[str], str]:
    """(the directories from `path` up that do not exist, deepest first; the first that exists)."""
    missing, path = [], os.path.abspath(path)
    while not os.path.lexists(path):
        missing.append(path)
        path = os.path.dirname(path)
    return missing, path


@contextlib.contextmanager
def created(run_dir: str):
    """Create a new run's directory (with its missing parents) and hold its lock; where the block
    raises before anything is written there, remove them again."""
    missing = missing_dirs(run_dir)[0]
    os.makedirs(run_dir, exist_ok=True)
    try:
        with locked(run_dir):
            check_out(run_dir)  # another process may have started a run here meanwhile
            yield
    except BaseException:
        for path in missing:
            with contextlib.suppress(OSError):  # not empty: the run wrote there
                os.rmdir(path)
        raise


def holds_files(run_dir: str) -> bool:
    return os.path.isdir(run_dir) and any(name != LOCK_FILE for name in os.listdir(run_dir))


def write_record(run_dir: str, cfg, members: list[dict], replicas: int, agent: Optional[dict] = None) -> None:
    """`agent`: where the algo came from ({"algo", "module", "distribution", "version"})."""
    write_json(os.path.join(run_dir, CONFIG_FILE), {"format": FORMAT, "config": dataclasses.asdict(cfg),
                                                    "members": members, "replicas": replicas, "agent": agent})


def read_record(run_dir: str) -> dict:
    """config.json of a run directory, checked: {"config": {...}, "members": [...], "replicas": D}."""
    if not os.path.exists(run_dir):
        raise RunDirError(f"run directory {run_dir} does not exist")
    if not os.path.isdir(run_dir):
        raise RunDirError(f"{run_dir} is a file, not a run directory")
    path = os.path.join(run_dir, CONFIG_FILE)
    if not os.path.exists(path):
        raise RunDirError(f"{run_dir} has no {CONFIG_FILE}; is it a jaxsac run directory?")
    try:
        with open(path, encoding="utf-8") as f:
            record = json.load(f)
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise RunDirError(f"{path} is not readable JSON ({' '.join(str(error).split())})") from None
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise RunDirError(f"{run_dir} was written by an older jaxsac (run directory format "
                          f"{record.get('format', 1) if isinstance(record, dict) else 1}); this version reads format "
                          f"{FORMAT}: train it again")
    if not (isinstance(record.get("config"), dict) and isinstance(record.get("members"), list)
            and all(isinstance(m, dict) for m in record["members"]) and record["members"]
            and isinstance(record.get("replicas"), int) and record["replicas"] >= 1):
        raise RunDirError(f"{path} is not a jaxsac run record (config, members, replicas)")
    return record


def read_rows(run_dir: str) -> list[dict]:
    """metrics.jsonl's rows; a torn last line (a killed run) is skipped, another bad line refused."""
    path = os.path.join(run_dir, METRICS_FILE)
    if not os.path.exists(path):
        return []
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.read().splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise RunDirError(f"cannot read {path}: {error}") from None
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break
            raise RunDirError(f"{path}: line {i + 1} is not valid JSON") from None
        if not (isinstance(row, dict) and isinstance(row.get("env_steps"), int) and not isinstance(row["env_steps"], bool)):
            raise RunDirError(f"{path}: line {i + 1} is not a metrics row (an object with an integer env_steps)")
        rows.append(row)
    return rows


def keep_rows(run_dir: str, rows: list[dict]) -> None:
    """Replace metrics.jsonl by `rows` (the ones up to a resumed checkpoint), atomically."""
    with replacing(os.path.join(run_dir, METRICS_FILE)) as tmp, open(tmp, "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in rows)


def _nanmean(values) -> Optional[float]:
    arr = np.asarray([np.nan if v is None else v for v in np.ravel(values)], np.float64)
    return float(np.mean(arr[np.isfinite(arr)])) if np.isfinite(arr).any() else None


class MetricsLog:
    """Appends rows to metrics.jsonl (flushed per row: a killed run keeps them) and to a TensorBoard
    event file, both in this thread: a write that fails raises here, not later in another thread."""

    def __init__(self, run_dir: str, num_members: int, resume_step: Optional[int] = None):
        from tensorboardX.proto.event_pb2 import Event, SessionLog
        from tensorboardX.record_writer import RecordWriter
        self.num_members = num_members
        self.path = os.path.join(run_dir, METRICS_FILE)
        self.tb_path = os.path.join(run_dir, TB_DIR, f"events.out.tfevents.{time.time():.6f}.{socket.gethostname()}")
        self._file = open(self.path, "a")
        os.makedirs(os.path.dirname(self.tb_path), exist_ok=True)
        self._tb = RecordWriter(self.tb_path)
        events = [Event(wall_time=time.time(), file_version="brain.Event:2")]
        if resume_step is not None:  # TensorBoard hides the events a dead run wrote past the resumed checkpoint
            start = SessionLog(status=SessionLog.START)
            events.append(Event(wall_time=time.time(), step=resume_step + 1, session_log=start))
        self._write_events(events)

    def _write_events(self, events) -> None:
        with naming(self.tb_path):
            for event in events:
                self._tb.write(event.SerializeToString())
            self._tb.flush()

    def write(self, row: dict) -> None:
        from tensorboardX.proto.event_pb2 import Event
        from tensorboardX.proto.summary_pb2 import Summary
        if os.fstat(self._file.fileno()).st_nlink == 0:  # the run directory was deleted under the run
            raise FileNotFoundError(errno.ENOENT, os.strerror(errno.ENOENT), self.path)
        with naming(self.path):
            self._file.write(json.dumps(clean(row)) + "\n")
            self._file.flush()
        values = []
        for name, value in row.items():
            if name in COUNTERS and name != "env_steps":
                values.append(Summary.Value(tag=f"time/{name}", simple_value=float(value)))
            if name in COUNTERS or name == "eval_returns":
                continue
            tag = f"eval/{name.removeprefix('eval_')}" if name.startswith("eval_") else f"train/{name}"
            members = np.array_split(np.asarray(value, float), self.num_members) if self.num_members > 1 else []
            for prefix, part in [("", value)] + [(f"member_{m}/", split) for m, split in enumerate(members)]:
                mean = _nanmean(part)
                if mean is not None:
                    values.append(Summary.Value(tag=prefix + tag, simple_value=mean))
        self._write_events([Event(wall_time=time.time(), step=row["env_steps"], summary=Summary(value=values))])

    def close(self) -> None:
        """Both files are closed even where writing what they still hold fails (which then raises)."""
        try:
            with naming(self.path):
                self._file.close()
        finally:
            with naming(self.tb_path):
                self._tb.close()


def _tty(stream) -> bool:
    return bool(getattr(stream, "isatty", lambda: False)())


@contextlib.contextmanager
def compiling(what: str, show: bool = True, stream=None):
    """A spinner on a terminal while the programs compile; elsewhere (logs, CI) a line when it
    starts and one with its seconds when it ends."""
    stream = stream or sys.stderr
    start = time.perf_counter()
    if not show:
        yield
    elif _tty(stream):
        from rich.console import Console
        with Console(file=stream).status(what):
            yield
    else:
        print(f"jaxsac: {what} ...", file=stream, flush=True)
        yield
        print(f"jaxsac: compiled in {time.perf_counter() - start:.1f} s", file=stream, flush=True)


class Progress:
    """A rich progress bar (env steps, steps/s, the latest training and eval returns, ETA) on a
    terminal; plain lines at every evaluation elsewhere."""

    def __init__(self, total: int, start: int, label: str, show: bool = True, stream=None):
        self.stream, self.total, self.label = stream or sys.stderr, total, label
        self.show, self._bar = show, None
        if show and _tty(self.stream):
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress as Bar, TextColumn, TimeRemainingColumn
            self._bar = Bar(TextColumn("[bold]{task.description}"), BarColumn(bar_width=12), MofNCompleteColumn(),
                            TextColumn("env steps · {task.fields[sps]}/s · train {task.fields[train]} · eval "
                                       "{task.fields[eval]} · ETA"),
                            TimeRemainingColumn(compact=True), console=Console(file=self.stream))
            self._task = self._bar.add_task(label, total=total, completed=start, sps="-", train="-", eval="-")
            self._bar.start()

    @staticmethod
    def train_return(row: dict) -> str:
        """The latest training return (mean over the agents) and how long ago its episodes ended."""
        mean = _nanmean(row.get("last_episode_return", []))
        if mean is None:
            return "-"
        ago = np.nanmax(np.asarray(row["last_episode_env_steps_ago"], np.float64))
        return f"{mean:.1f} ({int(ago):,} steps ago)"

    def update(self, row: dict) -> None:
        mean = _nanmean(row["eval_return_mean"]) if "eval_return_mean" in row else None
        shown = "-" if mean is None else f"{mean:.1f}"
        if self._bar is not None:
            fields = {"sps": f"{row['steps_per_second']:,.0f}", "train": self.train_return(row),
                      **({"eval": shown} if "eval_return_mean" in row else {})}
            self._bar.update(self._task, completed=row["env_steps"], **fields)
        elif self.show and "eval_return_mean" in row:
            eta = (self.total - row["env_steps"]) / max(row["steps_per_second"], 1e-9)
            print(f"{self.label}: env step {row['env_steps']:,}/{self.total:,}  {row['steps_per_second']:,.0f} steps/s"
                  f"  train return {self.train_return(row)}  eval return {shown}  ETA {eta:.0f} s  "
                  f"({time.strftime('%H:%M:%S')})", file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
