"""Hyperparameter sweeps as one compiled program: every member x seed of a grid trains at once.

Learning rates, tau, gamma, the (initial) temperature, the target entropy and the reward scale
are traced values in each agent's state (`HParams`, `log_alpha`), so a population whose members
differ in them is one vmapped program; sizes, counts, the algorithm and the env are static and
shared. Members x seeds are flattened into one population axis (index m * num_seeds + k) that
is split over the devices of a mesh (`jaxsac.parallel`), over one host or several.

Member m, seed k starts from `jax.random.key(base.seed + k)` with member m's hyperparameters:
it is the run `jaxsac.train.train(member_config(base, members[m], k))` (equal to float32
round-off).

A population that does not divide the device count is padded with copies of its first agent;
the copies train like any other agent and are dropped from every output.

Python: `sweep(base, grid={"lr": [1e-3, 3e-4]}, out="runs/lr")`.
Command line: `python -m jaxsac.sweep --grid lr=1e-3,3e-4 --num-seeds 2 --out runs/lr`.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import itertools
import json
import math
import os
import sys
from functools import lru_cache
from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxsac import parallel
from jaxsac.algorithms import HParams
from jaxsac.config import ConfigError, SACConfig, TrainConfig, unused_setting
from jaxsac.runlog import LOCK_FILE, RunLock, RunLocked, read_rows, write_json
from jaxsac.train import buffer_capacity, run_chunks

LR_NAMES = ("policy_lr", "q_lr", "v_lr", "alpha_lr")
# What a member may set; "lr" sets all four learning rates (a specific rate in the same member
# then overrides it) and "alpha" is the fixed temperature (v1, v2 without learning) or its
# initial value.
SWEEPABLE = (*LR_NAMES, "lr", "gamma", "tau", "alpha", "target_entropy", "reward_scale")

CONFIG_FILE = "config.json"
MEMBERS_FILE = "members.json"
METRICS_FILE = "metrics.jsonl"
SUMMARY_MD = "summary.md"
SUMMARY_CSV = "summary.csv"
RANKING_PNG = "ranking.png"
CHECKPOINT_DIR = "checkpoints"


# --------------------------------------------------------------------------------------------
# Members
# --------------------------------------------------------------------------------------------


def _check_value(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(f"{name} values must be numbers, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"{name} must be finite, got {value}")
    if name == "lr" and value <= 0:
        raise ConfigError(f"lr must be > 0, got {value:g}")
    return value


def _check_name(base: SACConfig, name: Any) -> None:
    if name in SWEEPABLE:
        why = unused_setting(base, name)
        if why:
            raise ConfigError(f"cannot sweep {name}: {why}")
        return
    fields = {f.name for f in dataclasses.fields(base)}
    if name in fields:
        raise ConfigError(
            f"cannot sweep {name}: it is static (shapes, counts, the algorithm or the env are "
            f"compiled into the program); sweepable: {', '.join(SWEEPABLE)}"
        )
    raise ConfigError(f"unknown hyperparameter {name!r}; sweepable: {', '.join(SWEEPABLE)}")


def member_fields(hparams: dict[str, float]) -> dict[str, float]:
    """A member's hyperparameters as `TrainConfig` fields ("lr" expanded)."""
    fields = {name: hparams["lr"] for name in LR_NAMES} if "lr" in hparams else {}
    fields.update({k: v for k, v in hparams.items() if k != "lr"})
    return fields


def member_config(base: TrainConfig, hparams: dict[str, float], seed_index: int = 0) -> TrainConfig:
    """The single run that member `hparams`, seed `seed_index` of a sweep of `base` equals."""
    return base.replace(**member_fields(hparams), seed=base.seed + seed_index, num_seeds=1)


def expand_members(
    base: TrainConfig,
    grid: Optional[dict[str, Sequence[float]]] = None,
    members: Optional[Sequence[dict[str, float]]] = None,
) -> list[dict[str, float]]:
    """The members of a sweep: the cartesian product of `grid` (last name varies fastest), or the
    explicit list `members`; with neither, the single member `{}` (the base config). Every name
    and value is checked; errors are one-line `ConfigError`s."""
    if grid is not None and members is not None:
        raise ConfigError("give either a grid or a list of members, not both")
    if grid is not None:
        if not isinstance(grid, dict) or not grid:
            raise ConfigError("grid must be a non-empty mapping of name -> list of values")
        for name, values in grid.items():
            _check_name(base, name)
            if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or len(values) == 0:
                raise ConfigError(f"grid values of {name} must be a non-empty list, got {values!r}")
        names = list(grid)
        raw = [dict(zip(names, combo)) for combo in itertools.product(*(grid[n] for n in names))]
    elif members is not None:
        if isinstance(members, dict) or not isinstance(members, Sequence) or len(members) == 0:
            raise ConfigError("members must be a non-empty list of mappings name -> value")
        raw = list(members)
    else:
        raw = [{}]
    out = []
    for i, hp in enumerate(raw):
        if not isinstance(hp, dict):
            raise ConfigError(f"member {i} must be a mapping name -> value, got {hp!r}")
        clean = {}
        for name, value in hp.items():
            _check_name(base, name)
            try:
                clean[name] = _check_value(name, value)
            except ConfigError as error:
                raise ConfigError(f"member {i}: {error}") from None
        try:
            member_config(base, clean)  # the config's own validation of every value
        except ConfigError as error:
            raise ConfigError(f"member {i} ({describe(clean)}): {error}") from None
        out.append(clean)
    return out


