"""Plots of the benchmark JSON files in benchmarks/results.

    python benchmarks/plot_results.py benchmarks/results/train_*.json benchmarks/results/update_*.json

A train file gives `<name>.png`: per chunk, each jaxsac seed's mean training episode return
and critic loss against env steps, with Brax's evaluation returns where the file has them.
An update file gives `<name>.png`: agent-updates/s of every configuration, jaxsac against the
PyTorch reference. A train file with jaxsac runs at several num_envs or several seed counts
(a sweep) also gives `<name>_scaling.png`: wall-clock with and without compile, and env
steps/s with the env alone (the floor) beside it where the file has it. Each PNG is written
beside its JSON unless `--out-dir` says otherwise. A sweep split over several files (as
`suite.py seed_sweep` writes it) gets its scaling plot from all of them at once:

    python benchmarks/plot_results.py --sweep benchmarks/results/train_halfcheetah_seed_sweep_h200_scaling.png \
        benchmarks/results/train_halfcheetah_seed_sweep_h200.json benchmarks/results/train_halfcheetah_seed_sweep_64_h200.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _series(curve: list[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """(env steps, values [points, seeds]) of one per-chunk curve."""
    steps = np.asarray([np.mean(c["env_steps"]) for c in curve], float)
    values = np.asarray([np.atleast_1d(np.asarray(c.get(key, np.nan), float)) for c in curve], float)
    return steps, values


def plot_train(data: dict, path: str) -> None:
    fig, (ax_ret, ax_q) = plt.subplots(1, 2, figsize=(11, 4))
    for row in data["rows"]:
        if row["impl"] == "jaxsac" and row.get("curve"):
            steps, ret = _series(row["curve"], "episode_return")
            _, q = _series(row["curve"], "q_loss")
            label = f"jaxsac ({row['seeds']} seed{'s' if row['seeds'] > 1 else ''})"
            for k in range(ret.shape[1]):
                # A chunk in which no episode ended has no training return (NaN): skip it.
                ok = np.isfinite(ret[:, k])
                ax_ret.plot(steps[ok], ret[ok, k], ".-", color="C0", alpha=0.7, label=label if k == 0 else None)
                ax_q.plot(steps, q[:, k], color="C0", alpha=0.7, label=label if k == 0 else None)
            final = np.atleast_1d(row.get("eval_returns", []))
            if final.size:
                ax_ret.plot([row["env_steps"]] * final.size, final, "*", color="C2", markersize=9,
                            label="jaxsac final deterministic eval")
        elif row["impl"] == "brax" and row.get("curve"):
            steps = [c["env_steps"] for c in row["curve"]]
            ax_ret.plot(steps, [c["eval_return"] for c in row["curve"]], "o-", color="C1",
                        label=f"Brax SAC (seed {row.get('seed', 0)}, eval)")
    ax_ret.set(xlabel="env steps", ylabel="episode return", title="return (jaxsac: training episodes)")
    ax_ret.ticklabel_format(axis="x", style="sci", scilimits=(0, 0))
    ax_q.set(xlabel="env steps", ylabel="critic loss", yscale="log", title="jaxsac critic loss per chunk")
    _finish(fig, (ax_ret, ax_q), data, "", path)


def _finish(fig, axes, data: dict, what: str, path: str) -> None:
    """Legends, grids and the env / card title, then the PNG."""
    for ax in axes:
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{data.get('args', {}).get('env', '')}{what} on {data.get('environment', {}).get('card', '?')}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _finished_runs(rows: list[dict]) -> list[dict]:
    return [r for r in rows if r["impl"] == "jaxsac" and not r.get("partial")]


def sweep_axis(rows: list[dict]) -> str | None:
    """'num_envs' or 'seeds' where the finished jaxsac rows differ in it, else None."""
    done = _finished_runs(rows)
    for key in ("num_envs", "seeds"):
        if len({r.get(key) for r in done}) > 1:
            return key
    return None


def plot_scaling(data: dict, axis: str, path: str) -> None:
    rows = _finished_runs(data["rows"])
    # Where both vary, one line: the runs that share the first run's value of the other one.
    other = "seeds" if axis == "num_envs" else "num_envs"
    rows = sorted((r for r in rows if r.get(other) == rows[0].get(other)), key=lambda r: r[axis])
    x = [r[axis] for r in rows]
    fig, (ax_t, ax_s) = plt.subplots(1, 2, figsize=(11, 4))
    ax_t.plot(x, [r["total_s"] for r in rows], "o-", label="jaxsac, total")
    ax_t.plot(x, [r["without_compile_s"] for r in rows], "s--", label="jaxsac, without compile")
    # env_steps_per_s counts every agent's steps: the sum over the vmapped seeds.
    ax_s.plot(x, [r["env_steps_per_s"] for r in rows], "o-", label="jaxsac training (all agents)")
    # The env alone is one line per num_envs, so it belongs only on a num_envs sweep.
    floors = sorted((r for r in data["rows"] if r["impl"] == "floor" and axis == "num_envs"), key=lambda r: r["num_envs"])
    if floors:
        ax_s.plot([r["num_envs"] for r in floors], [r["jaxsac_env"]["env_steps_per_s"] for r in floors], "^:",
                  label="env alone (jaxsac wrapper)")
        ax_s.plot([r["num_envs"] for r in floors], [r["brax_raw"]["env_steps_per_s"] for r in floors], "v:",
                  label="env alone (Brax)")
    name = {"num_envs": "envs per agent", "seeds": "agents vmapped"}[axis]
    ax_t.set(xlabel=name, ylabel="seconds", title="wall-clock")
    ax_s.set(xlabel=name, ylabel="env steps / s", yscale="log", title="throughput")
    ticks = sorted({*x, *(r["num_envs"] for r in floors)})
    for ax in (ax_t, ax_s):
        ax.set_xscale("log", base=2)
        ax.set_xticks(ticks, [str(v) for v in ticks])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    _finish(fig, (ax_t, ax_s), data, f" sweep over {name}", path)


def variant(row: dict) -> str:
    """What sets an update row apart beyond algo, batch and seeds: a flat optimizer, an unroll."""
    parts = [f"opt {row['optimizer']}" if row.get("optimizer", "per-array") != "per-array" else "",
             f"unroll {row['unroll']}" if row.get("unroll", 1) != 1 else ""]
    return "".join(f"\n{p}" for p in parts if p)


def plot_update(data: dict, path: str) -> None:
    rows = data["rows"]
    labels = [f"{r['impl']}\n{r['algo']} b{r['batch']} x{r['seeds']}{variant(r)}" for r in rows]
    values = [r["agent_updates_per_s"] for r in rows]
    colors = ["C0" if r["impl"] == "jaxsac" else "C3" for r in rows]
    fig, ax = plt.subplots(figsize=(max(6, 0.55 * len(rows)), 4))
    ax.bar(range(len(rows)), values, color=colors)
    ax.set_xticks(range(len(rows)), labels, fontsize=6, rotation=90)
    env = data.get("environment", {})
    flags = f"\nXLA_FLAGS={env['xla_flags']}" if env.get("xla_flags") else ""
    ax.set(ylabel="agent-updates / s", yscale="log",
           title=f"gradient updates per second on {env.get('card', '?')}{flags}")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


class InputError(Exception):
    """Bad input files: printed as one line, exit status 2."""


def _load(name: str) -> dict:
    try:
        with open(name) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        raise InputError(f"cannot read {name}: {e}") from None


def combined_sweep(files: list[str]) -> tuple[dict, str]:
    """One sweep out of several train files (a sweep split over runs, as `suite.py seed_sweep`):
    the first file's record with every file's finished jaxsac rows, and the axis they sweep."""
    merged, seen = None, {}
    for name in files:
        data = _load(name)
        if data.get("benchmark") != "train":
            raise InputError(f"{name} is not a train result; --sweep combines train results only")
        card = data.get("environment", {}).get("card")
        if merged is None:
            merged = {**data, "rows": []}
        elif card != merged.get("environment", {}).get("card"):
            raise InputError(f"{name} ran on {card}, not {merged['environment'].get('card')}: a sweep stays on one card")
        for row in _finished_runs(data["rows"]):
            point = (row.get("num_envs"), row.get("seeds"))
            if point in seen:
                raise InputError(f"{seen[point]} and {name} both have a finished run at num_envs {point[0]}, "
                                 f"seeds {point[1]}")
            seen[point] = name
            merged["rows"].append(row)
    axis = sweep_axis(merged["rows"])
    if axis is None:
        raise InputError("the files' finished jaxsac runs do not differ in num_envs or seeds: no sweep to plot")
    return merged, axis


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("files", nargs="+")
    p.add_argument("--out-dir", default=None)
    p.add_argument("--sweep", default=None, metavar="FILE.png",
                   help="instead, draw one scaling plot of the finished jaxsac runs of all the train files")
    args = p.parse_args(argv)
    try:
        if args.sweep is not None:
            data, axis = combined_sweep(args.files)
            plot_scaling(data, axis, args.sweep)
            print(f"wrote {args.sweep}")
            return 0
        return _plot_each(args)
    except InputError as e:
        print(f"plot_results: error: {e}", file=sys.stderr)
        return 2


def _plot_each(args) -> int:
    for name in args.files:
        data = _load(name)
        kind = data.get("benchmark")
        base = os.path.splitext(os.path.basename(name))[0] + ".png"
        out_dir = args.out_dir or os.path.dirname(os.path.abspath(name))
        os.makedirs(out_dir, exist_ok=True)
        out = os.path.join(out_dir, base)
        written = [out]
        if kind == "train":
            plot_train(data, out)
            axis = sweep_axis(data["rows"])
            if axis is not None:
                written.append(out[: -len(".png")] + "_scaling.png")
                plot_scaling(data, axis, written[-1])
        elif kind == "update":
            plot_update(data, out)
        else:
            print(f"plot_results: skipping {name}: not a train or update result", file=sys.stderr)
            continue
        for path in written:
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
