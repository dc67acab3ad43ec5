"""Where a traced program's time went: a summary of a `jax.profiler` trace without TensorBoard.

Reads the newest `*.xplane.pb` under a trace directory and, for every device timeline (GPU
stream) and the host threads, reports the busy time, the span from first to last event, the
idle share of that span, the idle gaps over 10 us (the device waiting on the host), and the events that took most time (kernels, memcpys) with counts.
A latency-bound program shows as a device that is idle for most of its span while the host
launches many short kernels.

`compare` (and `--compare`) sets two such summaries side by side per loop iteration: device
events, kernels and busy time, the host-side counts of XLA's GPU control flow
(`command_buffer::execute`, `while.*`, `cond.*`), memcpys by direction (a while loop's
predicate is a device-to-host copy each iteration), and the kernels, by name and by name
family, with their counts on each side and the difference.

    python benchmarks/profile_summary.py /tmp/trace --out benchmarks/results/profile.json
    python benchmarks/profile_summary.py --compare jaxsac.json brax.json --out comparison.json
    python benchmarks/profile_summary.py --compare train.json   # a results file's two profiled rows
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import os
import re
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
    timelines, modules = [], collections.defaultdict(lambda: [0, 0.0])
    for plane in data.planes:
        is_device = plane.name.startswith("/device:")
        if not is_device and plane.name != "/host:CPU":
            continue
        lines = list(plane.lines)
        for line in lines if is_device else ():
            if line.name == "XLA Modules":  # one event per execution of a compiled program
                for event in line.events:
                    modules[event.name][0] += 1
                    modules[event.name][1] += int(event.duration_ns)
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
                "names": len(by_name),  # distinct event names: more than len(top), and `top` left some out
                "top": [{"name": name[:160], "count": count, "total_ms": total / 1e6,
                         "mean_us": total / count / 1e3} for name, (count, total) in ranked],
            })
    device = [t for t in timelines if t["device"]]
    out = {"xplane": path, "timelines": timelines,
           # The device's XLA programs by executions and time (a trace window that should hold
           # one program shows what else ran in it).
           "modules": [{"name": name[:160], "count": count, "total_ms": total / 1e6}
                       for name, (count, total) in sorted(modules.items(), key=lambda kv: -kv[1][1])],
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
    for m in summary.get("modules", [])[:top]:
        print(f"    program {m['total_ms']:9.2f} ms {m['count']:6d} x  {m['name'][:90]}")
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


# Host-side events counted per iteration by `compare`: XLA's GPU runtime names each while
# loop's and conditional's thunk after its HLO instruction (`while.63`, `cond.320`) and each
# command-buffer launch `command_buffer::execute`; the CUDA driver's calls are named by CUPTI.
HOST_COUNTS = {
    "command_buffer::execute": r"^command_buffer::execute$",
    "while.*": r"^while\.\d+$",
    "cond.*": r"^cond(itional)?\.\d+$",
    "cuGraphLaunch": r"^cuGraphLaunch",
    "cuLaunchKernel": r"^cuLaunchKernel",
    "synchronize": r"synchroni[sz]e",
    "memcpy": r"memcpy",
    "memcpy_d2h": r"memcpy.*(d2h|dtoh)",
    "memcpy_h2d": r"memcpy.*(h2d|htod)",
    "memcpy_d2d": r"memcpy.*(d2d|dtod)",
}
# Device events that are copies, not kernels, by direction ("other": a copy of no named direction).
DEVICE_COPIES = {"d2h": r"memcpy.*(d2h|dtoh)", "h2d": r"memcpy.*(h2d|htod)", "d2d": r"memcpy.*(d2d|dtod)",
                 "memset": r"^memset"}
COPY = re.compile(r"memcpy|^memset", re.IGNORECASE)


def family(name: str) -> str:
    """A kernel's name without XLA's numeric suffixes (`loop_add_fusion_11` -> `loop_add_fusion`):
    fusion numbers differ between two programs, their kinds do not."""
    return re.sub(r"(?:[._]\d+)+$", "", name) or name


def _per_iteration_events(profile: dict, device: bool) -> dict[str, list[float]]:
    """{name: [count, total ms]} per iteration over the profile's device (or host) timelines."""
    n = (profile.get("per_iteration") or {}).get("iterations") or 1
    out: dict[str, list[float]] = collections.defaultdict(lambda: [0.0, 0.0])
    for t in profile["timelines"]:
        if t["device"] == device:
            for e in t["top"]:
                out[e["name"]][0] += e["count"] / n
                out[e["name"]][1] += e["total_ms"] / n
    return out