def describe(hparams: dict[str, float]) -> str:
    return ", ".join(f"{k}={v:g}" for k, v in hparams.items()) or "base"


# --------------------------------------------------------------------------------------------
# The population program
# --------------------------------------------------------------------------------------------


def _static_config(base: TrainConfig) -> TrainConfig:
    """`base` with every traced hyperparameter at its default: the key of the compiled program,
    so sweeps that differ only in traced values (or their base) share one compilation."""
    defaults = {f.name: f.default for f in dataclasses.fields(SACConfig)}
    traced = {*LR_NAMES, "gamma", "tau", "alpha", "target_entropy", "target_entropy_per_action", "reward_scale"}
    return base.replace(**{name: defaults[name] for name in traced}, seed=0, num_seeds=1)


@lru_cache(maxsize=4)
def _population(static: TrainConfig, mesh) -> parallel.Population:
    from jaxsac.train import make_train

    return parallel.make_population(make_train(static), mesh, parallel.POP_AXIS)


@lru_cache(maxsize=64)
def _log_alpha(alpha: float) -> np.float32:
    # A single run's init computes log(alpha) of a constant, which XLA folds at compile time;
    # the runtime log can differ in the last bit, so the same folded constant is used here.
    return np.float32(jax.jit(lambda: jnp.log(jnp.asarray(alpha, jnp.float32)))())


def population_inputs(base: TrainConfig, members: list[dict[str, float]], action_size: int, size: int):
    """Host arrays for `Population.init`: seeds [size], HParams of [size] arrays, log_alpha
    [size]; rows past members x seeds repeat row 0 (padding)."""
    s = base.num_seeds
    seeds, hps, log_alphas = [], [], []
    for m, hp in enumerate(members):
        cfg = member_config(base, hp)
        h = HParams.from_config(cfg, action_size)
        for k in range(s):
            seeds.append(base.seed + k)
            hps.append(jax.tree.map(np.float32, h))
            log_alphas.append(_log_alpha(float(cfg.alpha)))
    pad = size - len(seeds)
    seeds += seeds[:1] * pad
    hps += hps[:1] * pad
    log_alphas += log_alphas[:1] * pad
    hparams = jax.tree.map(lambda *xs: np.asarray(xs, np.float32), *hps)
    return np.asarray(seeds, np.uint32), hparams, np.asarray(log_alphas, np.float32)


# --------------------------------------------------------------------------------------------
# Results and run directory
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass
class SweepResult:
    """A finished sweep. `history` has one dict per chunk whose values are [members, seeds]
    arrays (plus "eval_returns" [members, seeds, episodes] where evaluated); `summary` is the
    ranking (best first); `state` the population's TrainState, leading axis = members x seeds
    (+ padding), still sharded over `mesh`."""

    config: TrainConfig
    members: list[dict[str, float]]
    history: list[dict]
    summary: list[dict]
    state: Any
    mesh: Any
    population: parallel.Population
    out: Optional[str] = None
    stopped: bool = False
    """Stopped early by `should_stop`: the ranking was not written (the state is saved)."""

    @property
    def num_members(self) -> int:
        return len(self.members)

    @property
    def num_seeds(self) -> int:
        return self.config.num_seeds

    @property
    def padding(self) -> int:
        return int(self.state.env_steps.shape[0]) - self.num_members * self.num_seeds

    def index(self, member: int, seed_index: int) -> int:
        """Row of member `member`, seed `seed_index` on the population axis."""
        if not (0 <= member < self.num_members and 0 <= seed_index < self.num_seeds):
            raise IndexError(f"member {member}, seed {seed_index} out of {self.num_members} x {self.num_seeds}")
        return member * self.num_seeds + seed_index

    def agent(self, member: int, seed_index: int = 0):
        """That agent's `SACState` as numpy arrays (gathered from whichever device holds it)."""
        i = self.index(member, seed_index)
        return parallel.row_to_host(self.state.agent, i)

    @property
    def final_eval(self) -> np.ndarray:
        """Final deterministic eval return, [members, seeds]."""
        evals = [row for row in self.history if "eval_return_mean" in row]
        if not evals:
            return np.full((self.num_members, self.num_seeds), np.nan)
        return np.asarray(evals[-1]["eval_return_mean"])


