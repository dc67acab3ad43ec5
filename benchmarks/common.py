"""What every benchmark records beside its numbers: device, driver, versions, date, command."""

from __future__ import annotations

import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from importlib import metadata

import jax
import numpy as np


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def _driver() -> str | None:
    try:
        out = subprocess.run(
            ["nvidia-smi", "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
            capture_output=True, text=True, timeout=20,
        )
        return out.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def card_name() -> str:
    device = jax.devices()[0]
    return getattr(device, "device_kind", device.platform)


def card_slug() -> str:
    return card_name().lower().replace("nvidia ", "").replace(" ", "-").replace("/", "-")


def environment() -> dict:
    return {
        "card": card_name(),
        "platform": jax.devices()[0].platform,
        "device_count": jax.device_count(),
        "driver": _driver(),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "command": " ".join(shlex.quote(a) for a in [os.path.basename(sys.executable), *sys.argv]),
        "python": platform.python_version(),
        "versions": {n: _version(n) for n in ("jax", "jaxlib", "flax", "optax", "brax", "mujoco", "mujoco-mjx", "torch")},
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        # A persistent compilation cache turns compile times into cache reads: say so.
        "compilation_cache_dir": jax.config.jax_compilation_cache_dir or None,
    }


def write_json(path: str | None, payload: dict) -> None:
    if not path:
        return
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(payload, f, indent=2, default=_jsonable)
        f.write("\n")
    print(f"wrote {path}")


def _jsonable(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x))


def timed(fn, repeats: int, sync) -> list[float]:
    """Wall-clock seconds of `repeats` calls of fn(), each followed by `sync(result)`."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        sync(fn())
        times.append(time.perf_counter() - t)
    return times


def markdown_table(rows: list[dict], columns: list[str]) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:,.1f}" if abs(v) >= 100 else f"{v:.3g}"
        return str(v)
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)
