"""The training loop as pure functions: act in N envs, store, sample, update, in one XLA program.

`make_train(config)` returns a `Trainer` whose `init(key)` and `run_chunk(state)` are pure and
act on one agent; `init_seeds` / `run_chunk_seeds` / `evaluate_seeds` are those functions over
a leading axis of `num_seeds` agents (vmapped; a single seed's chunk and evaluation run
unmapped on that axis of size 1), jit-compiled once (the chunk's state is donated, so the
replay buffer is updated in place). `train(config)` drives the chunks from Python.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
import time
from typing import Any, Callable, Iterator, NamedTuple, Optional

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from jaxsac import envs
from jaxsac.algorithms import Algorithm, SACState, make_sac
from jaxsac.buffer import ReplayBuffer
from jaxsac.config import TrainConfig
from jaxsac.envs import EnvState
from jaxsac.normalization import RunningStats
from jaxsac.types import PRNGKey, Transition


@flax.struct.dataclass
class ResetPool:
    """Initial states for one agent's envs, drawn between chunks (`TrainConfig.pooled_resets`)."""

    starts: EnvState  # batched over num_envs, each made by env.reset
    used: jax.Array  # [num_envs] float32: 1 once that env restarted from its entry this chunk
    key: PRNGKey  # draws the next pool


@flax.struct.dataclass
class TrainState:
    """Everything one agent's run carries between chunks (a pytree; vmapped over seeds)."""

    agent: SACState
    buffer: ReplayBuffer
    env_state: EnvState  # batched over num_envs
    obs_stats: RunningStats
    key: PRNGKey  # drives acting, sampling and updates
    eval_key: PRNGKey  # evaluation only, so evaluating never changes training
    env_steps: jax.Array  # int32, summed over the agent's envs
    iteration: jax.Array  # int32
    reset_pool: Optional[ResetPool] = None  # only with pooled_resets


class Trainer(NamedTuple):
    config: TrainConfig
    env: Any
    algo: Algorithm
    iterations_per_chunk: int
    num_chunks: int
    init: Callable[[PRNGKey], TrainState]
    run_chunk: Callable[[TrainState], tuple[TrainState, dict]]
    evaluate: Callable[[TrainState], dict]
    act: Callable[..., jax.Array]
    init_seeds: Callable[[jax.Array], TrainState]
    run_chunk_seeds: Callable[[TrainState], tuple[TrainState, dict]]
    evaluate_seeds: Callable[[TrainState], dict]
    # With pooled_resets: draws the envs' next initial states; run it before every chunk.
    refresh: Optional[Callable[[TrainState], TrainState]] = None
    refresh_seeds: Optional[Callable[[TrainState], TrainState]] = None

    @property
    def steps_per_chunk(self) -> int:
        return self.iterations_per_chunk * self.config.num_envs

    @property
    def total_steps(self) -> int:
        return self.num_chunks * self.steps_per_chunk

    def precompile(self, state=None, parallel: bool = True) -> dict[str, tuple[Any, float]]:
        """Compile the run's programs before it starts, side by side in threads when `parallel`
        (XLA compiles outside the GIL), so the run's calls find them compiled. Side by side,
        the compile can cost about its longest program instead of their sum where cores are
        free for it (a 2-core CPU gains nothing). Returns name -> (the compiled program, its
        compile seconds, overlapping others' when parallel). The programs are init (only when
        `state` is None: they are then compiled for the state it makes), chunk, eval, and refresh
        with pooled resets; `state` is a TrainState over seeds, as arrays or shapes."""
        jobs, shape = {}, state
        if state is None:
            keys = self.seed_keys()
            shape = jax.eval_shape(self.init_seeds, keys)
            jobs["init"] = lambda: self.init_seeds.lower(keys).compile()
        jobs["chunk"] = lambda: self.run_chunk_seeds.lower(shape).compile()
        jobs["eval"] = lambda: self.evaluate_seeds.lower(shape).compile()
        if self.refresh_seeds is not None:
            jobs["refresh"] = lambda: self.refresh_seeds.lower(shape).compile()

        def timed(job):
            t = time.perf_counter()
            return job(), time.perf_counter() - t

        if not parallel:
            return {name: timed(job) for name, job in jobs.items()}
        with concurrent.futures.ThreadPoolExecutor(len(jobs)) as pool:
            return dict(zip(jobs, pool.map(timed, jobs.values())))

    def seed_keys(self) -> jax.Array:
        """Key of seed k is `jax.random.key(config.seed + k)`: seed k of a population equals a
        single run with that seed."""
        seeds = self.config.seed + np.arange(self.config.num_seeds)
        return jax.vmap(jax.random.key)(jnp.asarray(seeds, jnp.uint32))


