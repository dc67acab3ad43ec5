"""Where a traced program's time went: a summary of a `jax.profiler` trace without TensorBoard.

Reads the newest `*.xplane.pb` under a trace directory and, for every device timeline (GPU
stream) and the host threads, reports the busy time, the span from first to last event, the
idle share of that span, the idle gaps over 10 us (the device waiting on the host), and the events that took most time (kernels, memcpys) with counts.
A latency-bound program shows as a device that is idle for most of its span while the host
launches many short kernels.

    python benchmarks/profile_summary.py /tmp/trace --out benchmarks/results/profile.json
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import sys


def _pieces(intervals: list[tuple[int, int]]) -> list[tuple[int, int]]:
    """The union of [start, end) intervals as disjoint pieces, in order."""
    pieces: list[list[int]] = []
    for start, end in sorted(intervals):
        if pieces and start <= pieces[-1][1]:
            pieces[-1][1] = max(pieces[-1][1], end)
        else:
            pieces.append([start, end])
    return [(a, b) for a, b in pieces]


def _union_ns(intervals: list[tuple[int, int]]) -> int:
    """Length of the union of [start, end) intervals."""
    return sum(end - start for start, end in _pieces(intervals))


def _gaps_ns(intervals: list[tuple[int, int]], threshold_ns: int) -> tuple[int, int]:
    """(count, total length) of the idle gaps longer than `threshold_ns` between the union's pieces:
    short gaps are kernel launch spacing, long ones the device waiting on the host."""
    pieces = _pieces(intervals)
    gaps = [b[0] - a[1] for a, b in zip(pieces, pieces[1:]) if b[0] - a[1] > threshold_ns]
    return len(gaps), sum(gaps)


LONG_GAP_NS = 10_000  # 10 us: several kernel launches' worth of device idle


def newest_xplane(trace_dir: str) -> str:
    paths = glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True)
    if not paths:
        raise FileNotFoundError(f"no *.xplane.pb under {trace_dir}")
    return max(paths, key=os.path.getmtime)


def summarize(trace_dir: str, top: int | None = 25, per_iteration: int | None = None) -> dict:
    """Per timeline: events, busy and span (ms), idle share, long gaps, the `top` events by
    total time (all of them if `top` is None).
    `per_iteration` divides the totals by that many loop iterations (e.g. a chunk's)."""
    from jax.profiler import ProfileData

    path = newest_xplane(trace_dir)
    data = ProfileData.from_file(path)
    timelines = []
    for plane in data.planes:
        is_device = plane.name.startswith("/device:")
        if not is_device and plane.name != "/host:CPU":
            continue
        lines = list(plane.lines)
        # Device planes carry one line per stream plus derived lines ("XLA Ops", "XLA
        # Modules", ...) that repeat the stream's time; keep the streams where they are named.
        streams = [line for line in lines if line.name.startswith("Stream")]
        for line in streams if is_device and streams else lines:
            by_name: dict[str, list[float]] = collections.defaultdict(lambda: [0, 0.0])
            intervals = []
            for event in line.events:
                start, dur = int(event.start_ns), int(event.duration_ns)
                intervals.append((start, start + dur))
                entry = by_name[event.name]
                entry[0] += 1
                entry[1] += dur
            if not intervals:
                continue
            span = max(e for _, e in intervals) - min(s for s, _ in intervals)
            busy = _union_ns(intervals)
            long_gaps, long_gap_ns = _gaps_ns(intervals, LONG_GAP_NS)
            ranked = sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]
            timelines.append({
                "plane": plane.name, "line": line.name, "device": is_device, "events": len(intervals),
                "busy_ms": busy / 1e6, "span_ms": span / 1e6, "idle_share": 1.0 - busy / span if span else 0.0,
                "gaps_over_10us": long_gaps, "gaps_over_10us_ms": long_gap_ns / 1e6,
                "top": [{"name": name[:160], "count": count, "total_ms": total / 1e6,
                         "mean_us": total / count / 1e3} for name, (count, total) in ranked],
            })
    device = [t for t in timelines if t["device"]]
    out = {"xplane": path, "timelines": timelines,
           "device_events": sum(t["events"] for t in device),
           "device_busy_ms": sum(t["busy_ms"] for t in device),
           "device_span_ms": max((t["span_ms"] for t in device), default=0.0),
           "device_gaps_over_10us": sum(t["gaps_over_10us"] for t in device),
           "device_gaps_over_10us_ms": sum(t["gaps_over_10us_ms"] for t in device)}
    if per_iteration:
        out["per_iteration"] = {"iterations": per_iteration, **{
            key: out[key] / per_iteration for key in
            ("device_events", "device_busy_ms", "device_span_ms", "device_gaps_over_10us", "device_gaps_over_10us_ms")}}
    return out


def print_summary(summary: dict, top: int = 12) -> None:
    print(f"trace {summary['xplane']}")
    print(f"device: {summary['device_events']} events, busy {summary['device_busy_ms']:.1f} ms "
          f"of a {summary['device_span_ms']:.1f} ms span")
    if "per_iteration" in summary:
        it = summary["per_iteration"]
        print(f"per iteration ({it['iterations']}): {it['device_events']:.0f} device events, "
              f"busy {it['device_busy_ms']:.3f} ms, span {it['device_span_ms']:.3f} ms, "
              f"{it['device_gaps_over_10us']:.1f} gaps over 10 us ({it['device_gaps_over_10us_ms']:.3f} ms)")
    for t in summary["timelines"]:
        if not t["device"] and t["busy_ms"] < 0.01 * summary["device_span_ms"]:
            continue
        print(f"{t['plane']} | {t['line']}: {t['events']} events, busy {t['busy_ms']:.1f} ms, "
              f"span {t['span_ms']:.1f} ms, idle {100 * t['idle_share']:.0f}%, "
              f"{t['gaps_over_10us']} gaps over 10 us ({t['gaps_over_10us_ms']:.1f} ms)")
        for e in t["top"][:top]:
            print(f"    {e['total_ms']:9.2f} ms {e['count']:8d} x {e['mean_us']:8.2f} us  {e['name'][:90]}")


def profile_of(trace_dir: str, iterations: int) -> dict:
    """The trace's summary (device busy and idle time, top kernels), per loop iteration too, printed.

    Keeps the top 1,000 event names per timeline (every kernel of a training chunk or of an
    update), so the JSON alone splits the time between kernels without the (large) trace."""
    summary = summarize(trace_dir, top=1000, per_iteration=iterations)
    print_summary(summary)
    return summary


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("trace_dir", help="directory a jax.profiler trace was written to")
    p.add_argument("--top", type=int, default=25, help="events kept per timeline (0: all)")
    p.add_argument("--iterations", type=int, default=None, help="divide totals by this many loop iterations")
    p.add_argument("--out", default=None, help="JSON file for the summary")
    args = p.parse_args(argv)
    try:
        summary = summarize(args.trace_dir, args.top or None, args.iterations)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print_summary(summary)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(summary, f, indent=2)
            f.write("\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
