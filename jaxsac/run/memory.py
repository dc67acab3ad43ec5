"""What fits: the memory free on the device a run will use, and the one-line refusal of what
does not fit, given before anything is allocated or written."""

from __future__ import annotations

import os
from typing import Optional

from jaxsac.config import ConfigError


def fmt_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1000:
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000.0
    return f"{n:.1f} PB"


def _memory_stats(device) -> Optional[dict]:
    """The device's memory statistics, or None on backends without them (the CPU)."""
    try:
        stats = device.memory_stats()
    except Exception:  # backends without memory statistics
        return None
    return stats if stats and stats.get("bytes_limit") else None


def available(held: int = 0, devices=None) -> tuple[int, str]:
    """(bytes free, what they are): the free memory of the fullest of `devices` (default: the
    first device, where a single run lives), or the host RAM available on backends without
    memory statistics (the CPU; several such devices share it evenly). `held`: bytes this
    process already holds on each device that the caller counts in what it needs; they are
    free for it."""
    import jax

    devices = list(devices) if devices is not None else jax.devices()[:1]
    if not devices:
        raise ValueError("available() needs at least one device")
    n = len(devices)
    stats = [_memory_stats(device) for device in devices]
    if not all(stats):  # devices without their own memory (the CPU's) share the host's
        shared = f" per device ({n} devices share it)" if n > 1 else ""
        return host_available() // n + held, "available host RAM" + shared
    free = [int(s["bytes_limit"]) - max(int(s.get("bytes_in_use", 0)) - held, 0) for s in stats]
    i = min(range(n), key=free.__getitem__)
    return free[i], f"free {devices[i].device_kind} memory" + (f" on device {devices[i].id}" if n > 1 else "")


def host_available(meminfo: str = "/proc/meminfo") -> int:
    """Bytes of host RAM a new allocation can take without swapping: the kernel's MemAvailable
    (free pages plus the caches it can drop), or all physical RAM where the system reports no
    such figure."""
    try:
        with open(meminfo) as f:
            for line in f:
                name, _, value = line.partition(":")
                if name == "MemAvailable":
                    number, unit = value.split()[:2]
                    if unit == "kB":
                        return int(number) * 1024
    except (OSError, ValueError):
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def require(needed: float, what: str, hint: str, limit: Optional[tuple[int, str]] = None) -> None:
    """ConfigError "<what>, more than the <free> of <where>; <hint>" when `needed` bytes exceed
    `limit` (default `available()`); `what` says what needs them, and a "{needed}" in it
    becomes the amount."""
    free, where = available() if limit is None else limit
    if needed > free:
        raise ConfigError(f"{what.format(needed=fmt_bytes(needed))}, more than the {fmt_bytes(free)} of {where}; {hint}")


def beyond_arguments(compiled) -> Optional[int]:
    """Bytes a compiled XLA program allocates besides its arguments while it runs: its
    temporaries and the outputs that reuse no donated input, as its buffer assignment reports;
    None where the backend reports none."""
    try:
        stats = compiled.memory_analysis()
    except Exception:  # backends without memory analysis
        return None
    if stats is None:
        return None
    return int(stats.temp_size_in_bytes + stats.output_size_in_bytes - stats.alias_size_in_bytes)


def largest_need(programs: dict, resident: dict) -> Optional[tuple[str, int]]:
    """(name, bytes) of the compiled program in `programs` (name -> program) that needs the most
    memory while it runs: `beyond_arguments` plus `resident[name]`, the bytes the device holds
    meanwhile (a run's state). None where the backend reports no memory analysis."""
    needs = {}
    for name, program in programs.items():
        extra = beyond_arguments(program)
        if extra is None:
            return None
        needs[name] = extra + resident[name]
    name = max(needs, key=needs.get)
    return name, needs[name]