def chunking(cfg: TrainConfig) -> tuple[int, int]:
    """(iterations per chunk, number of chunks) of a run: whole chunks of >= log_every env steps."""
    iterations_per_chunk = max(1, math.ceil(cfg.log_every / cfg.num_envs))
    steps_per_chunk = iterations_per_chunk * cfg.num_envs
    num_chunks = max(1, math.ceil(cfg.total_steps / steps_per_chunk))
    return iterations_per_chunk, num_chunks


def buffer_capacity(cfg: TrainConfig) -> int:
    """Replay slots of a run (per agent): a buffer larger than the run would never fill, so only
    what the run can write, and at least one batch and one step of every env."""
    iterations_per_chunk, num_chunks = chunking(cfg)
    capacity = min(cfg.buffer_size, num_chunks * iterations_per_chunk * cfg.num_envs)
    return max(capacity, cfg.batch_size, cfg.num_envs)


def make_train(cfg: TrainConfig, env=None, grad_axis: Optional[str] = None) -> Trainer:
    """Build the pure functions of a run. `env` overrides `envs.make(cfg.env, ...)`.

    `grad_axis` (see `make_sac`) averages gradients over a mapped device axis: `run_chunk` is then
    one data-parallel replica and must run inside that axis (`jaxsac.parallel` does this)."""
    if env is None:
        env = envs.make(cfg.env, backend=cfg.backend, impl=cfg.impl, episode_length=cfg.episode_length)
    algo = make_sac(cfg, env.observation_size, env.action_size, grad_axis=grad_axis)
    # Shapes are traced outside any mapped axis, where a collective would have no axis to bind.
    shape_algo = algo if grad_axis is None else make_sac(cfg, env.observation_size, env.action_size)
    iterations_per_chunk, num_chunks = chunking(cfg)
    num_envs, action_size = cfg.num_envs, env.action_size
    capacity = buffer_capacity(cfg)
    example = Transition(
        obs=jax.ShapeDtypeStruct((env.observation_size,), jnp.float32),
        action=jax.ShapeDtypeStruct((action_size,), jnp.float32),
        reward=jax.ShapeDtypeStruct((), jnp.float32),
        next_obs=jax.ShapeDtypeStruct((env.observation_size,), jnp.float32),
        terminated=jax.ShapeDtypeStruct((), jnp.float32),
    )

    def normalize(stats: RunningStats, obs: jax.Array) -> jax.Array:
        return stats.normalize(obs) if cfg.normalize_obs else obs

    def init(key: PRNGKey) -> TrainState:
        key_agent, key_env, key_eval, key = jax.random.split(key, 4)
        env_state = jax.vmap(env.reset)(jax.random.split(key_env, num_envs))
        reset_pool = None
        if cfg.pooled_resets:
            # Until the first refresh, an env restarts from its own first state (a copy: a
            # donated state must not hold one buffer twice). The pool's key comes off the eval
            # key, which evaluation folds with the env-step count (always below 2**31 - 1), so
            # the training stream stays that of a run without the pool.
            reset_pool = ResetPool(starts=jax.tree.map(jnp.copy, env_state), used=jnp.zeros((num_envs,), jnp.float32),
                                   key=jax.random.fold_in(key_eval, 2**31 - 1))
        return TrainState(
            agent=algo.init(key_agent),
            buffer=ReplayBuffer.create(capacity, example, batch_size=cfg.batch_size, num_envs=num_envs),
            env_state=env_state,
            obs_stats=RunningStats.create(env.observation_size),
            key=key,
            eval_key=key_eval,
            env_steps=jnp.zeros((), jnp.int32),
            iteration=jnp.zeros((), jnp.int32),
            reset_pool=reset_pool,
        )

    def refresh(ts: TrainState) -> TrainState:
        """New initial states for every env (its own program: the chunk then holds no reset)."""
        key, key_starts = jax.random.split(ts.reset_pool.key)
        starts = jax.vmap(env.reset)(jax.random.split(key_starts, num_envs))
        return ts.replace(reset_pool=ResetPool(starts=starts, used=jnp.zeros((num_envs,), jnp.float32), key=key))

    metric_shapes = jax.eval_shape(
        lambda s, b, k: shape_algo.update_fn(s, b, k)[1],
        jax.eval_shape(algo.init, jax.random.key(0)),
        jax.tree.map(lambda x: jax.ShapeDtypeStruct((cfg.batch_size, *x.shape), x.dtype), example),
        jax.random.key(0),
    )

    def updates(agent: SACState, buffer: ReplayBuffer, stats: RunningStats, key: PRNGKey):
        # All of the iteration's batches in one gather and one normalization (the updates see
        # the same buffer and statistics), then the updates in sequence over them.
        key_sample, key_updates = jax.random.split(key)
        batches = buffer.sample_batches(key_sample, cfg.updates_per_iteration, cfg.batch_size)
        batches = batches._replace(obs=normalize(stats, batches.obs), next_obs=normalize(stats, batches.next_obs))

        def one(agent, xs):
            batch, key_update = xs
            return algo.update_fn(agent, batch, key_update)

        keys = jax.random.split(key_updates, cfg.updates_per_iteration)
        agent, metrics = jax.lax.scan(one, agent, (batches, keys), unroll=cfg.update_unroll)
        return agent, jax.tree.map(jnp.mean, metrics)

    def no_updates(agent, buffer, stats, key):
        return agent, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), metric_shapes)

    def iteration(ts: TrainState, _):
        key, key_act, key_random, key_update = jax.random.split(ts.key, 4)
        obs = ts.env_state.obs
        policy_action = algo.act(ts.agent.policy_params, normalize(ts.obs_stats, obs), key_act)
        random_action = jax.random.uniform(key_random, (num_envs, action_size), jnp.float32, -1.0, 1.0)
        action = jnp.where(ts.env_steps < cfg.learning_starts, random_action, policy_action)
        pool = ts.reset_pool
        if pool is None:
            env_state, step = env.step_batch(ts.env_state, action)
        else:
            env_state, step = env.step_batch_from(ts.env_state, action, pool.starts)
            repeated = jnp.sum(step.done * pool.used)
            pool = pool.replace(used=jnp.maximum(pool.used, step.done))
        # Truncated transitions keep terminated = 0 and their true next_obs: they bootstrap.
        buffer = ts.buffer.add(Transition(obs, action, step.reward, step.next_obs, step.terminated))
        stats = ts.obs_stats.update(obs) if cfg.normalize_obs else ts.obs_stats
        env_steps = ts.env_steps + num_envs
        learning = (env_steps >= cfg.learning_starts) & (buffer.size >= cfg.batch_size)
        agent, metrics = jax.lax.cond(learning, updates, no_updates, ts.agent, buffer, stats, key_update)
        ts = ts.replace(
            agent=agent,
            buffer=buffer,
            env_state=env_state,
            obs_stats=stats,
            key=key,
            env_steps=env_steps,
            iteration=ts.iteration + 1,
            reset_pool=pool,
        )
        out = {
            "metrics": metrics,
            "learning": learning.astype(jnp.float32),
            "episodes": jnp.sum(step.done),
            "return_sum": jnp.sum(step.done * step.episode_return),
            "length_sum": jnp.sum(step.done * step.episode_length),
            "invalid": jnp.sum(step.invalid),
        }
        if pool is not None:
            out["repeated_starts"] = repeated
        return ts, out

    def run_chunk(ts: TrainState) -> tuple[TrainState, dict]:
        ts, out = jax.lax.scan(iteration, ts, None, length=iterations_per_chunk)
        learned = jnp.sum(out["learning"])
        # Sum, then divide: a constant (v1's alpha) averages to itself, which summing the
        # iterations times 1/learned (rounded) would not.
        metrics = {k: jnp.sum(v * out["learning"]) / jnp.maximum(learned, 1.0) for k, v in out["metrics"].items()}
        episodes = jnp.sum(out["episodes"])
        metrics.update(
            env_steps=ts.env_steps,
            grad_steps=ts.agent.step,
            episodes=episodes,
            # NaN when no episode ended in this chunk: there is no return to report.
            episode_return=jnp.where(episodes > 0, jnp.sum(out["return_sum"]) / jnp.maximum(episodes, 1.0), jnp.nan),
            episode_length=jnp.where(episodes > 0, jnp.sum(out["length_sum"]) / jnp.maximum(episodes, 1.0), jnp.nan),
            # Transitions of this chunk whose physics broke (StepResult.invalid): a run must stop on any.
            invalid_transitions=jnp.sum(out["invalid"]),
        )
        if cfg.pooled_resets:
            metrics["repeated_starts"] = jnp.sum(out["repeated_starts"])
        return ts, metrics

    def act(agent: SACState, stats: RunningStats, obs: jax.Array, key=None, deterministic: bool = True):
        """The policy on raw observations: action in [-1, 1] (the envs' action convention)."""
        return algo.act(agent.policy_params, normalize(stats, obs), key, deterministic)

    def evaluate(ts: TrainState) -> dict:
        """`eval_episodes` full episodes on fresh envs with the deterministic action tanh(mean)."""
        key = jax.random.fold_in(ts.eval_key, ts.env_steps)
        states = jax.vmap(env.reset)(jax.random.split(key, cfg.eval_episodes))

        def body(carry, _):
            states, returns, alive = carry
            action = act(ts.agent, ts.obs_stats, states.obs)
            # Every episode starts together and only its first end counts: no resets needed
            # (what an env does after its end is masked, NaN included).
            states, step = env.advance_batch(states, action)
            returns = returns + jnp.where(alive > 0, step.reward, 0.0)
            alive = alive * (1.0 - step.done)
            return (states, returns, alive), None

        zeros = jnp.zeros((cfg.eval_episodes,), jnp.float32)
        (_, returns, _), _ = jax.lax.scan(body, (states, zeros, zeros + 1.0), None, length=env.episode_length)
        return {"eval_return_mean": jnp.mean(returns), "eval_return_std": jnp.std(returns), "eval_returns": returns}

    return Trainer(
        config=cfg,
        env=env,
        algo=algo,
        iterations_per_chunk=iterations_per_chunk,
        num_chunks=num_chunks,
        init=init,
        run_chunk=run_chunk,
        evaluate=evaluate,
        act=act,
        init_seeds=jax.jit(jax.vmap(init)),
        run_chunk_seeds=jax.jit(_over_seeds(run_chunk, cfg.num_seeds), donate_argnums=0),
        evaluate_seeds=jax.jit(_over_seeds(evaluate, cfg.num_seeds)),
        refresh=refresh if cfg.pooled_resets else None,
        refresh_seeds=jax.jit(_over_seeds(refresh, cfg.num_seeds), donate_argnums=0) if cfg.pooled_resets else None,
    )


