"""What fits: the memory free where a run will live, and the one-line refusal of what does not."""

from __future__ import annotations

import os
from typing import Optional

from jaxsac.config import ConfigError


def fmt_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1000:
            return f"{int(n)} B" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000.0
    return f"{n:.1f} PB"


def _stats(device) -> Optional[dict]:
    try:
        stats = device.memory_stats()
    except Exception:  # backends without memory statistics (the CPU)
        return None
    return stats if stats and stats.get("bytes_limit") else None


def available(held: int = 0, devices=None) -> tuple[int, str]:
    """(bytes free, what they are) on the fullest of `devices` (default: the first), or the host
    RAM available where devices have none of their own. `held`: bytes already held, and counted
    in what is needed, on each device."""
    import jax
    devices = list(devices) if devices is not None else jax.devices()[:1]
    stats = [_stats(d) for d in devices]
    if not all(stats):
        n = len(devices)
        return host_available() // n + held, "available host RAM" + (f" per device ({n} devices share it)" if n > 1 else "")
    free = [int(s["bytes_limit"]) - max(int(s.get("bytes_in_use", 0)) - held, 0) for s in stats]
    i = min(range(len(free)), key=free.__getitem__)
    return free[i], f"free {devices[i].device_kind} memory" + (f" on device {devices[i].id}" if len(free) > 1 else "")


def host_available(meminfo: str = "/proc/meminfo") -> int:
    """Host RAM a new allocation can take without swapping (MemAvailable), else all of it."""
    try:
        with open(meminfo) as f:
            for line in f:
                name, _, value = line.partition(":")
                if name == "MemAvailable" and value.split()[1] == "kB":
                    return int(value.split()[0]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def require(needed: float, what: str, hint: str, limit: Optional[tuple[int, str]] = None) -> None:
    """ConfigError "<what>, more than the <free> of <where>; <hint>" when `needed` bytes exceed
    `limit` (default `available()`); "{needed}" in `what` becomes the amount."""
    free, where = available() if limit is None else limit
    if needed > free:
        raise ConfigError(f"{what.format(needed=fmt_bytes(needed))}, more than the {fmt_bytes(free)} of {where}; {hint}")


def beyond_arguments(compiled) -> Optional[int]:
    """Bytes a compiled program allocates besides its arguments (temporaries, outputs not aliasing a
    donated input), as XLA's buffer assignment reports; None where it reports nothing."""
    try:
        stats = compiled.memory_analysis()
    except Exception:
        return None
    return None if stats is None else int(stats.temp_size_in_bytes + stats.output_size_in_bytes - stats.alias_size_in_bytes)


def largest_need(programs: dict, resident: dict) -> Optional[tuple[str, int]]:
    """(name, bytes) of the program that needs the most, `resident[name]` included; None without analysis."""
    needs = {name: beyond_arguments(p) for name, p in programs.items()}
    if any(v is None for v in needs.values()):
        return None
    name = max(needs, key=lambda n: needs[n] + resident[n])
    return name, needs[name] + resident[name]