def _counts(events: dict[str, list[float]], patterns: dict[str, str]) -> dict[str, float]:
    return {key: sum(c for name, (c, _) in events.items() if re.search(rx, name, re.IGNORECASE))
            for key, rx in patterns.items()}


def _side_by_side(a: dict[str, list[float]], b: dict[str, list[float]], top: int, labels) -> list[dict]:
    """The `top` names by time per iteration on each side (their union), with counts and ms per
    iteration on both sides and the count difference (first minus second)."""
    la, lb = labels
    chosen = {name for side in (a, b) for name, _ in sorted(side.items(), key=lambda kv: -kv[1][1])[:top]}
    rows = []
    for name in chosen:
        (ca, ma), (cb, mb) = a.get(name, (0.0, 0.0)), b.get(name, (0.0, 0.0))
        rows.append({"name": name, la: ca, lb: cb, "difference": ca - cb,
                     f"{la}_ms": ma, f"{lb}_ms": mb, "difference_ms": ma - mb})
    return sorted(rows, key=lambda r: -max(r[f"{la}_ms"], r[f"{lb}_ms"]))


def compare(a: dict, b: dict, labels: tuple[str, str] = ("jaxsac", "brax"), top: int = 25) -> dict:
    """Two profile summaries (`summarize` with `per_iteration`) per loop iteration, side by side.

    Every figure is per iteration of its own profile and `difference` is always the first minus
    the second: what the first program does per iteration that the second does not. Counts
    come from each timeline's `top` list: where a list left names out (`truncated`), the
    rarest names are missing from the counts (but for `device_events`, counted in full)."""
    la, lb = labels
    sides = {la: a, lb: b}
    per = {label: p.get("per_iteration") or {"iterations": None} for label, p in sides.items()}
    dev = {label: _per_iteration_events(p, device=True) for label, p in sides.items()}
    host = {label: _per_iteration_events(p, device=False) for label, p in sides.items()}

    def pair(values: dict) -> dict:
        out = dict(values)
        if all(v is not None for v in values.values()):
            out["difference"] = values[la] - values[lb]
        return out

    device = {}
    for key in ("device_events", "device_busy_ms", "device_span_ms", "device_gaps_over_10us"):
        device[key] = pair({label: per[label].get(key) for label in sides})
    copies = {label: sum(c for name, (c, _) in dev[label].items() if COPY.search(name)) for label in sides}
    # Kernels: the device's events less its copies; their summed durations (overlaps counted twice).
    device["device_kernels"] = pair({label: None if per[label].get("device_events") is None
                                     else per[label]["device_events"] - copies[label] for label in sides})
    device["device_kernel_ms"] = pair({label: sum(m for name, (_, m) in dev[label].items() if not COPY.search(name))
                                       for label in sides})
    device["device_copies"] = pair(copies)
    for key, rx in DEVICE_COPIES.items():
        device[f"device_{key}"] = pair({label: _counts(dev[label], {key: rx})[key] for label in sides})
    host_counts = {label: _counts(host[label], HOST_COUNTS) for label in sides}

    def by_pattern(rx: str) -> dict:
        """Each matching host event name per iteration, per side (the names differ between programs)."""
        return {label: {name: c for name, (c, _) in sorted(host[label].items(), key=lambda kv: -kv[1][0])
                        if re.search(rx, name)} for label in sides}

    families = {label: collections.defaultdict(lambda: [0.0, 0.0]) for label in sides}
    for label in sides:
        for name, (c, m) in dev[label].items():
            families[label][family(name)][0] += c
            families[label][family(name)][1] += m
    return {
        "labels": [la, lb],
        "iterations": {label: per[label].get("iterations") for label in sides},
        "xplane": {label: p.get("xplane") for label, p in sides.items()},
        "per_iteration": {**device, "host": {key: pair({label: host_counts[label][key] for label in sides})
                                             for key in HOST_COUNTS}},
        "host_while": by_pattern(HOST_COUNTS["while.*"]),
        "host_cond": by_pattern(HOST_COUNTS["cond.*"]),
        "modules": {label: p.get("modules", []) for label, p in sides.items()},
        "kernels": _side_by_side(dev[la], dev[lb], top, labels),
        "kernel_families": _side_by_side(families[la], families[lb], top, labels),
        # Timelines whose `top` list holds fewer events than the timeline: counts taken from them are low.
        "truncated": {label: [f"{t['plane']} | {t['line']}" for t in p["timelines"]
                              if sum(e["count"] for e in t["top"]) < t["events"]] for label, p in sides.items()},
    }