def _jsonable(value):
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.floating, float)):
        value = float(value)
        return value if math.isfinite(value) else None  # JSON has no NaN
    if isinstance(value, np.integer):
        return int(value)
    return value


def _write_json(path: str, obj) -> None:
    write_json(path, _jsonable(obj))


def _metric_rows(row: dict, chunk: int, base: TrainConfig, num_members: int) -> list[dict]:
    rows = []
    for m in range(num_members):
        for k in range(base.num_seeds):
            r = {"chunk": chunk, "member": m, "seed": base.seed + k}
            r.update({name: np.asarray(v)[m, k] for name, v in row.items() if name != "wall_time"})
            r["wall_time"] = row["wall_time"]
            rows.append(r)
    return rows


def _read_rows(path: str) -> list[dict]:
    if not os.path.exists(path):
        return []
    try:
        return read_rows(path, ("env_steps", "chunk", "member", "seed"))
    except ValueError as error:
        raise ConfigError(str(error)) from None


def _read_object(path: str) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            value = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ConfigError(f"cannot read {path}: {error}") from None
    if not isinstance(value, dict):
        raise ConfigError(f"{path} does not hold a JSON object")
    return value


def _history_from_rows(rows: list[dict], num_members: int, num_seeds: int) -> list[dict]:
    """Rebuild [members, seeds] history rows from metrics.jsonl (used on resume)."""
    by_chunk: dict[int, list[dict]] = {}
    for r in rows:
        by_chunk.setdefault(r["chunk"], []).append(r)
    history = []
    for chunk in sorted(by_chunk):
        group = sorted(by_chunk[chunk], key=lambda r: (r["member"], r["seed"]))
        names = [n for n in group[0] if n not in ("chunk", "member", "seed", "wall_time")]
        row = {}
        for n in names:
            vals = [np.nan if r.get(n) is None else r[n] for r in group]
            row[n] = np.asarray(vals, np.float64).reshape(num_members, num_seeds, *np.shape(vals[0]))
        row["wall_time"] = group[0]["wall_time"]
        history.append(row)
    return history


def rank_members(members: list[dict[str, float]], final: np.ndarray) -> list[dict]:
    """Members ranked by final eval return (mean over seeds, best first; NaN last)."""
    mean = np.nanmean(final, axis=1) if final.size else np.zeros(0)
    std = np.nanstd(final, axis=1) if final.size else np.zeros(0)
    order = sorted(range(len(members)), key=lambda m: (not np.isfinite(mean[m]), -np.nan_to_num(mean[m])))
    return [
        {
            "rank": r + 1,
            "member": m,
            "hparams": members[m],
            "eval_return_mean": float(mean[m]),
            "eval_return_std": float(std[m]),
            "eval_returns": [float(x) for x in final[m]],
        }
        for r, m in enumerate(order)
    ]


