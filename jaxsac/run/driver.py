"""The one host driver: every run (one agent, seeds, a sweep, replicas, processes) is
`train(cfg, members, ...)` over one compiled population program: chunks, evaluation, NaN/inf
stop, divergence warnings, checkpoints, resume, metrics and progress."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import time
from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxsac import agents, envs, sweep
from jaxsac.agents import registry
from jaxsac.config import ConfigError, TrainConfig
from jaxsac.plotting import plot_runs
from jaxsac.run import checkpoint, memory, rundir
from jaxsac.run.population import (AGENTS, Program, abstract_key, agree, all_processes, is_primary, make_mesh,
                                   make_program, population_inputs, start_backend, to_host, wait_backend)

# A loss or value estimate past this marks a diverged agent: with rewards of order 10 per step and
# gamma 0.99, healthy Q values stay under about 1e4 (losses about 1e8).
DIVERGED = 1e10
# What a resumed run may change: nothing that alters the steps already taken.
RESUMABLE = ("total_steps", "checkpoint_every", "keep_checkpoints", "checkpoint_buffer")
# Metrics of the loop (not of the agent's update), some NaN by design; counts of steps
# (`<kind>_steps` of the env's warnings too) are the loop's as well.
LOOP_METRICS = ("env_steps", "grad_steps", "episodes", "episode_return", "episode_length", "invalid_steps",
                "last_episode_return", "last_episode_env_steps_ago")


def _of_loop(name: str) -> bool:
    return name in LOOP_METRICS or name.endswith("_steps")


class RunStopped(Exception):
    """The run stopped on NaN/inf (in a metric, parameters or the physics); one line."""


@dataclasses.dataclass
class Result:
    """A finished (or stopped) run. `history`: a dict per chunk, every metric an array over the
    agents (agent m * num_seeds + k: member m, seed k)."""

    config: Any
    members: list[dict]
    program: Program
    state: Any
    history: list[dict]
    stopped: bool = False
    already_done: bool = False  # resumed at or past total_steps: nothing ran
    diverged: dict = dataclasses.field(default_factory=dict)  # agent -> "q_loss is 3e30 at env step N"

    def index(self, member: int = 0, seed: int = 0) -> int:
        if not (0 <= member < len(self.members) and 0 <= seed < self.config.num_seeds):
            raise IndexError(f"member {member}, seed {seed} out of {len(self.members)} x {self.config.num_seeds}")
        return member * self.config.num_seeds + seed

    @property
    def final_eval(self) -> Optional[np.ndarray]:
        """Final deterministic eval return, [members, seeds] (None before any evaluation)."""
        evals = [r for r in self.history if "eval_return_mean" in r]
        return None if not evals else np.asarray(evals[-1]["eval_return_mean"]).reshape(len(self.members), -1)

    def _pick(self, tree, member: int, seed: int):
        i = self.index(member, seed)
        return jax.tree.map(lambda x: x[i, 0], tree)

    def agent(self, member: int = 0, seed: int = 0):
        """That agent's state (replica 0), as numpy."""
        return to_host(jax.jit(lambda s: self._pick(s, member, seed))(self.state.agent))

    def policy(self, obs, member: int = 0, seed: int = 0, deterministic: bool = True, key=None):
        """Action in [-1, 1] from that agent for raw observations `obs`."""
        return self.program.loop.act(self._pick(self.state.agent, member, seed),
                                     self._pick(self.state.obs_stats, member, seed), jnp.asarray(obs, jnp.float32),
                                     key, deterministic)


def agents_text(n: int) -> str:
    return f"{n} agent{'s' * (n > 1)}"


def member_config(cfg, member: dict, seed_index: int = 0):
    """The single run that member `member`, seed `seed_index` of a population equals."""
    fields = sweep.member_fields(member, sweep.LR_FIELDS + tuple(member))
    return cfg.replace(**fields, seed=cfg.seed + seed_index, num_seeds=1)