def print_comparison(c: dict, top: int = 15) -> None:
    la, lb = c["labels"]
    print(f"per iteration: {la} ({c['iterations'][la]} iterations) against {lb} ({c['iterations'][lb]}); "
          f"difference = {la} - {lb}")

    def row(name, v, fmt="{:12.2f}"):
        cells = [fmt.format(v[k]) if v.get(k) is not None else f"{'-':>12}" for k in (la, lb, "difference")]
        print(f"  {name:28s}" + " ".join(cells))

    print(f"  {'':28s}{la:>12} {lb:>12} {'difference':>12}")
    for key, v in c["per_iteration"].items():
        if key != "host":
            row(key, v)
    for key, v in c["per_iteration"]["host"].items():
        row("host " + key, v)
    for title, rows in (("kernels", c["kernels"]), ("kernel families", c["kernel_families"])):
        print(f"{title} (count and ms per iteration: {la} | {lb} | count difference)")
        for r in rows[:top]:
            print(f"  {r[la]:8.1f} {r[la + '_ms']:8.3f} | {r[lb]:8.1f} {r[lb + '_ms']:8.3f} | "
                  f"{r['difference']:+9.1f}  {r['name'][:80]}")


def load_profiles(paths: list[str]) -> tuple[list[dict], list[str]]:
    """Two profiles and their labels from one or two JSON files: a `summarize` output, or a
    bench_train/bench_update results file (its rows' `profile`s; from one file its first two
    profiled rows, from two files the first profiled row of each)."""
    found = []
    for path in paths:
        with open(path) as f:
            data = json.load(f)
        if "timelines" in data:
            found.append([(os.path.basename(path), data)])
        else:
            found.append([(row.get("impl", os.path.basename(path)), row["profile"])
                          for row in data.get("rows", []) if row.get("profile")])
        if not found[-1]:
            raise ValueError(f"{path} holds no profile")
    pairs = found[0][:2] if len(paths) == 1 else [f[0] for f in found]
    if len(pairs) != 2:
        raise ValueError(f"{paths[0]} holds one profiled row; give a second file")
    labels = [label for label, _ in pairs]
    if labels[0] == labels[1]:
        labels = [f"{labels[0]}_a", f"{labels[1]}_b"]
    return [p for _, p in pairs], labels


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("trace_dir", nargs="?", help="directory a jax.profiler trace was written to")
    p.add_argument("--compare", nargs="+", metavar="JSON", default=None,
                   help="compare two profiles per iteration: two summary or results files, or one results "
                   "file with two profiled rows")
    p.add_argument("--top", type=int, default=25, help="events kept per timeline (0: all)")
    p.add_argument("--iterations", type=int, default=None, help="divide totals by this many loop iterations")
    p.add_argument("--out", default=None, help="JSON file for the summary")
    args = p.parse_args(argv)
    if (args.trace_dir is None) == (args.compare is None) or len(args.compare or [1]) > 2:
        print("error: give a trace directory or --compare with one or two JSON files", file=sys.stderr)
        return 2
    try:
        if args.compare:
            profiles, labels = load_profiles(args.compare)
            summary = compare(*profiles, labels=tuple(labels), top=args.top or 10**9)
        else:
            summary = summarize(args.trace_dir, args.top or None, args.iterations)
    except (OSError, ValueError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    (print_comparison if args.compare else print_summary)(summary)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(summary, f, indent=2)
            f.write("\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
