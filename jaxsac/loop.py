"""The training loop of ONE agent as pure functions (`make_loop`): `init`, `run_chunk` (a scan
over iterations, each one step of every env and `updates_per_iteration` updates) and `evaluate`;
`jaxsac.run.population` maps them over agents and replicas and compiles them. `RunningStats`
normalizes its observations."""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple, Optional

import flax.struct
import jax
import jax.numpy as jnp

from jaxsac.buffer import ReplayBuffer
from jaxsac.config import ConfigError
from jaxsac.envs import EnvState
from jaxsac.types import PRNGKey, Transition


# The sample count is an exact int32 that stops growing here (a float32 count stalls at 2**24, an
# int32 overflows past 2**31): past it the statistics become a moving average over ~1e9 samples,
# already finer than a float32 mean resolves.
COUNT_CAP = 2**30


@flax.struct.dataclass
class RunningStats:
    """Running per-feature mean and (population) variance, merged batch by batch with Chan et al.'s
    parallel update, which avoids the cancellation of sum / sum-of-squares forms."""

    mean: jax.Array  # [size] float32
    var: jax.Array  # [size] float32, ddof=0; 1 before any data so normalize is the identity
    count: jax.Array  # int32 scalar, saturates at COUNT_CAP

    @classmethod
    def create(cls, size: int) -> RunningStats:
        return cls(mean=jnp.zeros((size,), jnp.float32), var=jnp.ones((size,), jnp.float32),
                   count=jnp.zeros((), jnp.int32))

    def update(self, batch: jax.Array) -> RunningStats:
        """Merge a batch `[..., size]`; all leading axes are treated as samples."""
        size = self.mean.shape[-1]
        batch = jnp.asarray(batch)
        if batch.ndim < 1 or batch.shape[-1] != size:
            raise ValueError(f"batch last axis must be {size}, got shape {batch.shape}")
        batch = batch.reshape(-1, size).astype(self.mean.dtype)
        n = batch.shape[0]
        if n == 0:
            return self
        if n > COUNT_CAP:
            raise ValueError(f"batch of {n} samples exceeds COUNT_CAP {COUNT_CAP}")

        batch_mean = jnp.mean(batch, axis=0)
        # Two-pass variance: centring first keeps precision when |mean| >> std.
        batch_var = jnp.mean(jnp.square(batch - batch_mean), axis=0)

        # Weights from the exact integer counts: one float32 rounding each, no product na*nb.
        na = self.count.astype(jnp.float32)
        nb = jnp.float32(n)
        total = na + nb
        wa = na / total
        wb = nb / total
        delta = batch_mean - self.mean
        mean = self.mean + delta * wb
        var = wa * self.var + wb * batch_var + jnp.square(delta) * (wa * wb)

        count = jnp.where(self.count >= COUNT_CAP - n, jnp.int32(COUNT_CAP), self.count + n)
        return self.replace(mean=mean, var=var, count=count)

    def normalize(self, x: jax.Array, clip: float | None = 10.0, eps: float = 1e-8) -> jax.Array:
        """`(x - mean) / sqrt(var + eps)`, clipped to `[-clip, clip]` unless `clip` is None."""
        y = (jnp.asarray(x, self.mean.dtype) - self.mean) * jax.lax.rsqrt(self.var + eps)
        if clip is not None:
            y = jnp.clip(y, -clip, clip)
        return y


@flax.struct.dataclass
class LoopState:
    """Everything one agent (or one data-parallel replica of it) carries between chunks."""

    agent: Any
    buffer: ReplayBuffer
    env_state: EnvState  # batched over num_envs
    obs_stats: RunningStats
    key: PRNGKey  # acting, sampling and updates
    eval_key: PRNGKey  # evaluation only, so evaluating never changes training
    env_steps: jax.Array  # int32, summed over this replica's envs
    grad_steps: jax.Array  # int32
    # The training return of the latest chunk in which episodes ended (mean over them and the
    # replicas; NaN before any did), and the run's env step (all replicas) of the last of those
    # ends (-1 before): a long episode leaves most chunks without a return of their own.
    last_return: jax.Array  # float32
    last_return_step: jax.Array  # int32


class Loop(NamedTuple):
    config: Any
    env: Any
    agent: Any
    iterations_per_chunk: int
    num_chunks: int
    init: Callable[..., LoopState]
    run_chunk: Callable[[LoopState], tuple[LoopState, dict]]
    evaluate: Callable[[LoopState], dict]
    act: Callable[..., jax.Array]

    @property
    def steps_per_chunk(self) -> int:
        return self.iterations_per_chunk * self.config.num_envs

    @property
    def total_steps(self) -> int:
        return self.num_chunks * self.steps_per_chunk


def chunking(cfg) -> tuple[int, int]:
    """(iterations per chunk, chunks) of a run: whole chunks of >= log_every env steps."""
    iterations = max(1, math.ceil(cfg.log_every / cfg.num_envs))
    return iterations, max(1, math.ceil(cfg.total_steps / (iterations * cfg.num_envs)))


