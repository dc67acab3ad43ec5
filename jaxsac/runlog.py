"""What a run writes while it trains: metrics.jsonl, TensorBoard events and the progress display.

(Named `runlog` rather than `logging` so that it never shadows the standard library module.)
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from typing import Any, Optional, Sequence

import numpy as np

METRICS_FILE = "metrics.jsonl"
TB_DIR = "tb"
LOCK_FILE = ".lock"

# Counters are equal over seeds, so a row stores them once; everything else is a list per seed.
COUNTERS = ("env_steps", "grad_steps", "wall_time", "steps_per_second")
# Per-episode returns of every evaluation episode would swamp the file; mean and std are kept.
_DROPPED = ("eval_returns",)


def _clean(value: Any) -> Any:
    """JSON has no NaN or infinity: they are written as null."""
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, (np.integer,)):
        return int(value)
    return value


class RunLocked(Exception):
    """Another live process is training in the run directory; the message is one line."""


class RunLock:
    """An exclusive lock on a run directory for as long as one process trains in it.

    An advisory `flock` on RUN_DIR/.lock: the kernel drops it when the holder exits, however
    it exits (SIGKILL included), so a killed run never leaves a stale lock behind. The file
    holds the holder's pid, for the message the second process prints.
    """

    def __init__(self, run_dir: str):
        self.path = os.path.join(run_dir, LOCK_FILE)
        self._fd: Optional[int] = None

    def acquire(self) -> "RunLock":
        try:
            import fcntl
        except ImportError:  # no flock on this platform: run unlocked
            return self
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.read(fd, 32).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RunLocked(f"another process (pid {holder}) is training in {os.path.dirname(self.path)}; "
                            "wait for it to finish or stop it first") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        return self

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor drops the flock
            self._fd = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def metrics_row(row: dict, *, wall_time: float, steps_per_second: float) -> dict:
    """A `train` history row as written to metrics.jsonl."""
    out: dict = {
        "env_steps": int(row["env_steps"][0]),
        "grad_steps": int(row["grad_steps"][0]),
        "wall_time": round(float(wall_time), 3),
        "steps_per_second": round(float(steps_per_second), 1),
    }
    for name, value in row.items():
        if name in COUNTERS or name in _DROPPED:
            continue
        out[name] = _clean(value)
    return out


def write_json(path: str, value) -> None:
    """Write `value` as indented JSON to `path` atomically: the old file stays whole until the
    new one is complete, and a failed write leaves no temporary file behind."""
    tmp = path + ".tmp"
    try:
        with open(tmp, "w") as f:
            json.dump(value, f, indent=2)
            f.write("\n")
        os.replace(tmp, path)
    finally:
        if os.path.lexists(tmp):
            os.remove(tmp)


def read_metrics(run_dir: str) -> list[dict]:
    """The rows of RUN_DIR/metrics.jsonl (see `read_rows`)."""
    return read_rows(os.path.join(run_dir, METRICS_FILE), ("env_steps",))


def read_rows(path: str, required: Sequence[str]) -> list[dict]:
    """The rows of a metrics .jsonl file; a torn last line (a killed run) is skipped. A file that
    cannot be read, or a row that is not an object with integer `required` fields, is a one-line
    ValueError naming the file and line."""
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.read().splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise ValueError(f"cannot read {path}: {error}") from None
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break
            raise ValueError(f"{path}: line {i + 1} is not valid JSON") from None
        if not (isinstance(row, dict) and all(
                isinstance(row.get(k), int) and not isinstance(row.get(k), bool) for k in required)):
            raise ValueError(f"{path}: line {i + 1} is not a metrics row (an object with integer "
                             f"{', '.join(required)})")
        rows.append(row)
    return rows


def truncate_metrics(run_dir: str, env_steps: int) -> None:
    """Drop the rows logged after `env_steps` (by a run that died after its last checkpoint),
    replacing the file atomically."""
    path = os.path.join(run_dir, METRICS_FILE)
    if not os.path.exists(path):
        return
    rows = [r for r in read_metrics(run_dir) if r["env_steps"] <= env_steps]
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        for r in rows:
            f.write(json.dumps(r) + "\n")
    os.replace(tmp, path)


def _nanmean(values) -> Optional[float]:
    arr = np.asarray([np.nan if v is None else v for v in values], np.float64)
    finite = arr[np.isfinite(arr)]
    return float(finite.mean()) if finite.size else None


class RunLogger:
    """Appends metric rows to metrics.jsonl (flushed per row, so a killed run keeps what it
    logged) and to TensorBoard (means over seeds)."""

    def __init__(self, run_dir: str, *, resume_step: Optional[int] = None):
        from tensorboardX import SummaryWriter

        self.path = os.path.join(run_dir, METRICS_FILE)
        self._file = open(self.path, "a")
        # Events a dead run wrote past the checkpoint being resumed are hidden, not duplicated.
        purge = None if resume_step is None else resume_step + 1
        self._tb = SummaryWriter(os.path.join(run_dir, TB_DIR), purge_step=purge)

    def write(self, row: dict) -> None:
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()
        step = row["env_steps"]
        for name, value in row.items():
            if name == "env_steps":
                continue
            if isinstance(value, list):
                mean = _nanmean(value)
                if mean is None:
                    continue
                group = "eval" if name.startswith("eval_") else "train"
                tag = f"{group}/{name.removeprefix('eval_')}"
            else:
                mean, tag = value, f"time/{name}"
            self._tb.add_scalar(tag, mean, step)
        self._tb.flush()

    def close(self) -> None:
        self._file.close()
        self._tb.close()


def _format_return(value: Optional[float]) -> str:
    return "-" if value is None else f"{value:.1f}"


def compiling(what: str, stream=None, show: bool = True):
    """A context that shows a transient spinner with `what` on a terminal while it lasts (a
    compile can take a minute before the first chunk's progress); nothing elsewhere, or when
    not `show`."""
    import contextlib

    stream = stream or sys.stderr
    if not (show and getattr(stream, "isatty", lambda: False)()):
        return contextlib.nullcontext()
    from rich.console import Console

    return Console(file=stream).status(what)


class Progress:
    """A rich progress bar (env steps, steps/s, ETA, latest eval return) on a terminal; plain
    lines at every evaluation otherwise (logs, pipes, tests)."""

    def __init__(self, total: int, start: int, *, label: str, stream=None):
        self.stream = stream or sys.stderr
        self.total = total
        self.label = label
        self.live = bool(getattr(self.stream, "isatty", lambda: False)())
        self._bar = None
        if self.live:
            from rich.console import Console
            from rich.progress import (BarColumn, MofNCompleteColumn, Progress as RichProgress,
                                       TextColumn, TimeRemainingColumn)

            # Narrow enough for an 80-column terminal.
            self._bar = RichProgress(
                TextColumn("[bold]{task.description}"),
                BarColumn(bar_width=12),
                MofNCompleteColumn(),
                TextColumn("env steps · {task.fields[sps]}/s · eval {task.fields[eval]} · ETA"),
                TimeRemainingColumn(compact=True),
                console=Console(file=self.stream),
            )
            self._task = self._bar.add_task(label, total=total, completed=start, sps="-", eval="-")
            self._bar.start()

    def update(self, row: dict) -> None:
        evaluated = "eval_return_mean" in row
        eval_mean = _nanmean(row["eval_return_mean"]) if evaluated else None
        if self._bar is not None:
            fields = {"sps": f"{row['steps_per_second']:,.0f}"}
            if evaluated:
                fields["eval"] = _format_return(eval_mean)
            self._bar.update(self._task, completed=row["env_steps"], **fields)
        elif evaluated:
            print(
                f"{self.label}: env step {row['env_steps']:,}/{self.total:,}  "
                f"{row['steps_per_second']:,.0f} steps/s  eval return {_format_return(eval_mean)}  "
                f"({time.strftime('%H:%M:%S')})",
                file=self.stream,
                flush=True,
            )

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None
