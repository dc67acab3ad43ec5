"""Learning curves of run directories: eval return against env steps and against wall-clock time
(compile included), the mean over seeds with the min-max band; a curve per member of a sweep."""

from __future__ import annotations

import dataclasses
import os
from typing import Optional, Sequence

import numpy as np

from jaxsac.run.rundir import METRICS_FILE, RunDirError, read_record, read_rows, replacing


@dataclasses.dataclass
class Curves:
    name: str
    title: str
    env: str
    env_steps: np.ndarray  # [points]
    wall_time: np.ndarray  # [points], seconds
    returns: np.ndarray  # [points, seeds]
    kind: str  # "eval" or "training": what `returns` holds


def load_curves(run_dir: str, name: Optional[str] = None) -> list[Curves]:
    """Eval returns of a run (training episode returns where it never evaluated): one Curves per member."""
    try:
        record = read_record(run_dir)
        rows = read_rows(run_dir)
    except RunDirError as error:
        raise ValueError(str(error)) from None
    cfg, members = record["config"], record["members"]
    env = str(cfg.get("env", ""))
    kind = "eval" if any("eval_return_mean" in r for r in rows) else "training"
    key = "eval_return_mean" if kind == "eval" else "episode_return"
    points = [r for r in rows if key in r]
    if not points:
        raise ValueError(f"{run_dir}/{METRICS_FILE} has no returns to plot yet")
    try:
        returns = np.asarray([[np.nan if v is None else float(v) for v in r[key]] for r in points], np.float64)
        wall_time = np.asarray([r["wall_time"] for r in points], np.float64)
        returns = returns.reshape(len(points), len(members), -1)
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"{run_dir}/{METRICS_FILE} does not hold per-agent {key} and wall_time") from None
    from jaxsac.sweep import describe
    base = name or os.path.basename(os.path.normpath(run_dir))
    return [Curves(name=base if len(members) == 1 else f"{base} [{m}: {describe(member)}]",
                   title=f"{env} SAC {cfg.get('algo', '')}".strip(), env=env,
                   env_steps=np.asarray([r["env_steps"] for r in points], np.float64), wall_time=wall_time,
                   returns=returns[:, m], kind=kind) for m, member in enumerate(members)]


def plot_runs(run_dirs: Sequence[str], out: str, labels: Optional[Sequence[str]] = None,
              title: Optional[str] = None) -> str:
    """Write a two-panel PNG comparing the runs; returns `out`."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    if not run_dirs:
        raise ValueError("give at least one run directory to plot")
    if labels is not None and len(labels) != len(run_dirs):
        raise ValueError(f"got {len(labels)} labels for {len(run_dirs)} runs")
    curves = [c for i, d in enumerate(run_dirs) for c in load_curves(d, None if labels is None else labels[i])]
    longest = max(float(np.nanmax(c.wall_time)) for c in curves)
    wall_unit, wall_scale = ("minutes", 60.0) if longest > 180 else ("seconds", 1.0)
    fig = Figure(figsize=(10, 4), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    ax_steps, ax_wall = fig.subplots(1, 2, sharey=True)
    for i, c in enumerate(curves):
        color = f"C{i % 10}"
        seeds = c.returns.shape[1]
        with np.errstate(all="ignore"):
            mean = np.nanmean(c.returns, axis=1)
            low, high = np.nanmin(c.returns, axis=1), np.nanmax(c.returns, axis=1)
        label = f"{c.name} ({seeds} seed{'s' if seeds != 1 else ''})"
        marker = "o" if len(mean) <= 12 else None
        for ax, x in ((ax_steps, c.env_steps), (ax_wall, c.wall_time / wall_scale)):
            ax.plot(x, mean, color=color, marker=marker, markersize=3, label=label)
            if seeds > 1:
                ax.fill_between(x, low, high, color=color, alpha=0.2, linewidth=0)
    ax_steps.set_xlabel("env steps per agent")
    ax_steps.set_ylabel("eval return (deterministic)" if all(c.kind == "eval" for c in curves) else "episode return")
    ax_wall.set_xlabel(f"wall-clock time, compile included ({wall_unit})")
    for ax in (ax_steps, ax_wall):
        ax.grid(alpha=0.3)
    ax_steps.legend(loc="lower right", fontsize="small")
    if title is None:
        titles = {c.title for c in curves if c.title}
        envs = {c.env for c in curves if c.env}
        title = titles.pop() if len(titles) == 1 else envs.pop() if len(envs) == 1 else "jaxsac runs"
    fig.suptitle(f"{title}: mean over seeds, band = min to max")
    if not os.path.splitext(out)[1]:
        out += ".png"  # what matplotlib would write; the caller reports the real name
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with replacing(out) as tmp:
        fig.savefig(tmp)
    return out
