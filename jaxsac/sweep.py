"""Sweeps: a grid (or list) of members, each a set of the agent's traced hyperparameters, trained
as one population (`jaxsac.run.driver.train`), and their ranking."""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
from typing import Optional, Sequence

import numpy as np

from jaxsac.config import ConfigError
from jaxsac.run.rundir import replacing

LR_FIELDS = ("policy_lr", "q_lr", "v_lr", "alpha_lr")
# Fields that some agent traces, so that a sweep refused them only because this one does not.
TRACED_BY_SOME = (*LR_FIELDS, "target_entropy", "target_entropy_per_action")
SUMMARY_MD, SUMMARY_CSV, RANKING_PNG = "summary.md", "summary.csv", "ranking.png"


def member_fields(member: dict, sweepable: Sequence[str]) -> dict:
    """A member's config fields: "lr" sets every learning rate the agent traces (a specific one wins)."""
    fields = {n: member["lr"] for n in LR_FIELDS if n in sweepable} if "lr" in member else {}
    fields.update({k: v for k, v in member.items() if k != "lr"})
    return fields


def expand(base, sweepable: Sequence[str], grid: Optional[dict] = None, members: Optional[list] = None) -> list[dict]:
    """The members: the product of `grid` (last name fastest) or the list `members`, checked."""
    if grid is not None and members is not None:
        raise ConfigError("give either --grid or --members, not both")
    allowed = (*sweepable, "lr")
    if grid is not None:
        if not isinstance(grid, dict) or not grid:
            raise ConfigError(f"grid must be a non-empty mapping of name: [values], got {grid!r}")
        for name, values in grid.items():
            if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or not values:
                raise ConfigError(f"grid values of {name} must be a non-empty list, got {values!r}")
            if name not in allowed:
                raise _unsweepable(base, name, allowed)
            if any(isinstance(v, str) for v in values):
                raise ConfigError(f"grid values of {name} must be numbers, got {','.join(map(str, values))!r}")
        members = [dict(zip(grid, combo)) for combo in itertools.product(*grid.values())]
    if members is None:
        return [{}]
    if not isinstance(members, list) or not members:
        raise ConfigError("members must be a non-empty list of {name: value} objects")
    out = []
    for i, member in enumerate(members):
        if not isinstance(member, dict):
            raise ConfigError(f"member {i} must be an object of name: value, got {member!r}")
        for name, value in member.items():
            if name not in allowed:
                raise _unsweepable(base, name, allowed)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"member {i}: {name} must be a finite number, got {value!r}")
        clean = {k: _typed(base, i, k, v) for k, v in member.items()}
        try:
            base.replace(**member_fields(clean, sweepable))  # the config's own checks of each value
        except ConfigError as error:
            raise ConfigError(f"member {i} ({describe(clean)}): {error}") from None
        out.append(clean)
    return out


def _typed(base, i: int, name: str, value):
    """A member's value as its field's type: an integer field (a variant's own count, traced) takes whole numbers."""
    if not _is_int_field(base, name):
        return float(value)
    if not float(value).is_integer():
        raise ConfigError(f"member {i}: {name} must be an integer, got {value!r}")
    return int(value)


def _is_int_field(base, name: str) -> bool:
    value = getattr(base, name, None)
    return isinstance(value, int) and not isinstance(value, bool)


def parse_grid(entries: Sequence[str]) -> Optional[dict]:
    """NAME=V1,V2,... entries as {name: [values]}."""
    grid: dict = {}
    for entry in entries:
        name, sep, values = entry.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or not name or not values.strip():
            raise ConfigError(f"grid entries are NAME=V1,V2,..., got {entry!r}")
        if name in grid:
            raise ConfigError(f"grid axis {name} is given twice")
        # Numbers where they parse; `expand` refuses the rest once it knows whether the name is sweepable.
        grid[name] = [_number(v.strip()) for v in values.split(",") if v.strip()]
    return grid or None


def _number(text: str):
    try:
        return float(text)
    except ValueError:
        return text


def _unsweepable(base, name: str, allowed: Sequence[str]) -> ConfigError:
    from jaxsac.agents import registry
    owners = [v.name for v in registry.loaded() if v.name != base.algo and name in v.config.__dataclass_fields__
              and name not in base.__dataclass_fields__]
    if name in TRACED_BY_SOME:  # another variant (or this one, configured otherwise) traces it
        fixed = base.algo == "v2" and not base.learn_alpha and name != "v_lr"
        kind = f"algo {base.algo}{' without a learned temperature' if fixed else ''} does not use it"
    elif owners:
        kind = f"it is a setting of algo {', '.join(owners)}"
    elif hasattr(base, name):
        kind = "it is static (shapes, counts, the algorithm and the env are compiled in)"
    else:
        kind = "it is not a hyperparameter"
    return ConfigError(f"cannot sweep {name}: {kind}; algo {base.algo} can sweep {', '.join(allowed)}")