def buffer_capacity(cfg) -> int:
    """Replay slots per agent: no more than the run writes, at least one batch and one step."""
    iterations, chunks = chunking(cfg)
    return max(min(cfg.buffer_size, iterations * chunks * cfg.num_envs), cfg.batch_size, cfg.num_envs)


def make_loop(cfg, env, agent, axis_name: Optional[str] = None, mapped_axes: tuple[str, ...] = ()) -> Loop:
    """`cfg`: one replica's share of the run; `axis_name`: the replicas' axis (episode counts are
    summed); `mapped_axes`: the named vmap axes the chunk runs under (agents, replicas), over which
    the env reset's decision is shared so that it stays a conditional (`AutoResetEnv.step_batch`)."""
    iterations_per_chunk, num_chunks = chunking(cfg)
    num_envs, action_size, updates = cfg.num_envs, env.action_size, cfg.updates_per_iteration
    obs_spec = jax.ShapeDtypeStruct((env.observation_size,), jnp.float32)
    scalar = jax.ShapeDtypeStruct((), jnp.float32)
    example = Transition(obs_spec, jax.ShapeDtypeStruct((action_size,), jnp.float32), scalar, obs_spec, scalar)
    psum = (lambda x: x) if axis_name is None else (lambda x: jax.lax.psum(x, axis_name))
    any_done = (lambda ended: jax.lax.psum(ended.astype(jnp.int32), mapped_axes) > 0) if mapped_axes else None
    delay = cfg.policy_delay
    if delay > 1 and agent.critic_update is None:
        raise ConfigError(f"policy_delay {delay} needs an agent with a critics-only update (`Agent.critic_update`); "
                          f"algo {agent.name or '?'} has none: run it with policy_delay 1")

    def agent_update(s, xs):
        if delay == 1:
            return agent.update(s, *xs)
        # One group: the critics alone delay - 1 times (unrolled: delay is small), then everything;
        # its metrics are the last update's.
        for j in range(delay - 1):
            s, _ = agent.critic_update(s, *jax.tree.map(lambda x: x[j], xs))
        return agent.update(s, *jax.tree.map(lambda x: x[delay - 1], xs))

    def normalize(stats: RunningStats, obs):
        return stats.normalize(obs) if cfg.normalize_obs else obs

    def init(key: PRNGKey, hparams: dict, replica=None) -> LoopState:
        # A replica other than 0 folds its index into the key for its own envs and sampling; the
        # agent always comes from the seed's key, so every replica starts from the same one.
        own = key
        if replica is not None:
            data = jnp.where(replica == 0, jax.random.key_data(key), jax.random.key_data(jax.random.fold_in(key, replica)))
            own = jax.random.wrap_key_data(data, impl=jax.random.key_impl(key))
        key_agent = jax.random.split(key, 4)[0]
        _, key_env, key_eval, key_loop = jax.random.split(own, 4)
        return LoopState(
            agent=agent.init(key_agent, hparams),
            buffer=ReplayBuffer.create(buffer_capacity(cfg), example, batch_size=cfg.batch_size, num_envs=num_envs),
            env_state=jax.vmap(env.reset)(jax.random.split(key_env, num_envs)),
            obs_stats=RunningStats.create(env.observation_size), key=key_loop, eval_key=key_eval,
            env_steps=jnp.zeros((), jnp.int32), grad_steps=jnp.zeros((), jnp.int32),
            last_return=jnp.full((), jnp.nan, jnp.float32), last_return_step=jnp.full((), -1, jnp.int32))

    @jax.jit  # traced once: `no_update` asks its shapes with the same arguments (a cached trace)
    def update_all(agent_state, buffer: ReplayBuffer, stats: RunningStats, key):
        # The iteration's batches in one gather and one normalization, then the updates in turn.
        key_sample, key_updates = jax.random.split(key)
        batches = buffer.sample_batches(key_sample, updates, cfg.batch_size)
        batches = batches._replace(obs=normalize(stats, batches.obs), next_obs=normalize(stats, batches.next_obs))
        xs = (batches, jax.random.split(key_updates, updates))
        if delay > 1:  # [updates // delay, delay, ...]: a scan over the groups
            xs = jax.tree.map(lambda x: x.reshape(updates // delay, delay, *x.shape[1:]), xs)
        agent_state, metrics = jax.lax.scan(agent_update, agent_state, xs)
        return agent_state, jax.tree.map(jnp.mean, metrics)

    def no_update(agent_state, buffer, stats, key):
        shapes = jax.eval_shape(update_all, agent_state, buffer, stats, key)[1]
        return agent_state, jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)

    def iteration(ts: LoopState, _):
        key, key_act, key_random, key_update = jax.random.split(ts.key, 4)
        obs = ts.env_state.obs
        policy_action = agent.act(agent.policy_params(ts.agent), normalize(ts.obs_stats, obs), key_act)
        random_action = jax.random.uniform(key_random, (num_envs, action_size), jnp.float32, -1.0, 1.0)
        action = jnp.where(ts.env_steps < cfg.learning_starts, random_action, policy_action)
        env_state, step = env.step_batch(ts.env_state, action, any_done)
        # Truncated transitions keep terminated = 0 and their true next_obs: they bootstrap.
        buffer = ts.buffer.add(Transition(obs, action, step.reward, step.next_obs, step.terminated))
        stats = ts.obs_stats.update(obs) if cfg.normalize_obs else ts.obs_stats
        env_steps = ts.env_steps + num_envs
        learning = (env_steps >= cfg.learning_starts) & (buffer.size >= cfg.batch_size)
        agent_state, metrics = jax.lax.cond(learning, update_all, no_update, ts.agent, buffer, stats, key_update)
        ts = ts.replace(agent=agent_state, buffer=buffer, env_state=env_state, obs_stats=stats, key=key,
                        env_steps=env_steps, grad_steps=ts.grad_steps + learning.astype(jnp.int32) * updates)
        # NaN/inf physics (`StepResult.invalid`): the driver stops the run before the chunk is saved.
        out = {"metrics": metrics, "learning": learning.astype(jnp.float32), "episodes": jnp.sum(step.done),
               "return_sum": jnp.sum(step.done * step.episode_return),
               "length_sum": jnp.sum(step.done * step.episode_length), "invalid": jnp.sum(step.invalid)}
        out["warned"] = {kind: jnp.sum(flag) for kind, flag in step.warned.items()}
        return ts, out

    def run_chunk(ts: LoopState) -> tuple[LoopState, dict]:
        ts, out = jax.lax.scan(iteration, ts, None, length=iterations_per_chunk)
        learned = jnp.sum(out["learning"])
        # Sum, then divide: a constant (v1's alpha) averages to itself.
        metrics = {k: jnp.sum(v * out["learning"]) / jnp.maximum(learned, 1.0) for k, v in out["metrics"].items()}
        ended = psum(out["episodes"])  # [iterations]: episodes ended in each
        episodes = jnp.sum(ended)
        per_episode = lambda x: jnp.where(episodes > 0, psum(jnp.sum(x)) / jnp.maximum(episodes, 1.0), jnp.nan)  # noqa: E731
        episode_return, steps = per_episode(out["return_sum"]), psum(ts.env_steps)
        # The iterations after the last one in which an episode ended, each one step of every env.
        after = jnp.argmax(ended[::-1] > 0).astype(jnp.int32)
        ts = ts.replace(last_return=jnp.where(episodes > 0, episode_return, ts.last_return),
                        last_return_step=jnp.where(episodes > 0, steps - after * psum(jnp.int32(num_envs)),
                                                   ts.last_return_step))
        metrics.update(env_steps=steps, grad_steps=ts.grad_steps, episodes=episodes, episode_return=episode_return,
                       episode_length=per_episode(out["length_sum"]), invalid_steps=psum(jnp.sum(out["invalid"])),
                       last_episode_return=ts.last_return,
                       last_episode_env_steps_ago=jnp.where(ts.last_return_step >= 0, steps - ts.last_return_step,
                                                            jnp.nan).astype(jnp.float32))
        metrics.update({f"{kind}_steps": psum(jnp.sum(n)) for kind, n in out["warned"].items()})
        return ts, metrics

    def act(agent_state, stats: RunningStats, obs, key=None, deterministic: bool = True):
        return agent.act(agent.policy_params(agent_state), normalize(stats, obs), key, deterministic)

    def evaluate(ts: LoopState) -> dict:
        """`eval_episodes` episodes on fresh envs with the deterministic action tanh(mean)."""
        states = jax.vmap(env.reset)(jax.random.split(jax.random.fold_in(ts.eval_key, ts.env_steps), cfg.eval_episodes))

        def body(carry, _):
            states, returns, alive = carry
            # Episodes start together and only the first end counts: no resets, the rest masked.
            states, step = env.advance_batch(states, act(ts.agent, ts.obs_stats, states.obs))
            return (states, returns + jnp.where(alive > 0, step.reward, 0.0), alive * (1.0 - step.done)), None

        zeros = jnp.zeros((cfg.eval_episodes,), jnp.float32)
        (_, returns, _), _ = jax.lax.scan(body, (states, zeros, zeros + 1.0), None, length=env.episode_length)
        return {"eval_return_mean": jnp.mean(returns), "eval_return_std": jnp.std(returns), "eval_returns": returns}

    return Loop(config=cfg, env=env, agent=agent, iterations_per_chunk=iterations_per_chunk, num_chunks=num_chunks,
                init=init, run_chunk=run_chunk, evaluate=evaluate, act=act)