def _over_seeds(fn: Callable, num_seeds: int) -> Callable:
    """`fn` over a leading seed axis. A single seed runs without `jax.vmap`: under vmap every
    `lax.cond` of the chunk becomes a select that runs both branches (the envs' reset on every
    step, the updates during warm-up); the seed axis is then only a reshape."""
    if num_seeds != 1:
        return jax.vmap(fn)

    def one_seed(tree):
        out = fn(jax.tree.map(lambda x: x[0], tree))
        return jax.tree.map(lambda x: x[None], out)

    return one_seed


@dataclasses.dataclass
class TrainResult:
    """What `train` returns: the final state (leading axis = seeds), the metrics history (one
    dict a chunk, values per seed) and the policy."""

    config: TrainConfig
    trainer: Trainer
    state: TrainState
    history: list[dict]
    stopped: bool = False
    """True when `should_stop` ended the run before `total_steps`."""

    def policy(self, obs, seed: int = 0, deterministic: bool = True, key=None) -> jax.Array:
        """Action in [-1, 1] for `obs` ([obs_size] or [batch, obs_size]) from agent `seed`."""
        agent = jax.tree.map(lambda x: x[seed], self.state.agent)
        stats = jax.tree.map(lambda x: x[seed], self.state.obs_stats)
        return self.trainer.act(agent, stats, jnp.asarray(obs, jnp.float32), key, deterministic)

    @property
    def final_eval(self) -> Optional[dict]:
        evals = [row for row in self.history if "eval_return_mean" in row]
        return evals[-1] if evals else None