def parse_members(text: Optional[str]) -> Optional[list]:
    """A JSON list of members, inline or in a file."""
    if text is None:
        return None
    if not text.strip().startswith("["):
        if not os.path.isfile(text):
            raise ConfigError(f"--members is neither a JSON list nor a file: {text!r}")
        with open(text) as f:
            text = f.read()
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise ConfigError(f"--members is not valid JSON: {error}") from None


def describe(member: dict) -> str:
    return ", ".join(f"{k}={v:g}" for k, v in member.items()) or "base"


def rank(members: list[dict], final: np.ndarray) -> list[dict]:
    """Members by final eval return (mean over seeds, best first; NaN last)."""
    with np.errstate(all="ignore"):
        mean, std = np.nanmean(final, axis=1), np.nanstd(final, axis=1)
    order = sorted(range(len(members)), key=lambda m: (not np.isfinite(mean[m]), -np.nan_to_num(mean[m])))
    return [{"rank": r + 1, "member": m, "hparams": members[m], "eval_return_mean": float(mean[m]),
             "eval_return_std": float(std[m]), "eval_returns": [float(x) for x in final[m]]} for r, m in enumerate(order)]


def write_summary(out: str, result) -> list[dict]:
    """summary.md, summary.csv and ranking.png of a finished sweep; returns the ranking."""
    cfg = result.config
    final = result.final_eval if result.final_eval is not None else np.full((len(result.members), cfg.num_seeds), np.nan)
    summary = rank(result.members, final)
    names = sorted({n for m in result.members for n in m})
    seeds = [cfg.seed + k for k in range(cfg.num_seeds)]

    def hparams(row) -> list[str]:
        return [f"{row['hparams'][n]:g}" if n in row["hparams"] else "" for n in names]

    with replacing(os.path.join(out, SUMMARY_CSV)) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["rank", "member", *names, "eval_return_mean", "eval_return_std", *[f"seed_{s}" for s in seeds]])
        for row in summary:
            writer.writerow([row["rank"], row["member"], *hparams(row), f"{row['eval_return_mean']:.2f}",
                             f"{row['eval_return_std']:.2f}", *[f"{x:.2f}" for x in row["eval_returns"]]])
    lines = [f"# Sweep of {cfg.algo} on {cfg.env}: {len(summary)} members x {cfg.num_seeds} seeds, "
             f"{cfg.total_steps} env steps", "", "Ranked by the final deterministic eval return, mean ± std over seeds.", "",
             "| " + " | ".join(["rank", "member", *names, "eval return", *[f"seed {s}" for s in seeds]]) + " |",
             "|" + "---|" * (3 + len(names) + len(seeds))]
    lines += ["| " + " | ".join([str(row["rank"]), str(row["member"]), *hparams(row),
                                 f"{row['eval_return_mean']:.1f} ± {row['eval_return_std']:.1f}",
                                 *[f"{x:.1f}" for x in row["eval_returns"]]]) + " |" for row in summary]
    with replacing(os.path.join(out, SUMMARY_MD)) as tmp, open(tmp, "w") as f:
        f.write("\n".join(lines) + "\n")
    _plot_ranking(summary, os.path.join(out, RANKING_PNG), f"{cfg.algo} on {cfg.env}, {cfg.total_steps} steps")
    return summary


def _plot_ranking(summary: list[dict], path: str, title: str) -> None:
    """Each member's mean final return ± std over seeds and each seed as a dot, best on top
    (points, not bars: returns are often negative)."""
    import matplotlib
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 0.45 * len(summary) + 1.5))
    y = np.arange(len(summary))[::-1]
    for row, yi in zip(summary, y):
        ax.plot(row["eval_returns"], [yi] * len(row["eval_returns"]), ".", color="0.55", markersize=5)
    ax.errorbar([r["eval_return_mean"] for r in summary], y, xerr=[r["eval_return_std"] for r in summary], fmt="o",
                color="tab:blue", capsize=4, markersize=7)
    ax.set_yticks(y)
    ax.set_yticklabels([f"{r['rank']}. member {r['member']}: {describe(r['hparams'])}" for r in summary], fontsize=8)
    ax.set_xlabel("final eval return (mean ± std over seeds; dots: seeds)")
    ax.set_title(title, fontsize=10)
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    try:
        with replacing(path) as tmp:
            fig.savefig(tmp, dpi=120)
    finally:
        plt.close(fig)
