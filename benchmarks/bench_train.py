"""End-to-end training, jaxsac against Brax's SAC in the same run, same configuration.

Default configuration (the Brax-notebook style halfcheetah run): generalized backend, 1M env
steps, 128 envs, 32 gradient updates per iteration (one step of all envs), batch 512, lr 6e-4,
gamma 0.99, observation normalization, buffer 1,048,576, 8192 warm-up transitions, SAC v2,
2x256 networks, Brax's temperature and std (target entropy -|A|/2, temperature learning rate
3e-4, std = softplus(x) + 0.001): jaxsac's `brax-halfcheetah` preset. Both evaluate on 128
deterministic episodes every `--eval-every` env steps (100,000) and at the end.

    python benchmarks/bench_train.py --impl jaxsac brax --out benchmarks/results/train_h100.json
    python benchmarks/bench_train.py --impl floor          # the env alone at the same num_envs
    python benchmarks/bench_train.py --impl jaxsac --num-seeds 32 --total-steps 200000
    python benchmarks/bench_train.py --impl floor jaxsac --num-envs 128 512 2048 4096   # env scaling
    python benchmarks/bench_train.py --impl jaxsac --num-seeds 1 8 32 64                # seed scaling
    python benchmarks/bench_train.py --impl jaxsac --profile /tmp/trace   # trace of one chunk
    python benchmarks/bench_train.py --impl jaxsac brax --total-steps 25600 --chunk-steps 6400 \
        --brax-evals 3 --eval-every 1000000 --eval-episodes 16 --profile /tmp/trace   # both, compared

Wall-clock includes compilation; jaxsac's compile time is measured exactly (ahead-of-time
`lower().compile()` of each program), Brax's is estimated as its first epoch minus the median
of the later ones (`compile_s`, with two epochs or more) and measured from JAX's own compile
events (`compile_measured_s`: tracing, lowering and XLA compiling, wherever they fall).

Time-to-return: every training row has an `eval_curve`, one point per evaluation, with the env
steps, the deterministic eval return (jaxsac: per seed and their mean), `wall_s` (seconds
since the run started, compile included), `eval_s` (that evaluation's own seconds) and
`train_wall_s` (wall_s minus the seconds of every evaluation so far: the run as if it had not
evaluated). jaxsac evaluates at the first chunk end past every multiple of `--eval-every`
and after the last chunk; its evaluation program is compiled with the others, before the
run. Brax evaluates `num_evals` times (`--brax-evals`; by default total steps / eval-every + 1,
the first at step 0), and its `eval_s` is Brax's own `eval/epoch_eval_time`, which holds the
evaluation's compile in its first evaluation; each point also keeps Brax's
`training/walltime` (its prefill and epochs, their compile included, nothing else).
`benchmarks/ttr.py` reads these curves.

Profiles (`--profile DIR`): jaxsac's trace holds its first chunk past warm-up; Brax's holds its
second training epoch (the first compiles): the trace starts in the progress call after the
first epoch's evaluation and stops as Brax calls its next evaluation, so it holds that epoch's
one `training_epoch` program and, around it, Brax's few small programs between two
evaluations (two key splits, the metrics' mean, `env_steps` and the policy taken off the pmap
for the evaluation; on the CPU 22 small programs beside the epoch's): a few dozen kernels in
all, against thousands per iteration. Its per-iteration figures divide by the epoch's
`training_step` iterations, the env steps between the two evaluations over num_envs (Brax's
`num_training_steps_per_epoch`: ceil((total steps - prefill) / ((num_evals - 1) * num_envs)),
the prefill ceil(learning_starts / num_envs) * num_envs steps), so Brax needs --brax-evals 3 or
more. The device's XLA programs in each trace are listed in its `modules`. With both arms
each trace has its own directory (DIR/jaxsac, DIR/brax) and the results file a
`profile_comparison` (profile_summary.compare, jaxsac minus Brax per iteration).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import re
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, __file__.rsplit("/benchmarks/", 1)[0])

from benchmarks.common import environment, markdown_table, write_json  # noqa: E402
from benchmarks.profile_summary import compare, print_comparison, profile_of  # noqa: E402
from jaxsac.config import ConfigError  # noqa: E402


# Brax's SAC pmaps over this axis name; under current JAX a pmap's outputs are NamedShardings on
# Mesh(devices, (BRAX_PMAP_AXIS,)).
BRAX_PMAP_AXIS = "i"


def install_brax_shim() -> None:
    """Brax 0.14.2's SAC calls `jax.device_put_replicated`, which current JAX removed. The shim
    replicates onto the mesh that Brax's pmap outputs live on: on any other mesh the policy
    parameters and evaluation state switch meshes between evaluations and Brax's evaluator
    compiles again (4 compiles in 11 evaluations on another axis name, 2 on this one)."""
    if hasattr(jax, "device_put_replicated"):
        return

    def device_put_replicated(x, devices):
        mesh = jax.sharding.Mesh(np.asarray(devices), (BRAX_PMAP_AXIS,))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(BRAX_PMAP_AXIS))
        return jax.device_put(jax.tree.map(lambda a: jnp.stack([jnp.asarray(a)] * len(devices)), x), sharding)

    jax.device_put_replicated = device_put_replicated


def jaxsac_config(args, seeds: int):
    """The TrainConfig of the benchmark's jaxsac run (`args.num_envs` a single value here): the
    `brax-halfcheetah` preset, Brax's configuration, with the command line's values."""
    from jaxsac import presets
    from jaxsac.config import TrainConfig

    values = presets.resolve("brax-halfcheetah", args.env)
    # The preset already holds v2, gamma 0.99 and normalized observations.
    values.update(
        backend=args.backend, episode_length=1000, num_seeds=seeds, seed=args.seed,
        total_steps=args.total_steps, num_envs=args.num_envs, batch_size=args.batch_size,
        buffer_size=args.buffer_size, learning_starts=args.learning_starts,
        updates_per_iteration=args.updates_per_iteration,
        policy_lr=args.lr, q_lr=args.lr,
        log_every=args.chunk_steps, eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
    )
    given = dict(alpha_lr=args.alpha_lr, target_entropy=args.target_entropy, log_std_min=args.log_std_min,
                 log_std_param=args.log_std_param, hidden_sizes=tuple(args.hidden) if args.hidden else None,
                 q_layer_norm=args.q_layer_norm or None, matmul_dtype=args.matmul_dtype)
    values.update({name: value for name, value in given.items() if value is not None})
    return TrainConfig(**values)


# A critic loss above this in any chunk marks a diverged agent (learning agents stay under
# about 100 at this configuration; the diverged ones measured went past 1e5).
DIVERGED_Q_LOSS = 1e3


def divergence(curve: list[dict], learning_starts: int) -> dict:
    """Each agent's largest critic loss over the chunks that ended past warm-up (a NaN loss
    counts as infinite), and how many agents passed DIVERGED_Q_LOSS."""
    losses = [np.atleast_1d(np.asarray(c["q_loss"], np.float64)) for c in curve
              if np.min(c["env_steps"]) > learning_starts]
    if not losses:
        return {"peak_q_loss": [], "diverged_seeds": 0}
    peak = np.max(np.nan_to_num(np.stack(losses), nan=np.inf), axis=0)
    return {"peak_q_loss": peak.tolist(), "diverged_seeds": int(np.sum(peak > DIVERGED_Q_LOSS))}


def run_jaxsac(args, seeds: int, on_chunk=None, cfg=None, members=None, env=None) -> dict:
    """One jaxsac run, evaluated at the first chunk end past every multiple of `cfg.eval_every`
    env steps and after the last chunk. `on_chunk(row)` gets the row so far after every chunk
    (`partial`: the compile and chunk times, the curves), so a run stopped part-way still
    leaves those. `cfg`: the run's TrainConfig (default: this benchmark's, from `args`);
    `members`: a sweep's members (each trained with `seeds` seeds; every agent's numbers are in
    the lists, member-major); `env`: an env built by the caller (default: the config's)."""
    from jaxsac.run import driver
    from jaxsac.run.population import population_inputs

    cfg = jaxsac_config(args, seeds) if cfg is None else cfg
    profile = getattr(args, "profile", None)
    t0 = time.perf_counter()
    program, members, hparams, seed_list = driver.build(cfg, members, env=env)
    agents = len(seed_list)  # members x seeds
    tc = time.perf_counter()
    # The chunk, evaluation and init as a run compiles them (side by side in threads on a GPU);
    # `--init-after`: init as one program after the others, as runs did before 2026-12-20.
    init_after = getattr(args, "init_after", False)
    compiled = program.compile(program.abstract_state(hparams[0]), None if init_after else hparams[0])
    inputs = population_inputs(program, hparams, seed_list)
    if init_after:
        t = time.perf_counter()
        compiled["init"] = (program.init.lower(*inputs).compile(), time.perf_counter() - t)
    run_chunk, evaluate, init = compiled["chunk"][0], compiled["eval"][0], compiled["init"][0]
    # Each program's own compile time (overlapping ones when compiled in threads).
    program_compile_s = {name: seconds for name, (_, seconds) in compiled.items()}
    compile_s = time.perf_counter() - tc
    state = init(*inputs)
    jax.block_until_ready(state)
    trainer = program.loop
    chunk_times, curve, eval_curve = [], [], []
    evaluated_s = 0.0  # seconds of every evaluation so far
    last_bucket = 0
    # The traced chunk is the first that starts past warm-up, where every iteration updates.
    profiled = min(trainer.num_chunks - 1, -(-cfg.learning_starts // trainer.steps_per_chunk)) if profile else None
    for i in range(trainer.num_chunks):
        t = time.perf_counter()
        with jax.profiler.trace(profile) if i == profiled else contextlib.nullcontext():
            state, metrics = run_chunk(state)
            jax.block_until_ready(metrics)
        chunk_times.append(time.perf_counter() - t)
        metrics = {k: np.asarray(v)[:agents, 0] for k, v in jax.device_get(metrics).items()}  # replica 0 of each agent
        # A few scalars per chunk, so a run that does not learn shows where it went wrong.
        curve.append({k: np.asarray(metrics[k]).tolist() for k in
                      ("env_steps", "episode_return", "q_loss", "q_mean", "alpha", "entropy", "invalid_steps")
                      if k in metrics})
        print("chunk", {k: np.round(np.mean(v), 4).item() for k, v in curve[-1].items()},
              f"{chunk_times[-1]:.1f}s", flush=True)
        done = int(np.asarray(metrics["env_steps"]).reshape(-1)[0])
        if done // cfg.eval_every > last_bucket or i == trainer.num_chunks - 1:
            last_bucket = done // cfg.eval_every
            t = time.perf_counter()
            ev = jax.device_get(evaluate(state))
            now = time.perf_counter()
            evaluated_s += now - t
            returns = np.asarray(ev["eval_return_mean"], np.float64)[:agents].tolist()
            eval_curve.append({"env_steps": done, "eval_returns": returns, "eval_return_mean": float(np.mean(returns)),
                               "wall_s": now - t0, "eval_s": now - t, "train_wall_s": now - t0 - evaluated_s})
            print("eval", {k: np.round(v, 1).tolist() for k, v in eval_curve[-1].items()}, flush=True)
        if on_chunk is not None:
            on_chunk({"impl": "jaxsac", "seeds": seeds, "partial": True, "chunks_done": i + 1,
                      "chunks": trainer.num_chunks, "compile_s": compile_s, "program_compile_s": program_compile_s,
                      "chunk_times_s": chunk_times, "curve": curve, "eval_every": cfg.eval_every,
                      "eval_curve": eval_curve, "profiled_chunk": profiled, **divergence(curve, cfg.learning_starts),
                      **training_rate(chunk_times, trainer.steps_per_chunk, cfg.learning_starts, agents)})
    total_s = time.perf_counter() - t0
    returns = eval_curve[-1]["eval_returns"]
    buffer_bytes = int(sum(x.nbytes for x in jax.tree.leaves(state.buffer.data))) // agents
    ideal = buffer_ideal_bytes(state)
    return {
        "impl": "jaxsac", "seeds": seeds, "members": members, "agents": agents, "init_after": init_after,
        "temperature": {"target_entropy": cfg.target_entropy_for(trainer.env.action_size), "alpha_lr": cfg.alpha_lr,
                        "log_std_min": cfg.log_std_min, "log_std_param": cfg.log_std_param},
        "env_steps": trainer.total_steps, "total_s": total_s,
        # eval_s: every evaluation's seconds together (`evals` of them; the last is the final one).
        "setup_s": tc - t0, "compile_s": compile_s, "program_compile_s": program_compile_s, "train_s": sum(chunk_times),
        "eval_s": evaluated_s, "evals": len(eval_curve),
        "without_compile_s": total_s - compile_s, "train_wall_s": total_s - evaluated_s,
        "env_steps_per_s": trainer.total_steps * agents / sum(chunk_times),
        **training_rate(chunk_times, trainer.steps_per_chunk, cfg.learning_starts, agents),
        "eval_return_mean": float(np.mean(returns)), "eval_returns": returns,
        "eval_every": cfg.eval_every, "eval_curve": eval_curve,
        "chunk_times_s": chunk_times, "curve": curve, "buffer_bytes_per_agent": buffer_bytes, "buffer_ideal_bytes": ideal,
        "buffer_overhead": buffer_bytes / ideal - 1.0,
        # The traced chunk runs slower: leave it out when comparing chunk times.
        "profiled_chunk": profiled,
        "final_q_loss": np.asarray(metrics["q_loss"]).tolist(), **divergence(curve, cfg.learning_starts),
        "profile": profile_of(profile, trainer.iterations_per_chunk) if profile else None,
    }


def training_rate(chunk_times: list[float], steps_per_chunk: int, learning_starts: int, seeds: int) -> dict:
    """Env steps/s of the chunks that start past warm-up (every iteration in them updates), the
    steady training rate that Brax's epochs are compared with; per agent and of all agents.
    None while no such chunk has run."""
    first = -(-learning_starts // steps_per_chunk)
    times = chunk_times[first:]
    if not times:
        return {"train_env_steps_per_s_per_agent": None, "train_env_steps_per_s": None}
    per_agent = steps_per_chunk * len(times) / sum(times)
    return {"train_env_steps_per_s_per_agent": per_agent, "train_env_steps_per_s": per_agent * seeds}


def buffer_ideal_bytes(state) -> int:
    """Raw bytes of the stored fields of one agent's buffer (float32 obs, action, reward,
    next_obs, terminated per slot), the floor any buffer layout must hold."""
    data = state.buffer.data
    per_row = sum(int(np.prod(x.shape[3:])) * x.dtype.itemsize for x in jax.tree.leaves(data))
    return per_row * data.obs.shape[2]


# JAX's duration events for tracing, lowering to MLIR and XLA's compile (jax._src.dispatch).
COMPILE_EVENTS = ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/jaxpr_to_mlir_module_duration",
                  "/jax/core/compile/backend_compile_duration")


class CompileClock:
    """When JAX traced, lowered and compiled while registered: each compile event is an interval
    ending when JAX reports it (perf_counter seconds); `within` counts the union of the
    intervals, so a trace nested in another counts once."""

    def __init__(self):
        self.intervals: list[tuple[float, float]] = []

    def __call__(self, event: str, duration: float, **kwargs) -> None:
        if event in COMPILE_EVENTS:
            now = time.perf_counter()
            self.intervals.append((now - duration, now))

    def within(self, start: float = -np.inf, end: float = np.inf) -> float:
        total, reach = 0.0, -np.inf
        for a, b in sorted((max(a, start), min(b, end)) for a, b in self.intervals):
            if b <= a:
                continue
            if a > reach:
                total, reach = total + b - a, b
            elif b > reach:
                total, reach = total + b - reach, b
        return total

    def __enter__(self):
        jax.monitoring.register_event_duration_secs_listener(self)
        return self

    def __exit__(self, *exc):
        unregister = getattr(jax.monitoring, "unregister_event_duration_listener", None)
        if unregister is not None:
            unregister(self)
        return False


class CacheLog(logging.Handler):
    """JAX's persistent compilation cache while open: per program compiled, its module name,
    whether the cache held it and the cache key (JAX logs both at DEBUG level, in
    jax._src.compiler). A program that misses in a run after one that wrote it has a key that
    changed between processes. The logger's warnings still reach its usual handlers."""

    PATTERN = re.compile(r"^(Persistent compilation cache hit|PERSISTENT COMPILATION CACHE MISS) for '([^']*)' "
                         r"with key '?([^']*)'?$")

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.programs: list[dict] = []
        self._logger = logging.getLogger("jax._src.compiler")

    def emit(self, record: logging.LogRecord) -> None:
        match = self.PATTERN.match(record.getMessage())
        if match:
            self.programs.append({"module": match.group(2), "hit": match.group(1).endswith("hit"),
                                  "key": match.group(3)})
        if record.levelno >= self._level:
            self._logger.parent.handle(record)

    def __enter__(self):
        self._level, self._propagate = self._logger.getEffectiveLevel(), self._logger.propagate
        self._own_level = self._logger.level
        self._logger.addHandler(self)
        self._logger.setLevel(logging.DEBUG)
        self._logger.propagate = False  # DEBUG records stop here; the others are handed on in emit
        return self

    def __exit__(self, *exc):
        self._logger.removeHandler(self)
        self._logger.setLevel(self._own_level)
        self._logger.propagate = self._propagate
        return False


def brax_num_evals(args) -> list[int]:
    """Brax's num_evals for each of `args.brax_seeds`: `--brax-evals` (one value for every seed,
    or one per seed), by default an evaluation every `--eval-every` env steps and at step 0."""
    evals = args.brax_evals or [args.total_steps // args.eval_every + 1]
    if len(evals) == 1:
        evals = evals * len(args.brax_seeds)
    if len(evals) != len(args.brax_seeds):
        raise ConfigError(f"--brax-evals takes one value or one per --brax-seeds ({len(args.brax_seeds)}), "
                          f"got {len(evals)}")
    if min(evals) < 1:
        raise ConfigError(f"--brax-evals must be >= 1, got {min(evals)}")
    return evals


def brax_epoch_iterations(total_steps: int, num_envs: int, learning_starts: int, num_evals: int) -> int:
    """`training_step` iterations in each of Brax's SAC epochs (its `num_training_steps_per_epoch`,
    action_repeat 1): the steps after the prefill over num_evals - 1 epochs, rounded up."""
    prefill = -(-learning_starts // num_envs) * num_envs
    return -(-(total_steps - prefill) // (max(num_evals - 1, 1) * num_envs))


class BraxEpochTrace:
    """A jax.profiler trace of Brax's second training epoch alone: started by the progress call
    after the first epoch's evaluation, stopped by the next call of Brax's evaluator (hooked in
    `brax_evaluations_call`), so neither compile nor evaluation is in it."""

    def __init__(self, trace_dir: str):
        self.trace_dir, self.epochs, self.active = trace_dir, 0, False
        self.steps: list[int] = []  # env steps at the traced epoch's start and end

    def after_progress(self, step: int, metrics: dict) -> None:
        if "training/sps" not in metrics:  # the evaluation at step 0, before any epoch
            return
        self.epochs += 1
        if self.epochs in (1, 2):
            self.steps.append(step)
        if self.epochs == 1:
            jax.profiler.start_trace(self.trace_dir)
            self.active = True

    def before_evaluation(self) -> None:
        if self.active:
            jax.profiler.stop_trace()
            self.active = False

    def iterations(self, num_envs: int) -> int:
        return (self.steps[1] - self.steps[0]) // num_envs


@contextlib.contextmanager
def brax_evaluations_call(hook):
    """Brax's evaluator calls `hook()` before each evaluation while inside."""
    from brax.training import acting

    original = acting.Evaluator.run_evaluation

    def run_evaluation(self, *a, **k):
        hook()
        return original(self, *a, **k)

    acting.Evaluator.run_evaluation = run_evaluation
    try:
        yield
    finally:
        acting.Evaluator.run_evaluation = original


def check_brax_profile(args) -> None:
    """Brax's traced epoch is its second: refused before anything runs with fewer."""
    if args.profile and "brax" in args.impl and brax_num_evals(args)[0] < 3:
        raise ConfigError("--profile traces Brax's second epoch (the first compiles): --brax-evals must be >= 3 "
                          f"for the first of --brax-seeds, got {brax_num_evals(args)[0]}")


def run_brax(args, seed: int, num_evals: int, on_eval=None) -> dict:
    """One Brax SAC run of `num_evals` evaluations; `on_eval(row)` gets the row so far after
    each (`partial`), so a run stopped part-way leaves its curve. With `args.profile`, a trace
    of its second epoch (BraxEpochTrace), summarized per `training_step` iteration."""
    install_brax_shim()
    from brax.training.agents.sac import train as brax_sac

    env = brax_env(args)
    stamps = []  # (perf_counter, env steps, scalar metrics) at each progress call: after each evaluation
    prefill_steps = -(-args.learning_starts // args.num_envs) * args.num_envs
    tracer = BraxEpochTrace(args.profile) if args.profile else None

    with CompileClock() as clock, (brax_evaluations_call(tracer.before_evaluation) if tracer
                                   else contextlib.nullcontext()):
        t0 = time.perf_counter()

        def progress(step, metrics):
            stamps.append((time.perf_counter(), int(step), {k: float(v) for k, v in metrics.items()
                                                             if np.ndim(v) == 0}))
            if on_eval is not None:
                on_eval({"impl": "brax", "seeds": 1, "seed": seed, "partial": True, "num_evals": num_evals,
                         **brax_timeline(stamps, t0, clock, prefill_steps)})
            if tracer is not None:  # last: the trace holds Brax's program, not this callback
                tracer.after_progress(int(step), metrics)

        try:
            _, _, metrics = brax_sac.train(
                environment=env, num_timesteps=args.total_steps, episode_length=1000, num_envs=args.num_envs,
                learning_rate=args.lr, discounting=0.99, seed=seed, batch_size=args.batch_size,
                num_evals=num_evals, normalize_observations=True, reward_scaling=1.0, tau=0.005,
                min_replay_size=args.learning_starts, max_replay_size=args.buffer_size,
                grad_updates_per_step=args.updates_per_iteration, deterministic_eval=True,
                num_eval_envs=args.eval_episodes, progress_fn=progress,
            )
        finally:
            if tracer is not None:
                tracer.before_evaluation()  # a run stopped mid-epoch still ends its trace
        total_s = time.perf_counter() - t0
    walltimes = [m.get("training/walltime") for _, _, m in stamps if "training/walltime" in m]
    epochs = np.diff([0.0] + walltimes).tolist() if walltimes else []
    compile_est = (epochs[0] - statistics.median(epochs[1:])) if len(epochs) > 1 else None
    timeline = brax_timeline(stamps, t0, clock, prefill_steps)
    profile = None
    if tracer is not None:
        # Brax's own step count across the epoch (brax_epoch_iterations(...) of them).
        profile = profile_of(args.profile, tracer.iterations(args.num_envs))
    return {
        "impl": "brax", "seeds": 1, "seed": seed, "num_evals": num_evals,
        "env_steps": stamps[-1][1] if stamps else None, "total_s": total_s,
        # The first epoch (with the prefill before it) minus the median later one; None with one epoch.
        "compile_s": compile_est,
        "without_compile_s": total_s - compile_est if compile_est is not None else None,
        "eval_return_mean": float(metrics["eval/episode_reward"]),
        "epoch_training_s": epochs,
        # Seconds from the start of train() to each progress call (one per evaluation), and the
        # part of the wall-clock outside the training epochs (evaluations, their compile, setup).
        "progress_s": [t - t0 for t, _, _ in stamps],
        "outside_training_s": total_s - sum(epochs) if epochs else None,
        "curve": [{"env_steps": step, "eval_return": m["eval/episode_reward"]}
                  for _, step, m in stamps if "eval/episode_reward" in m],
        # Brax's own rate of its last epoch (its compile included when it is the only one).
        "env_steps_per_s": float(metrics.get("training/sps", np.nan)),
        "compile_measured_s": clock.within(t0, t0 + total_s),
        **timeline,
        # The traced epoch (its index in epoch_training_s) runs slower: leave it out of epoch times.
        "profiled_epoch": 1 if profile else None,
        "profile": profile,
    }


def brax_timeline(stamps: list, t0: float, clock: CompileClock, prefill_steps: int) -> dict:
    """Brax's evaluation curve against wall-clock, and its training rate without compile.

    Each evaluation ends at its progress call and lasted Brax's `eval/epoch_eval_time`; the
    epoch before it ended where the evaluation began and lasted its env steps over Brax's
    `training/sps` (the epoch alone, not the prefill). The compile that JAX reports inside each
    window is counted apart."""
    eval_curve, evaluated_s, epochs = [], 0.0, []
    previous = None
    for t, step, m in stamps:
        eval_s = m.get("eval/epoch_eval_time", 0.0)
        evaluated_s += eval_s
        if "training/sps" in m:
            steps = step - (prefill_steps if previous is None else previous)
            end = t - eval_s
            seconds = steps / m["training/sps"]
            epochs.append((steps, seconds, clock.within(end - seconds, end)))
            previous = step
        eval_curve.append({"env_steps": step, "eval_return": m.get("eval/episode_reward"), "wall_s": t - t0,
                           "eval_s": eval_s, "eval_compile_s": clock.within(t - eval_s, t),
                           "training_walltime": m.get("training/walltime"), "train_wall_s": t - t0 - evaluated_s})
    steps = sum(e[0] for e in epochs)
    pure = sum(e[1] - e[2] for e in epochs)
    return {"eval_curve": eval_curve, "epoch_compile_measured_s": [e[2] for e in epochs],
            "eval_s": evaluated_s, "evals": len(eval_curve),
            # Env steps/s of the epochs with the compile inside them taken out (the prefill's
            # warm-up steps are not in them), against jaxsac's chunks past warm-up.
            "train_env_steps_per_s_per_agent": steps / pure if epochs and pure > 0 else None}


def brax_env(args):
    """Brax's own env of that name; a clear error where Brax has none (the embedded envs are jaxsac's only)."""
    from brax import envs as brax_envs

    try:
        return brax_envs.get_environment(args.env, backend=args.backend)
    except KeyError:
        raise ConfigError(f"--impl brax and floor need a Brax env; Brax has no {args.env!r}") from None


def run_floor(args) -> dict:
    """Env steps/s of the env alone at num_envs: Brax's raw env and jaxsac's wrapped env."""
    from jaxsac import envs

    rows = {}
    steps = args.floor_steps
    raw = brax_env(args)
    wrapped = envs.make(args.env, backend=args.backend, episode_length=1000)
    key = jax.random.key(0)
    actions = jax.random.uniform(key, (steps, args.num_envs, raw.action_size), minval=-1, maxval=1)

    def raw_rollout(states, actions):
        return jax.lax.scan(lambda s, a: (jax.vmap(raw.step)(s, a), None), states, actions)[0]

    def wrapped_rollout(states, actions):
        return jax.lax.scan(lambda s, a: (wrapped.step_batch(s, a)[0], None), states, actions)[0]

    keys = jax.random.split(key, args.num_envs)
    for name, fn, states in (
        ("brax_raw", raw_rollout, jax.vmap(raw.reset)(keys)),
        ("jaxsac_env", wrapped_rollout, jax.vmap(wrapped.reset)(keys)),
    ):
        f = jax.jit(fn)
        t = time.perf_counter()
        jax.block_until_ready(f(states, actions))
        first = time.perf_counter() - t
        times = []
        for _ in range(3):
            t = time.perf_counter()
            jax.block_until_ready(f(states, actions))
            times.append(time.perf_counter() - t)
        sps = steps * args.num_envs / statistics.median(times)
        rows[name] = {"env_steps_per_s": sps, "compile_s": first - statistics.median(times),
                      "seconds_for_total_steps": args.total_steps / sps}
    return {"impl": "floor", "num_envs": args.num_envs, **rows}


def parser(add_help: bool = True) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], add_help=add_help)
    p.add_argument("--impl", nargs="+", default=["jaxsac", "brax"], choices=["jaxsac", "brax", "floor"])
    p.add_argument("--env", default="halfcheetah")
    p.add_argument("--backend", default="generalized", help="Brax physics backend; 'none' for envs without one")
    p.add_argument("--total-steps", type=int, default=1_000_000)
    p.add_argument("--num-envs", type=int, nargs="+", default=[128],
                   help="envs per agent; several values make a scaling sweep at fixed total steps")
    p.add_argument("--batch-size", type=int, default=512)
    p.add_argument("--updates-per-iteration", type=int, default=32)
    p.add_argument("--lr", type=float, default=6e-4)
    p.add_argument("--buffer-size", type=int, default=1_048_576)
    p.add_argument("--learning-starts", type=int, default=8192)
    p.add_argument("--eval-episodes", type=int, default=128)
    p.add_argument("--floor-steps", type=int, default=1000, help="floor: env steps per timed rollout")
    p.add_argument("--chunk-steps", type=int, default=50_000, help="jaxsac env steps per compiled chunk")
    p.add_argument("--eval-every", type=int, default=100_000,
                   help="env steps between evaluations (jaxsac: the first chunk end past each multiple, and the end; "
                   "Brax: the default num_evals)")
    p.add_argument("--brax-evals", type=int, nargs="+", default=None,
                   help="Brax num_evals (epochs + 1; one value, or one per --brax-seeds); default "
                   "total steps / --eval-every + 1")
    p.add_argument("--num-seeds", type=int, nargs="+", default=[1], help="jaxsac: agents vmapped in one run")
    p.add_argument("--brax-seeds", type=int, nargs="+", default=[0])
    p.add_argument("--seed", type=int, default=0)
    # The temperature and std default to Brax's SAC's (the preset's): target entropy -|A|/2, alpha
    # learning rate 3e-4, std = softplus(x) + 0.001. The v2 paper's, for A/B runs:
    # --target-entropy -6 --alpha-lr 6e-4 --log-std-min -20 --log-std-param clip (halfcheetah).
    p.add_argument("--target-entropy", type=float, default=None, help="jaxsac: default -|A|/2")
    p.add_argument("--alpha-lr", type=float, default=None, help="jaxsac: default 3e-4")
    p.add_argument("--hidden", type=int, nargs="+", default=None,
                   help="jaxsac: hidden layer widths, default the preset's (256 256, Brax's); for toy runs")
    p.add_argument("--log-std-min", type=float, default=None, help="jaxsac: lower log-std bound, default log 0.001")
    p.add_argument("--q-layer-norm", action="store_true", help="jaxsac: LayerNorm in the Q networks (Brax's: none)")
    p.add_argument("--matmul-dtype", choices=["float32", "bfloat16"], default=None,
                   help="jaxsac: input type of the hidden layers' matrix products (default float32)")
    p.add_argument("--init-after", action="store_true",
                   help="jaxsac: compile init as one program after the chunk and evaluation, not beside them (an A/B)")
    p.add_argument("--log-std-param", choices=["clip", "softplus"], default=None,
                   help="jaxsac: clamp the log-std head, or std = softplus(head) + exp(--log-std-min) (Brax's form, "
                   "the default)")
    # On NVIDIA GPUs XLA may run float32 matmuls in TF32 by default; the CPU runs them in full
    # float32. "highest" forces full float32 for both implementations of the run.
    p.add_argument("--matmul-precision", default=None, choices=["default", "high", "highest"],
                   help="jax_default_matmul_precision for every implementation in the run")
    p.add_argument("--profile", default=None,
                   help="write a jax.profiler trace here and summarize it per iteration: jaxsac's first chunk past "
                   "warm-up, Brax's second epoch (needs --brax-evals >= 3); with both, in DIR/jaxsac and "
                   "DIR/brax, compared in `profile_comparison`")
    p.add_argument("--out", default=None)
    return p


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if args.floor_steps < 1:
        print(f"error: --floor-steps must be at least 1, got {args.floor_steps}", file=sys.stderr)
        return 2
    if args.eval_every < 1:
        print(f"error: --eval-every must be at least 1, got {args.eval_every}", file=sys.stderr)
        return 2
    if args.backend == "none":
        args.backend = None
    if args.matmul_precision is not None:
        jax.config.update("jax_default_matmul_precision", args.matmul_precision)
    env_info = environment()

    def save(rows: list[dict], complete: bool) -> str:
        table = markdown_table([r for r in rows if r["impl"] != "floor"],
                               ["impl", "num_envs", "seeds", "env_steps", "total_s", "compile_s", "without_compile_s",
                                "evals", "eval_s", "train_env_steps_per_s_per_agent", "eval_return_mean",
                                "diverged_seeds", "buffer_overhead"])
        comparison = profile_comparison(rows)
        write_json(args.out, {"benchmark": "train", "environment": env_info, "args": vars(args),
                              "complete": complete, "rows": rows, "table": table,
                              **({"profile_comparison": comparison} if comparison else {})})
        return table

    try:
        if "brax" in args.impl:
            brax_num_evals(args)  # refused before anything runs
            check_brax_profile(args)
        # The file is rewritten after every finished row, every jaxsac chunk and every Brax
        # evaluation: a run stopped part-way keeps those, and what its unfinished run got through.
        rows = run_all(args, on_row=lambda rows: save(rows, complete=False))
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(save(rows, complete=True))
    comparison = profile_comparison(rows)
    if comparison:
        print_comparison(comparison)
    return 0


def profile_comparison(rows: list[dict]) -> dict | None:
    """jaxsac's profile against Brax's per iteration (profile_summary.compare), where both arms were profiled."""
    profiled = {}
    for row in rows:
        if row.get("profile") and not row.get("partial"):
            profiled.setdefault(row["impl"], row["profile"])
    if not {"jaxsac", "brax"} <= set(profiled):
        return None
    return compare(profiled["jaxsac"], profiled["brax"], labels=("jaxsac", "brax"))


def run_all(args, on_row=None) -> list[dict]:
    """Every requested implementation at every num_envs (and jaxsac at every seed count).

    `on_row(rows)` is called after each finished row with all the rows so far, and after each
    jaxsac chunk and each Brax evaluation with that run's partial row last."""
    rows = []
    done = on_row or (lambda rows: None)
    # One trace per arm is enough: the first jaxsac run's and the first Brax run's, each in its
    # own directory when both are traced.
    both = {"jaxsac", "brax"} <= set(args.impl)
    traces = {impl: os.path.join(args.profile, impl) if both else args.profile
              for impl in ("jaxsac", "brax")} if args.profile else {}
    for num_envs in args.num_envs:
        one = argparse.Namespace(**{**vars(args), "num_envs": num_envs, "profile": None})
        if "floor" in args.impl:
            rows.append(run_floor(one))
            print(rows[-1], flush=True)
            done(rows)
        if "jaxsac" in args.impl:
            for seeds in args.num_seeds:
                # Saved after every chunk too: a run stopped part-way keeps its chunk times.
                partial = lambda part: done([*rows, {"num_envs": num_envs, **part}])  # noqa: E731
                traced = argparse.Namespace(**{**vars(one), "profile": traces.pop("jaxsac", None)})
                rows.append({"num_envs": num_envs, **run_jaxsac(traced, seeds, on_chunk=partial)})
                hidden = ("chunk_times_s", "curve", "eval_curve", "profile")
                print({k: v for k, v in rows[-1].items() if k not in hidden}, flush=True)
                done(rows)
        if "brax" in args.impl:
            for seed, num_evals in zip(args.brax_seeds, brax_num_evals(args)):
                partial = lambda part: done([*rows, {"num_envs": num_envs, **part}])  # noqa: E731
                traced = argparse.Namespace(**{**vars(one), "profile": traces.pop("brax", None)})
                rows.append({"num_envs": num_envs, **run_brax(traced, seed, num_evals, on_eval=partial)})
                print({k: v for k, v in rows[-1].items() if k not in ("eval_curve", "profile")}, flush=True)
                done(rows)
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