def build(cfg, members: Optional[Sequence[dict]] = None, mesh=None, replicas: int = 1, devices: Optional[int] = None,
          env=None):
    """(program, members, per-agent hparams, seeds) of a population of members x cfg.num_seeds
    agents; `env`: an env already built for `cfg` (default: built from it)."""
    # The members are checked first (one-line ConfigErrors), before anything is built for them.
    members = sweep.expand(cfg, agents.make(cfg, 1, 1).sweepable, members=None if members is None else list(members))
    mesh = mesh if mesh is not None else make_mesh(devices, replicas)
    n = len(members) * cfg.num_seeds
    size = -(-n // mesh.shape[AGENTS]) * mesh.shape[AGENTS]  # padded with copies of agent 0
    try:
        program = make_program(cfg, size, mesh, replicas, env=env)
    except ValueError as error:  # an unknown env or backend, bad sizes
        raise ConfigError(" ".join(str(error).split())) from None
    agent = program.loop.agent
    hparams = [agent.hparams(cfg.replace(**sweep.member_fields(m, agent.sweepable)))
               for m in members for _ in range(cfg.num_seeds)]
    seeds = [cfg.seed + k for _ in members for k in range(cfg.num_seeds)]
    return program, members, hparams, seeds


def load_config(record: dict):
    """The config of a run record (`rundir.read_record`), in its algo's config class (a variant is
    loaded from where the record says it came from); a RunDirError where it is not one."""
    values = dict(record["config"])
    if isinstance(values.get("hidden_sizes"), list):
        values["hidden_sizes"] = tuple(values["hidden_sizes"])
    algo = values.get("algo", "v1")
    try:
        cls = registry.config_class(algo, record.get("agent")) if isinstance(algo, str) else TrainConfig
    except registry.PluginError:
        raise
    except ConfigError as error:
        raise rundir.RunDirError(f"the config.json of this run is not valid: {error}") from None
    unknown = sorted(set(values) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise rundir.RunDirError(f"the config.json of this run has an unknown field {unknown[0]!r}")
    try:
        return cls(**values)
    except (ConfigError, TypeError) as error:
        raise rundir.RunDirError(f"the config.json of this run is not valid: {error}") from None


def check_resumable(cfg, saved, run_dir: str, name: Callable[[str], str] = str) -> None:
    """A ConfigError unless `cfg` changes only what a resume may change (`saved`: the run's config);
    `name(field)` is how the message names a field (the CLI: as a flag)."""
    for field in dict.fromkeys(f.name for c in (saved, cfg) for f in dataclasses.fields(c)):
        given, old = getattr(cfg, field, None), getattr(saved, field, None)
        if given != old and field not in RESUMABLE:
            raise ConfigError(f"{name(field)} {given} conflicts with the saved config of {run_dir} ({old}); a resumed "
                              f"run may only change {', '.join(map(name, RESUMABLE))}")
    if cfg.total_steps < saved.total_steps:
        raise ConfigError(f"{name('total_steps')} can only grow on resume (saved {saved.total_steps}, given "
                          f"{cfg.total_steps})")


def restore_run(run_dir: str, step: Optional[int] = None, with_buffer: bool = False,
                eval_episodes: Optional[int] = None):
    """(program, state, metadata, record, config) of a run's checkpoint at `step` (default: the
    newest); the state's buffer is None unless `with_buffer`."""
    record = rundir.read_record(run_dir)
    cfg = load_config(record)
    if eval_episodes is not None:
        cfg = cfg.replace(eval_episodes=eval_episodes)
    program, _, hparams, _ = build(cfg, record["members"], replicas=record["replicas"])
    check_eval_memory(program, "--episodes" if eval_episodes is not None else "--eval-episodes")
    steps = checkpoint.list_steps(os.path.join(run_dir, rundir.CHECKPOINT_DIR))
    if not steps:
        raise checkpoint.CheckpointError(f"no checkpoints in {os.path.join(run_dir, rundir.CHECKPOINT_DIR)}")
    chosen = [p for s, p in steps if s == step] if step is not None else [steps[-1][1]]
    if not chosen:
        raise checkpoint.CheckpointError(f"no checkpoint at env step {step} in {run_dir}; saved steps: "
                                         f"{', '.join(str(s) for s, _ in steps)}")
    like = program.abstract_state(hparams[0])
    state, meta = checkpoint.restore(chosen[0], _like_at(like), with_buffer)
    if with_buffer and state.buffer is not None:
        state = state.replace(buffer=checkpoint.grow_buffer(state.buffer, like.buffer.capacity, program.sharding))
    return program, state, meta, record, cfg


def _finite_by_part(agent_state) -> dict:
    """For each top-level part of the agent's state: [agents] True where every value is finite."""
    out: dict = {}
    for path, x in jax.tree_util.tree_flatten_with_path(agent_state)[0]:
        if jnp.issubdtype(x.dtype, jnp.floating):
            name = jax.tree_util.keystr(path[:1]).strip(".[]'")
            ok = jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1)
            out[name] = ok & out.get(name, True)
    return out


def _like_at(abstract) -> Callable[[dict], Any]:
    """The abstract state with a checkpoint's buffer capacity (at most the run's; smaller before an extension)."""
    def like(meta):
        capacity = meta.get("buffer_capacity")
        if not (isinstance(capacity, int) and 0 < capacity <= abstract.buffer.capacity):
            raise ValueError(f"has no valid buffer_capacity in its metadata (got {capacity!r})")
        return abstract.replace(buffer=checkpoint.with_capacity(abstract.buffer, capacity))

    return like


def check_memory(program: Program, like, state_bytes: int) -> None:
    """Refuse, before anything is allocated, a state or evaluation that cannot fit (exact for the state)."""
    agents_ = agents_text(program.size)
    buffer_bytes = checkpoint.nbytes(like.buffer)
    if buffer_bytes >= state_bytes / 2:
        what = f"the replay buffer ({like.buffer.capacity:,} transitions x {agents_}) needs {{needed}}"
        hint = "lower --buffer-size, --total-steps or --num-seeds"
    else:
        what = f"the networks, optimizer and env state ({agents_}) need {{needed}}"
        hint = "lower --hidden-sizes, --num-envs or --num-seeds"
    free, where = memory.available(devices=program.mesh.local_devices)
    memory.require(state_bytes / program.mesh.size, what, hint, (free, where))
    check_eval_memory(program, "--eval-episodes", (free - state_bytes // program.mesh.size, f"{where} left for it"))


def check_eval_memory(program: Program, flag: str, limit=None) -> None:
    """Refuse an evaluation whose episodes' env states alone (all at once, every agent) cannot fit."""
    cfg, env = program.loop.config, program.loop.env
    need = checkpoint.nbytes(jax.eval_shape(env.reset, abstract_key(program.mesh))) * cfg.eval_episodes * program.size
    memory.require(need / program.mesh.size, f"evaluating {cfg.eval_episodes:,} episodes at once x "
                   f"{agents_text(program.size)} needs at least {{needed}}", f"lower {flag}",
                   limit or memory.available(devices=program.mesh.local_devices))


def compile_within_memory(program: Program, like, state_bytes: int, hparams: Optional[dict], show: bool):
    """The chunk, evaluation and (given the `hparams` of a run that starts afresh) init compiled; a
    ConfigError where the chunk or evaluation cannot fit beside the state."""
    cfg, agents_ = program.loop.config, agents_text(program.size)
    with rundir.compiling(f"compiling SAC {cfg.algo} on {cfg.env} ({agents_})", show):
        compiled = program.compile(like, hparams)
    per_device = state_bytes // program.mesh.size
    restored = hparams is None

    def check():
        programs = {k: compiled[k][0] for k in ("chunk", "eval")}
        largest = memory.largest_need(programs, dict.fromkeys(programs, per_device))
        if largest is not None:
            name, need = largest
            what = (f"evaluating {cfg.eval_episodes:,} episodes at once x {agents_}" if name == "eval"
                    else f"a chunk of {agents_}")
            hint = "lower --eval-episodes" if name == "eval" else "lower --num-envs, --batch-size, --buffer-size or --num-seeds"
            memory.require(need, what + " needs {needed} with the run's state", hint,
                           memory.available(held=per_device if restored else 0, devices=program.mesh.local_devices))

    agree(check)
    return compiled["chunk"][0], compiled["eval"][0], compiled["init"][0] if "init" in compiled else None


def train(cfg, members: Optional[Sequence[dict]] = None, *, out: Optional[str] = None, resume: bool = False,
          mesh=None, replicas: int = 1, devices: Optional[int] = None, callback: Optional[Callable[[dict], Any]] = None,
          should_stop: Optional[Callable[[], bool]] = None, show: bool = True, warnings: Sequence[str] = ()) -> Result:
    """Train len(members) x cfg.num_seeds agents for cfg.total_steps env steps each.

    `members`: per-member values of the agent's traced hyperparameters (default: the config
    itself). `out`: the run directory (written by process 0; None writes nothing), continued
    with `resume`. `callback(row)` sees every chunk's metrics; `should_stop()`, asked after
    every chunk, ends the run there with a checkpoint. Nothing is written before the run is
    checked whole (config, members, checkpoint, memory, compiled programs): a new `out` and its
    parents are created only then. `warnings`: lines printed (with `show`) once the config, env and
    memory have passed their checks, so that bad input gets its one error line alone."""
    t0 = time.perf_counter()
    # The backend starts while the env's suite is imported, not before it: on a GPU that hides its start.
    start_backend()
    envs.preload(cfg.env)
    wait_backend()
    writes = is_primary() and out is not None
    if writes:
        rundir.check_out(out, resume)
    with rundir.locked(out) if writes and resume else contextlib.nullcontext():
        run = _prepare(cfg, members, out, resume, mesh, replicas, devices, show and is_primary(), warnings)
        with rundir.created(out) if writes and not resume else contextlib.nullcontext():
            return _train(run, out, callback, should_stop, show and is_primary(), t0)


@dataclasses.dataclass
class _Run:
    """A run checked and ready: its program compiled, and a resumed run's state and rows read."""

    cfg: Any
    members: list[dict]
    program: Program
    hparams: list[dict]
    seeds: list[int]
    compiled: tuple = ()  # (run_chunk, evaluate, init) where there are steps to go
    state: Any = None  # restored; None: init from hparams and seeds
    rows: Optional[list] = None  # a resumed run's metrics.jsonl rows up to its checkpoint
    damaged: list = dataclasses.field(default_factory=list)  # (path, error) of newer checkpoints passed over
    saved: Optional[int] = None  # env step of that checkpoint
    wall0: float = 0.0


def _prepare(cfg, members, out, resume, mesh, replicas, devices, show, warnings=()) -> _Run:
    """The run's checks, reads and compiles, in one pass that writes nothing."""
    if resume:
        record = rundir.read_record(out)
        saved_cfg = load_config(record)
        cfg = cfg if cfg.impl is not None else cfg.replace(impl=saved_cfg.impl)  # the physics it started with
        check_resumable(cfg, saved_cfg, out)
    program, members, hparams, seeds = build(cfg, members, mesh, replicas, devices)
    if resume and members != record["members"]:
        raise ConfigError(f"cannot resume {out}: its members differ from the saved ones {record['members']}")
    if cfg.impl is None and getattr(program.loop.env, "impl", None):  # record the physics it chose
        cfg = cfg.replace(impl=program.loop.env.impl)
    run = _Run(cfg, members, program, hparams, seeds)
    like = program.abstract_state(hparams[0])
    state_bytes = checkpoint.nbytes(like)
    agree(lambda: check_memory(program, like, state_bytes))
    for line in warnings if show else ():
        print(line, file=sys.stderr, flush=True)
    meta: dict = {}
    if resume:
        state, meta, run.damaged = checkpoint.restore_newest(os.path.join(out, rundir.CHECKPOINT_DIR), _like_at(like))
        run.saved, run.wall0 = int(meta["env_steps"]), float(meta.get("wall_time", 0.0))
        if state.buffer is None:
            state = state.replace(buffer=checkpoint.empty_buffer(like.buffer, program.sharding))
        run.state = state.replace(buffer=checkpoint.grow_buffer(state.buffer, like.buffer.capacity, program.sharding))
        run.rows = [r for r in rundir.read_rows(out) if r["env_steps"] <= run.saved]
    done, total = run.saved or 0, program.total_steps
    if done < total:
        if show:
            agents_ = agents_text(len(seeds))
            if resume:
                note = "" if meta.get("has_buffer") else " (its checkpoint has no replay buffer: it refills from here)"
                print(f"jaxsac: resuming {out} at env step {done:,} of {total:,} ({agents_}){note}", file=sys.stderr,
                      flush=True)
            else:
                print(f"jaxsac: training SAC {cfg.algo} on {cfg.env} for {total:,} env steps x {agents_}"
                      + (f"; run directory {out}" if out else ""), file=sys.stderr, flush=True)
        fresh = hparams[0] if run.state is None else None  # a restored state needs no init compiled
        run.compiled = compile_within_memory(program, like, state_bytes, fresh, show)
    return run


def _train(run: _Run, out, callback, should_stop, show, t0) -> Result:
    cfg, members, program, state, saved, wall0 = run.cfg, run.members, run.program, run.state, run.saved, run.wall0
    history = [{k: np.asarray([np.nan if x is None else x for x in v], np.float64) if isinstance(v, list) else v
                for k, v in r.items()} for r in run.rows or []]
    writes = is_primary() and out is not None
    total, done = program.total_steps, saved or 0
    ckpt_dir = None if out is None else os.path.join(out, rundir.CHECKPOINT_DIR)

    def kept() -> str:
        if saved is None:
            return "no checkpoint had been saved yet"
        if not os.path.isdir(checkpoint.step_path(ckpt_dir, saved)):  # the run directory was deleted
            return f"its checkpoint of env step {saved:,} is gone too"
        if saved >= total:
            return f"the run's last checkpoint (env step {saved:,}) is complete"
        return f"the newest complete checkpoint is env step {saved:,}; resume from it with: jaxsac train --resume {out}"

    def writing(what: str, where: str):
        """A write of the run; its failure stops the run with one line that says what is kept."""
        return rundir.writing(what, where, kept)

    if writes:
        if run.rows is not None:  # a resume
            for path in checkpoint.remove_partial(ckpt_dir):
                print(f"jaxsac: removed {path}, left by a save that did not finish", file=sys.stderr, flush=True)
        for path, error in run.damaged:
            with writing("setting aside the damaged checkpoint", path):
                aside = checkpoint.set_aside(path)
            print(f"jaxsac: warning: {error}; it is kept as {aside} and the run resumes from env step {saved:,}",
                  file=sys.stderr, flush=True)
        if run.rows is not None:
            with writing("writing", os.path.join(out, rundir.METRICS_FILE)):
                rundir.keep_rows(out, run.rows)
        with writing("writing", os.path.join(out, rundir.CONFIG_FILE)):
            rundir.write_record(out, cfg, members, program.replicas, registry.origin(cfg.algo))
    if done >= total:  # only a resumed run (a fresh one has total >= 1 steps to go), its state restored
        return Result(cfg, members, program, state, history, already_done=True)
    run_chunk, evaluate, init = run.compiled
    if state is None:
        state = init(*population_inputs(program, run.hparams, run.seeds))
    num_agents, num_members = len(run.seeds), len(members)
    log = None
    if writes:
        with writing("writing", os.path.join(out, rundir.METRICS_FILE)):
            log = rundir.MetricsLog(out, num_members, saved)
    progress = rundir.Progress(total, done, f"SAC {cfg.algo}", show)
    finite = jax.jit(_finite_by_part)
    result = Result(cfg, members, program, state, history)
    last_eval, last_ckpt = done // cfg.eval_every, done // cfg.checkpoint_every
    # The env's warned-about steps (`RawEnv.step_warnings`): said at the first chunk, summed at the end.
    kinds = program.loop.env.step_warnings
    warned = dict.fromkeys(kinds, 0)

    def name(a: int) -> str:
        m, k = divmod(a, cfg.num_seeds)
        return f"member {m}, seed {cfg.seed + k}" if num_members > 1 else f"seed {cfg.seed + k}"

    failed = True
    try:
        while done < total:
            tc = time.perf_counter()
            state, metrics = run_chunk(state)
            metrics = {k: v[:num_agents, 0] for k, v in to_host(metrics).items()}
            chunk_s = time.perf_counter() - tc
            step = int(metrics.pop("env_steps")[0])
            row = {"env_steps": step, "grad_steps": int(metrics.pop("grad_steps")[0]),
                   "steps_per_second": (step - done) / max(chunk_s, 1e-9)}
            row.update(metrics)
            chunk_steps, done = step - done, step
            bad = _first_bad(row, to_host(finite(state.agent)), num_agents)
            if bad is not None:
                what, a = bad
                last = (f"the last good checkpoint (env step {saved:,}) is kept in {ckpt_dir}" if saved is not None
                        else "no checkpoint had been saved yet")
                raise RunStopped(f"{what} at env step {step:,} ({name(a)}); the run stopped without saving it and {last}")
            if done // cfg.eval_every > last_eval or done >= total:
                last_eval = done // cfg.eval_every
                row.update({k: v[:num_agents] for k, v in to_host(evaluate(state)).items()})
            row["wall_time"] = wall0 + time.perf_counter() - t0
            for a in range(num_agents):
                loss = next(((k, v[a]) for k, v in row.items() if not _of_loop(k) and not k.startswith("eval_")
                             and np.ndim(v) == 1 and abs(v[a]) > DIVERGED), None)
                if loss is not None and a not in result.diverged:
                    result.diverged[a] = f"{loss[0]} is {loss[1]:.3g} at env step {step:,}"
                    if show:
                        print(f"jaxsac: warning: {name(a)} is diverging: {result.diverged[a]} (no healthy run passes "
                              f"|x| > {DIVERGED:.0e})", file=sys.stderr, flush=True)
            for kind, (what, detail, see) in kinds.items():
                n = int(np.sum(row[f"{kind}_steps"]))
                if show and n and not warned[kind]:
                    print(f"jaxsac: {what}{detail} in {_share(n, chunk_steps * num_agents)} of the chunk to env step "
                          f"{step:,}; metrics.jsonl counts them ({kind}_steps); {see}", file=sys.stderr, flush=True)
                warned[kind] += n
            history.append(row)
            if log is not None:
                with writing("writing", log.path):
                    log.write({k: v for k, v in row.items() if k != "eval_returns"})
            progress.update(row)
            if callback is not None:
                callback(row)
            stop = done < total and should_stop is not None and not all_processes(not should_stop())
            if done // cfg.checkpoint_every > last_ckpt or done >= total or stop:
                last_ckpt = done // cfg.checkpoint_every
                if ckpt_dir is not None:
                    with writing(f"saving the checkpoint of env step {done:,} to", checkpoint.step_path(ckpt_dir, done)):
                        checkpoint.save(ckpt_dir, state, {"env_steps": done, "wall_time": wall0 + time.perf_counter() - t0},
                                        keep=cfg.keep_checkpoints, with_buffer=cfg.checkpoint_buffer)
                    saved = done
            if stop:
                result.stopped = True
                break
        failed = False
    finally:
        progress.close()
        result.state = state
        if log is not None:
            # After a failure (a write, NaN, Ctrl-C) that one is said: on a full disk these fail too, unsaid.
            curves = os.path.join(out, rundir.CURVES_FILE)
            with contextlib.suppress(OSError) if failed else writing("writing", log.path):
                log.close()
            try:
                with contextlib.suppress(OSError) if failed else writing("writing", curves):
                    plot_runs([out], curves)
            except ValueError as error:  # nothing to plot yet, or the run directory is gone
                if not failed:
                    print(f"jaxsac: no {rundir.CURVES_FILE}: {error}", file=sys.stderr)
    for kind, n in warned.items():
        if show and n:
            print(f"jaxsac: {kinds[kind][0]} in {_share(n, (done - (run.saved or 0)) * num_agents)} of the run",
                  file=sys.stderr, flush=True)
    if writes and num_members > 1 and not result.stopped:
        with writing("writing the sweep's summary in", out):
            sweep.write_summary(out, result)
    return result


def _share(n: int, steps: int) -> str:
    return f"{n:,} of {steps:,} env steps ({100 * n / max(steps, 1):.1f}%)"


def _first_bad(row: dict, finite: dict, n: int) -> Optional[tuple[str, int]]:
    """(what, agent) of the first NaN/inf in the chunk's metrics, the physics or the agent's state."""
    invalid = np.asarray(row.get("invalid_steps", np.zeros(n)))
    if invalid.any():
        a = int(np.flatnonzero(invalid)[0])
        return f"the physics went NaN or inf in {int(invalid[a])} env steps (the env's state is invalid)", a
    for name, values in row.items():
        if _of_loop(name) or np.ndim(values) != 1:
            continue
        bad = np.flatnonzero(~np.isfinite(np.asarray(values, np.float64)))
        if bad.size:
            return f"{name} is {values[bad[0]]}", int(bad[0])
    for part, ok in finite.items():
        ok = np.asarray(ok)[:n]
        if not ok.all():
            return f"{part}: not finite", int(np.flatnonzero(~ok)[0])
    return None