def _to_host(tree) -> dict:
    return {k: np.asarray(v).tolist() for k, v in jax.device_get(tree).items()}


def run_chunks(
    state,
    run_chunk: Callable,
    evaluate: Callable,
    *,
    done: int,
    total_steps: int,
    eval_every: int,
    to_row: Callable[[Any], dict],
    eval_to_row: Optional[Callable[[Any], dict]] = None,
    refresh: Optional[Callable] = None,
) -> Iterator[tuple[Any, dict]]:
    """The host side of every training loop (single runs, populations, data parallel): run the
    compiled chunk until `total_steps` env steps, evaluating whenever a multiple of
    `eval_every` was crossed and after the last chunk.

    Yields `(state, row)` after each chunk; `row` is `to_row(metrics)` (host values, with
    `env_steps` first along every axis), plus `eval_to_row(evaluate(state))` (default
    `to_row`) when an evaluation ran, plus `wall_time` since the first chunk started. Read the state before asking for the next
    chunk: it donates its buffers. `done` is the env-step count the state starts at.
    `refresh(state)` (pooled resets) runs before every chunk.
    """
    start = time.perf_counter()
    last_bucket = done // eval_every
    while done < total_steps:
        if refresh is not None:
            state = refresh(state)
        state, metrics = run_chunk(state)
        row = to_row(metrics)
        done = int(np.asarray(row["env_steps"]).reshape(-1)[0])
        if done // eval_every > last_bucket or done >= total_steps:
            last_bucket = done // eval_every
            row.update((eval_to_row or to_row)(evaluate(state)))
        row["wall_time"] = time.perf_counter() - start
        yield state, row