def _write_summary(out: str, summary: list[dict], base: TrainConfig) -> None:
    names = sorted({n for row in summary for n in row["hparams"]})
    seeds = [base.seed + k for k in range(base.num_seeds)]
    header = ["rank", "member", *names, "eval_return_mean", "eval_return_std", *[f"seed_{s}" for s in seeds]]

    def cells(row):
        hp = row["hparams"]
        return [row["rank"], row["member"], *[f"{hp[n]:g}" if n in hp else "" for n in names],
                f"{row['eval_return_mean']:.2f}", f"{row['eval_return_std']:.2f}",
                *[f"{x:.2f}" for x in row["eval_returns"]]]

    with open(os.path.join(out, SUMMARY_CSV), "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(cells(row) for row in summary)
    lines = [
        f"# Sweep of {base.algo} on {base.env}: {len(summary)} members x {base.num_seeds} seeds, "
        f"{base.total_steps} env steps",
        "",
        "Ranked by the final deterministic eval return, mean ± std over seeds.",
        "",
        "| " + " | ".join(["rank", "member", *names, "eval return", *[f"seed {s}" for s in seeds]]) + " |",
        "|" + "---|" * (3 + len(names) + len(seeds)),
    ]
    for row in summary:
        c = cells(row)
        hp = c[2:2 + len(names)]
        lines.append("| " + " | ".join([str(c[0]), str(c[1]), *hp,
                                         f"{row['eval_return_mean']:.1f} ± {row['eval_return_std']:.1f}",
                                         *[f"{x:.1f}" for x in row["eval_returns"]]]) + " |")
    with open(os.path.join(out, SUMMARY_MD), "w") as f:
        f.write("\n".join(lines) + "\n")


def plot_ranking(summary: list[dict], path: str, title: str = "") -> None:
    """Mean final eval return of each member with the std over seeds as error bar and each
    seed as a dot, best member on top. (Points, not bars: returns are often negative, and a
    bar grown from zero would make the worst member the longest.)"""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    labels = [f"{row['rank']}. member {row['member']}: {describe(row['hparams'])}" for row in summary]
    means = np.asarray([row["eval_return_mean"] for row in summary])
    stds = np.asarray([row["eval_return_std"] for row in summary])
    fig, ax = plt.subplots(figsize=(8, 0.45 * len(summary) + 1.5))
    y = np.arange(len(summary))[::-1]
    for row, yi in zip(summary, y):
        ax.plot(row["eval_returns"], [yi] * len(row["eval_returns"]), ".", color="0.55", markersize=5)
    ax.errorbar(means, y, xerr=stds, fmt="o", color="tab:blue", capsize=4, markersize=7)
    ax.grid(axis="x", alpha=0.3)
    ax.set_yticks(y)
    ax.set_yticklabels(labels, fontsize=8)
    ax.set_xlabel("final eval return (mean ± std over seeds; dots: seeds)")
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------------------------
# The driver
# --------------------------------------------------------------------------------------------


def _run_record(base, grid, members, expanded, mesh, size) -> dict:
    return {
        "config": dataclasses.asdict(base),
        "grid": grid,
        "members": members,
        "num_members": len(expanded),
        "num_seeds": base.num_seeds,
        "population": size,
        "padding": size - len(expanded) * base.num_seeds,
        "devices": int(mesh.size),
        "processes": jax.process_count(),
        "jax_version": jax.__version__,
    }


# Settings of how a run is saved, not of what it trains: a resumed sweep may change them.
_NOT_TRAINING = ("checkpoint_every", "keep_checkpoints", "checkpoint_buffer")
# What a resume may change besides them: total_steps, to extend the sweep (it may only grow).
_RESUMABLE = _NOT_TRAINING + ("total_steps",)


def _run_differences(stored: dict, stored_members: dict, record: dict, members: list[dict]) -> list[str]:
    """What a resumed sweep's flags change in what the saved one trains: "field (saved X, given
    Y)" for each differing config field, then the seeds, population and members; empty if none."""
    def canon(x):
        return json.dumps(_jsonable(x), sort_keys=True)

    saved_cfg, given_cfg = stored.get("config"), record["config"]
    saved_cfg = saved_cfg if isinstance(saved_cfg, dict) else {}
    diffs = [f"{k} (saved {saved_cfg.get(k)!r}, given {given_cfg.get(k)!r})"
             for k in sorted(set(saved_cfg) | set(given_cfg))
             if k not in _RESUMABLE and canon(saved_cfg.get(k)) != canon(given_cfg.get(k))]
    diffs += [f"{k} (saved {stored.get(k)!r}, given {record.get(k)!r})"
              for k in ("num_seeds", "population") if canon(stored.get(k)) != canon(record.get(k))]
    if canon(stored_members) != canon({str(m): hp for m, hp in enumerate(members)}):
        diffs.append("the members (--grid / --members)")
    return diffs


def sweep(
    base: TrainConfig,
    grid: Optional[dict[str, Sequence[float]]] = None,
    members: Optional[Sequence[dict[str, float]]] = None,
    out: Optional[str] = None,
    mesh=None,
    *,
    checkpoint_every: Optional[int] = None,
    keep_checkpoints: Optional[int] = None,
    resume: bool = False,
    callback: Optional[Callable[[int, dict], Any]] = None,
    should_stop: Optional[Callable[[], bool]] = None,
) -> SweepResult:
    """Train every member (from `grid` or `members`, see `expand_members`) x `base.num_seeds`
    seeds in one program, sharded over `mesh` (default: every device of every process).

    `out` (written by process 0 only): config.json, members.json, metrics.jsonl (one row per
    member and seed each chunk), summary.md / summary.csv (the ranking) and ranking.png.
    Checkpoints go to `out/checkpoints/step_<env_steps>` every `checkpoint_every` env steps and
    at the end (None: `base.checkpoint_every` where the config has it; 0: never), keeping the
    latest `keep_checkpoints`. `resume` continues from the latest checkpoint of `out`, with a
    larger `base.total_steps` than the saved sweep's extending it.
    `callback(chunk, row)` sees each chunk's [members, seeds] metrics. `should_stop()`, asked
    after every chunk (in every process: the sweep stops when any asks), ends the sweep there,
    with a checkpoint when checkpoints are on; the ranking is then not written.
    """
    expanded = expand_members(base, grid, members)
    mesh = mesh if mesh is not None else parallel.make_mesh(axis=parallel.POP_AXIS)
    if parallel.POP_AXIS not in mesh.axis_names:
        raise ConfigError(f"the mesh needs a {parallel.POP_AXIS!r} axis, got axes {mesh.axis_names}")
    pop = _population(_static_config(base), mesh)
    trainer = pop.trainer
    num_members, num_seeds = len(expanded), base.num_seeds
    size = parallel.padded_size(num_members * num_seeds, mesh, parallel.POP_AXIS)
    like = jax.eval_shape(pop.init, *population_inputs(base, expanded, trainer.env.action_size, size))
    # eval_shape keeps no sharding; every leaf of the state is the population's. With it, the
    # programs compiled on `like` take the real state's types (else jit would compile again).
    like = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=pop.sharding), like)
    parallel.agree(lambda: _check_memory(like, mesh, size))
    if checkpoint_every is None:
        checkpoint_every = getattr(base, "checkpoint_every", 0) if out else 0
    if keep_checkpoints is None:
        keep_checkpoints = getattr(base, "keep_checkpoints", 1)
    if checkpoint_every < 0 or keep_checkpoints < 1:
        raise ConfigError(f"checkpoint_every must be >= 0 and keep_checkpoints >= 1, "
                          f"got {checkpoint_every}, {keep_checkpoints}")
    if resume and not out:
        raise ConfigError("resume needs the run directory (out)")
    primary = parallel.is_primary()
    record = _run_record(base, grid, members, expanded, mesh, size)
    ckpt_dir = os.path.join(out, CHECKPOINT_DIR) if out else None

    # A fresh sweep into an old run directory would mix its files with the old checkpoints.
    # Every process looks before any of them writes (the barrier), so all of them agree.
    occupied = bool(out and not resume and _holds_files(out))
    parallel.barrier("jaxsac-sweep-out-check")
    if occupied:
        raise ConfigError(f"{out} already exists and is not empty; choose another --out or pass --resume")
    # The writing process holds the run directory's lock, as `jaxsac train` does: a second sweep
    # (or a resume) into it stops at once instead of interleaving its rows with this one's.
    if resume and not os.path.isdir(out):
        raise ConfigError(f"cannot resume: {out} does not exist")
    lock = None
    if out and primary:
        os.makedirs(out, exist_ok=True)
        try:
            lock = RunLock(out).acquire()
        except RunLocked as error:
            raise ConfigError(str(error)) from None
    try:
        if lock is not None and not resume and _holds_files(out):
            raise ConfigError(f"another sweep wrote into {out} meanwhile; choose another --out")
        state, history, restored_step = None, [], None
        if resume:
            config_path, members_path = os.path.join(out, CONFIG_FILE), os.path.join(out, MEMBERS_FILE)
            if not (os.path.exists(config_path) and os.path.exists(members_path)):
                raise ConfigError(f"cannot resume: {out} holds no sweep ({CONFIG_FILE}, {MEMBERS_FILE})")
            diffs = _run_differences(_read_object(config_path), _read_object(members_path), record, expanded)
            if diffs:
                raise ConfigError(f"cannot resume {out}: give the flags of the sweep it continues; these "
                                  f"differ: {'; '.join(diffs)}")
            saved_total = _saved_total_steps(_read_object(config_path), base)
            if base.total_steps < saved_total:
                raise ConfigError(f"cannot resume {out}: --total-steps can only grow on resume "
                                  f"(saved {saved_total}, given {base.total_steps})")
            if parallel.list_checkpoints(ckpt_dir):
                from jaxsac.checkpoint import DamagedCheckpoint, grow_buffer, set_aside

                # A checkpoint written before the sweep was extended holds a smaller buffer: it is
                # read at its own capacity, then grown to this sweep's.
                old_capacity = buffer_capacity(base.replace(total_steps=saved_total))
                at_capacity = lambda meta: _with_buffer_capacity(  # noqa: E731
                    like, meta.get("buffer_capacity", old_capacity))
                try:
                    state, meta, damaged = parallel.restore_latest_good(ckpt_dir, at_capacity, pop.sharding)
                except DamagedCheckpoint as error:  # nothing was changed
                    raise ConfigError(f"cannot resume: {error}") from None
                state = state.replace(buffer=grow_buffer(state.buffer, like.buffer.capacity, pop.sharding))
                restored_step = int(meta["env_steps"])
                rows = [r for r in _read_rows(os.path.join(out, METRICS_FILE)) if r["env_steps"] <= restored_step]
                history = _history_from_rows(rows, num_members, num_seeds)
                parallel.barrier("jaxsac-sweep-resume-read")
                if primary:
                    # A damaged newer checkpoint is renamed, not deleted; its step is saved anew.
                    for path, error in damaged:
                        kept = set_aside(path)
                        print(f"jaxsac: warning: {error}; it is kept as {kept} and the sweep resumes from "
                              f"env step {restored_step:,}", file=sys.stderr, flush=True)
                    # Drop rows of chunks after the checkpoint: they are run again.
                    with open(os.path.join(out, METRICS_FILE), "w") as f:
                        f.writelines(json.dumps(_jsonable(r)) + "\n" for r in rows)
                parallel.barrier("jaxsac-sweep-resume-set-aside")
            elif primary:
                print(f"jaxsac: warning: {out} holds no checkpoint; the sweep starts again from env step 0",
                      file=sys.stderr, flush=True)

        run_chunk, evaluate = pop.run_chunk, pop.evaluate
        if (restored_step or 0) < trainer.total_steps:
            run_chunk, evaluate = parallel.agree(
                lambda: _compile_within_memory(pop, like, mesh, size, base, restored=state is not None))
        if out and primary:
            os.makedirs(out, exist_ok=True)
            _write_json(os.path.join(out, CONFIG_FILE), record)
            _write_json(os.path.join(out, MEMBERS_FILE), {str(m): hp for m, hp in enumerate(expanded)})
            if state is None:
                open(os.path.join(out, METRICS_FILE), "w").close()
        if state is None:
            seeds, hparams, log_alpha = population_inputs(base, expanded, trainer.env.action_size, size)
            g = lambda x: parallel.global_array(x, pop.sharding)  # noqa: E731
            state = pop.init(g(seeds), jax.tree.map(g, hparams), g(log_alpha))

        n = num_members * num_seeds
        shape = lambda x: np.asarray(x)[:n].reshape(num_members, num_seeds, *np.shape(x)[1:])  # noqa: E731
        done = int(parallel.to_host(state.env_steps)[0])
        last_ckpt = done // checkpoint_every if checkpoint_every else 0
        chunk, stopped = len(history), False
        for state, row in run_chunks(state, run_chunk, evaluate, done=done, total_steps=trainer.total_steps,
                                     eval_every=base.eval_every,
                                     to_row=lambda tree: {k: shape(v) for k, v in parallel.to_host(tree).items()}):
            done = int(row["env_steps"].reshape(-1)[0])
            final = done >= trainer.total_steps
            history.append(row)
            if out and primary:
                with open(os.path.join(out, METRICS_FILE), "a") as f:
                    f.writelines(json.dumps(_jsonable(r)) + "\n" for r in _metric_rows(row, chunk, base, num_members))
            stopped = not final and should_stop is not None and not parallel.all_processes(not should_stop())
            if checkpoint_every and (done // checkpoint_every > last_ckpt or final or stopped):
                last_ckpt = done // checkpoint_every
                _checkpoint(ckpt_dir, state, done, chunk, keep_checkpoints, primary)
            if callback is not None:
                callback(chunk, row)
            chunk += 1
            if stopped:
                break

        summary = []
        if not stopped:  # a stopped sweep is ranked when it is resumed and finishes
            evals = [r for r in history if "eval_return_mean" in r]
            final_eval = (np.asarray(evals[-1]["eval_return_mean"]) if evals
                          else np.full((num_members, num_seeds), np.nan))
            summary = rank_members(expanded, final_eval)
            if out and primary:
                _write_summary(out, summary, base)
                title = f"{base.algo} on {base.env}, {base.total_steps} steps, {num_seeds} seeds"
                plot_ranking(summary, os.path.join(out, RANKING_PNG), title)
        return SweepResult(config=base, members=expanded, history=history, summary=summary, state=state,
                           mesh=mesh, population=pop, out=out, stopped=stopped)
    finally:
        if lock is not None:
            lock.release()


def _check_memory(like, mesh, size: int) -> None:
    """Refuse a population whose state (mostly the replay buffers) cannot fit a device, before
    anything is allocated or written; the population is split evenly over the mesh."""
    from jaxsac import memory
    from jaxsac.checkpoint import nbytes

    memory.require(nbytes(like) / mesh.size,
                   f"the population's state ({size} agents over {mesh.size} device{'s' if mesh.size > 1 else ''}) "
                   "needs {needed} per device", "lower --buffer-size, --total-steps, --num-seeds or the number of members",
                   memory.available(devices=mesh.local_devices))


def _compile_within_memory(pop, like, mesh, size: int, base: TrainConfig, restored: bool):
    """The population's chunk and evaluation, compiled; refused in one line when one of them
    does not fit a device beside the population's state (already there when `restored`), as
    XLA's buffer assignment counts it. Called before the sweep writes anything."""
    from jaxsac import memory
    from jaxsac.checkpoint import nbytes
    from jaxsac.runlog import compiling

    with compiling(f"compiling the sweep ({size} agents)", show=parallel.is_primary()):
        compiled = {"chunk": pop.run_chunk.lower(like).compile(), "eval": pop.evaluate.lower(like).compile()}
    state = nbytes(like) // mesh.size
    largest = memory.largest_need(compiled, {name: state for name in compiled})
    if largest is None:  # the backend reports no memory analysis: the lower bound stands
        return compiled["chunk"], compiled["eval"]
    name, need = largest
    agents = f"{size} agents over {mesh.size} device{'s' if mesh.size > 1 else ''}"
    if name == "eval":
        what = f"evaluating {base.eval_episodes:,} episodes at once x {agents} needs {{needed}} per device"
        hint = "lower --eval-episodes"
    else:
        what = f"a chunk of {agents} needs {{needed}} per device"
        hint = "lower --num-envs, --batch-size, --buffer-size, --num-seeds or the number of members"
    memory.require(need, what + " with the population's state", hint,
                   memory.available(held=state if restored else 0, devices=mesh.local_devices))
    return compiled["chunk"], compiled["eval"]


def _saved_total_steps(stored: dict, base: TrainConfig) -> int:
    saved = stored.get("config", {}).get("total_steps") if isinstance(stored.get("config"), dict) else None
    return saved if isinstance(saved, int) and not isinstance(saved, bool) else base.total_steps


def _with_buffer_capacity(like, capacity):
    """The abstract population state `like` with `capacity` replay slots per agent (a saved
    checkpoint's, which can only be smaller: a resume may only add steps)."""
    from jaxsac.checkpoint import with_capacity

    most = like.buffer.capacity
    if not (isinstance(capacity, int) and not isinstance(capacity, bool) and 0 < capacity <= most):
        raise ValueError(f"has no valid buffer_capacity in its metadata (got {capacity!r}, at most {most})")
    return like.replace(buffer=with_capacity(like.buffer, capacity))


def _holds_files(out: str) -> bool:
    return os.path.isdir(out) and any(name != LOCK_FILE for name in os.listdir(out))


def _checkpoint(directory: str, state, step: int, chunk: int, keep: int, primary: bool) -> None:
    path = parallel.checkpoint_path(directory, step)
    if primary:
        os.makedirs(directory, exist_ok=True)
    parallel.barrier("jaxsac-sweep-checkpoint-dir")
    if not os.path.exists(path):
        parallel.save_state(path, state, metadata={"env_steps": step, "chunk": chunk,
                                                   "buffer_capacity": int(state.buffer.capacity)})
    parallel.barrier("jaxsac-sweep-checkpoint-saved")
    if primary:
        import shutil

        for _, old in parallel.list_checkpoints(directory)[:-keep]:
            if os.path.isdir(old):
                shutil.rmtree(old, ignore_errors=True)
            else:  # a file in a checkpoint's place (read as damaged)
                with contextlib.suppress(OSError):
                    os.remove(old)


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SweepArgs(TrainConfig):
    """Train a grid (or list) of hyperparameter settings x seeds as one program and rank them."""

    grid: tuple[str, ...] = ()
    """Grid axes NAME=V1,V2,... (e.g. lr=1e-3,3e-4 tau=0.005,0.01); members are their product."""
    members: Optional[str] = None
    """Explicit members instead of a grid: a JSON list of {name: value} objects, or a .json file."""
    out: str = "runs/sweep"
    """Run directory."""
    devices: Optional[int] = None
    """Devices on the population mesh axis (default: all devices of all processes)."""
    resume: bool = False
    """Continue the sweep in --out from its latest checkpoint."""
    coordinator: Optional[str] = None
    """Multi-host: coordinator HOST:PORT (or JAX_COORDINATOR_ADDRESS)."""
    num_processes: Optional[int] = None
    """Multi-host: number of processes (or JAX_NUM_PROCESSES)."""
    process_id: Optional[int] = None
    """Multi-host: this process' index (or JAX_PROCESS_ID)."""
    cpu_devices: Optional[int] = None
    """Split the CPU into this many devices (to try sharding without accelerators)."""

    def __post_init__(self) -> None:
        # Validated when `main` builds the TrainConfig, so that a bad value is one line of error
        # rather than the parser's framed message.
        pass


def parse_grid(entries: Sequence[str]) -> dict[str, list[float]]:
    grid: dict[str, list[float]] = {}
    for entry in entries:
        name, sep, values = entry.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or not name or not values.strip():
            raise ConfigError(f"grid entries are NAME=V1,V2,..., got {entry!r}")
        if name in grid:
            raise ConfigError(f"grid axis {name} is given twice")
        try:
            grid[name] = [float(v) for v in values.split(",") if v.strip()]
        except ValueError:
            raise ConfigError(f"grid values of {name} must be numbers, got {values!r}") from None
    return grid


def parse_members(text: str) -> list[dict]:
    if text.strip().startswith("["):
        source = text
    else:
        if not os.path.exists(text):
            raise ConfigError(f"--members is neither a JSON list nor an existing file: {text!r}")
        with open(text) as f:
            source = f.read()
    try:
        return json.loads(source)
    except json.JSONDecodeError as error:
        raise ConfigError(f"--members is not valid JSON: {error}") from None


def main(argv: Optional[list[str]] = None) -> int:
    """`jaxsac sweep`: returns the exit status (0 ok, 2 bad arguments)."""
    from jaxsac.cli import UsageError, parse_flags

    try:
        args = parse_flags(SweepArgs, sys.argv[1:] if argv is None else argv, prog="jaxsac sweep")
    except SystemExit as exit_:  # --help
        return int(exit_.code or 0)
    except UsageError as error:  # a flag the parser rejected
        print(f"jaxsac: error: {error}", file=sys.stderr)
        return 2
    try:
        base = TrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)})
        if args.grid and args.members:
            raise ConfigError("give either --grid or --members, not both")
        grid = parse_grid(args.grid) if args.grid else None
        members = parse_members(args.members) if args.members else None
        expand_members(base, grid, members)  # argument errors before any device work
        if args.cpu_devices is not None:
            if args.cpu_devices < 1:
                raise ConfigError(f"cpu_devices must be >= 1, got {args.cpu_devices}")
            jax.config.update("jax_num_cpu_devices", args.cpu_devices)
        parallel.initialize(args.coordinator, args.num_processes, args.process_id)
        try:
            mesh = parallel.make_mesh(args.devices, axis=parallel.POP_AXIS)
        except ConfigError as error:
            raise ConfigError(f"--devices: {error}") from None
    except ConfigError as error:
        print(f"jaxsac: error: {error}", file=sys.stderr)
        return 2

    def report(chunk: int, row: dict) -> None:
        if parallel.is_primary():
            steps = int(np.asarray(row["env_steps"]).reshape(-1)[0])
            text = f"chunk {chunk}: {steps} env steps"
            if "eval_return_mean" in row:
                best = np.nanmax(np.nanmean(row["eval_return_mean"], axis=1))
                text += f", best member eval return {best:.1f}"
            print(text, flush=True)

    from jaxsac.cli import stop_on_interrupt

    try:
        with stop_on_interrupt() as stop:  # Ctrl-C finishes the chunk and checkpoints, as in `jaxsac train`
            result = sweep(base, grid, members, out=args.out, mesh=mesh, resume=args.resume, callback=report,
                           should_stop=lambda: stop.requested)
    except (ConfigError, ValueError) as error:  # bad config, unknown env or backend, bad checkpoint
        print(f"jaxsac: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("jaxsac: interrupted again: quit without saving; --resume continues from the last checkpoint",
              file=sys.stderr)
        return 130
    if result.stopped:
        step = int(np.asarray(result.history[-1]["env_steps"]).reshape(-1)[0])
        saved = "checkpoint saved" if base.checkpoint_every else "no checkpoint (--checkpoint-every 0)"
        if parallel.is_primary():
            print(f"jaxsac: stopped at env step {step:,}; {saved}. Continue with the same flags and --resume",
                  file=sys.stderr, flush=True)
        return 0
    if parallel.is_primary():
        with open(os.path.join(args.out, SUMMARY_MD)) as f:
            print(f.read(), end="")
        files = (CONFIG_FILE, MEMBERS_FILE, METRICS_FILE, SUMMARY_MD, SUMMARY_CSV, RANKING_PNG)
        print(f"wrote {', '.join(os.path.join(args.out, f) for f in files)}")
    del result
    return 0


if __name__ == "__main__":
    sys.exit(main())