def train(
    config: TrainConfig,
    *,
    callback: Optional[Callable[[dict], Any]] = None,
    trainer: Optional[Trainer] = None,
    state: Optional[TrainState] = None,
    state_callback: Optional[Callable[[TrainState, dict], Any]] = None,
    should_stop: Optional[Callable[[], bool]] = None,
    precompile: bool = False,
) -> TrainResult:
    """Train `config.num_seeds` agents to `config.total_steps` env steps each.

    `callback(row)` is called after every chunk with that chunk's metrics (lists over seeds).
    An evaluation runs whenever a multiple of `eval_every` env steps was crossed, and at the end.
    `state` resumes a run from a saved TrainState.
    `state_callback(state, row)` follows `callback` and is the only place the state between
    chunks can be read (e.g. to checkpoint it): the next chunk donates its buffers. An exception
    it raises ends the run. `should_stop()` is polled after every chunk; when it returns True
    the run ends there with `stopped=True`. `precompile` compiles the run's programs side by
    side before it starts (`Trainer.precompile`); off by default, as it gains nothing on a
    2-core CPU, where two programs compile no faster side by side than one after another.
    """
    trainer = trainer or make_train(config)
    if precompile:
        trainer.precompile(state)
    if state is None:
        state = trainer.init_seeds(trainer.seed_keys())
    history: list[dict] = []
    stopped = False
    done_steps = int(np.asarray(jax.device_get(state.env_steps)).reshape(-1)[0])
    for state, row in run_chunks(state, trainer.run_chunk_seeds, trainer.evaluate_seeds, done=done_steps,
                                 total_steps=trainer.total_steps, eval_every=config.eval_every, to_row=_to_host,
                                 refresh=trainer.refresh_seeds):
        history.append(row)
        if callback is not None:
            callback(row)
        if state_callback is not None:
            state_callback(state, row)
        if should_stop is not None and row["env_steps"][0] < trainer.total_steps and should_stop():
            stopped = True
            break
    return TrainResult(config=config, trainer=trainer, state=state, history=history, stopped=stopped)
