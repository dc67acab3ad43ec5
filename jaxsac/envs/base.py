"""The env contract every backend implements (`RawEnv`), its state and step records, and
`AutoResetEnv`: time limit, action scaling and autoreset, shared by every backend."""

from __future__ import annotations

import abc
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class EnvState:
    """State of ONE env between steps. `obs` is the observation to act on next: after an
    autoreset the reset one, while the true last one went out in `StepResult.next_obs`."""

    inner: Any
    obs: jax.Array
    step_count: jax.Array
    episode_return: jax.Array
    key: jax.Array


class StepResult(NamedTuple):
    """What one `step` reports; `episode_return` and `episode_length` only where `done` is 1.

    `invalid` (float32 0/1) marks a transition not to learn from: `next_obs` or `reward` not
    finite, or broken physics flagged by the simulator (Playground's DMC `done`: NaN qpos/qvel).
    It is neither a termination nor a truncation: the env is not reset and the run should stop.
    `warned` holds, per kind of the env's `step_warnings`, a float32 0/1 that marks a step the
    simulator warned about (`RawEnv.warned`: MuJoCo Warp's solver at its iteration limit, its
    pools full); the loop counts them instead of letting the simulator print a line per step.
    """

    next_obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    done: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array
    invalid: jax.Array
    warned: dict


class RawEnv(abc.ABC):
    """An episodic simulator without time limits or resets, acting in its own action units;
    `action_low` and `action_high` are float32 arrays of shape [action_size]."""

    name: str
    backend: str | None
    observation_size: int
    action_size: int
    action_low: np.ndarray
    action_high: np.ndarray
    default_episode_length: int
    # The kinds of per-step warnings `warned` reports, each with (what the steps did, a detail for
    # the first line that says it, how to see the simulator's own messages): `<kind>_steps` counts them.
    step_warnings: dict = {}

    @abc.abstractmethod
    def reset(self, key: jax.Array) -> tuple[Any, jax.Array]:
        """Returns `(inner_state, obs)` of a fresh episode."""

    @abc.abstractmethod
    def step(self, inner: Any, action: jax.Array) -> tuple[Any, jax.Array, jax.Array, jax.Array]:
        """Returns `(inner_state, obs, reward, terminated)` for an action in env units."""

    def step_checked(self, inner: Any, action: jax.Array) -> tuple[Any, jax.Array, jax.Array, jax.Array, jax.Array]:
        """`step` plus `invalid`: 1 where the simulator itself flags broken physics (here never)."""
        inner, obs, reward, terminated = self.step(inner, action)
        return inner, obs, reward, terminated, jnp.zeros((), jnp.float32)

    def warned(self, inner: Any) -> dict:
        """Per kind of `step_warnings`, 1 (float32) where the step that led to `inner` was warned about."""
        return {}


def check_positive_int(value, what: str) -> None:
    """Refuses anything but a positive int (a bool is no int here)."""
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value <= 0:
        raise ValueError(f"{what} must be a positive int, got {value!r}")


class AutoResetEnv:
    """A `RawEnv` with actions in [-1, 1], a time limit and autoreset. `reset` and `step` handle
    ONE env and are pure (vmap them); an ended episode resets from a key split off `state.key`."""

    def __init__(self, raw: RawEnv, episode_length: int):
        check_positive_int(episode_length, "episode_length")
        self.raw, self.name, self.backend = raw, raw.name, raw.backend
        self.impl = getattr(raw, "impl", None)  # MuJoCo Playground's physics (jax or warp)
        self.step_warnings = dict(raw.step_warnings)
        self.observation_size = int(raw.observation_size)
        self.action_size = int(raw.action_size)
        self.episode_length = int(episode_length)
        self.action_low = np.asarray(raw.action_low, np.float32).reshape(self.action_size)
        self.action_high = np.asarray(raw.action_high, np.float32).reshape(self.action_size)
        # Observations and rewards keep the simulator's float type (float32 unless it says).
        self.dtype = jnp.dtype(getattr(raw, "dtype", jnp.float32))
        # Centre/half-width form keeps a unit range an exact identity map.
        self._centre = (self.action_low + self.action_high) / 2
        self._half = (self.action_high - self.action_low) / 2

    def __repr__(self) -> str:
        backend = f", backend={self.backend!r}" if self.backend else ""
        impl = f", impl={self.impl!r}" if self.impl else ""
        return f"AutoResetEnv({self.name!r}{backend}{impl}, episode_length={self.episode_length})"

    def scale_action(self, action: jax.Array) -> jax.Array:
        """Maps an action in [-1, 1] (clipped to it) onto [action_low, action_high]."""
        a = jnp.clip(jnp.asarray(action, self.dtype), -1.0, 1.0)
        return jnp.asarray(self._centre) + jnp.asarray(self._half) * a

    def reset(self, key: jax.Array) -> EnvState:
        key, reset_key = jax.random.split(key)
        inner, obs = self.raw.reset(reset_key)
        return EnvState(inner=inner, obs=jnp.asarray(obs, self.dtype), step_count=jnp.zeros((), jnp.int32),
                        episode_return=jnp.zeros((), self.dtype), key=key)

    def _advance(self, state: EnvState, action: jax.Array):
        """The step without its reset: the stepped state, the transition and the reset key."""
        inner, next_obs, reward, terminated, flagged = self.raw.step_checked(state.inner, self.scale_action(action))
        next_obs = jnp.asarray(next_obs, self.dtype)
        reward = jnp.asarray(reward, self.dtype)
        terminated = (jnp.asarray(terminated) > 0).astype(jnp.float32)
        # NaN physics (or an overflow) must not pass for a transition: see StepResult.invalid.
        finite = jnp.all(jnp.isfinite(next_obs)) & jnp.isfinite(reward)
        invalid = ((jnp.asarray(flagged) > 0) | ~finite).astype(jnp.float32)
        step_count = state.step_count + 1
        episode_return = state.episode_return + reward
        truncated = ((step_count >= self.episode_length) & (terminated == 0)).astype(jnp.float32)
        key, reset_key = jax.random.split(state.key)
        stepped = EnvState(inner=inner, obs=next_obs, step_count=step_count, episode_return=episode_return, key=key)
        result = StepResult(next_obs=next_obs, reward=reward, terminated=terminated, truncated=truncated,
                            done=jnp.maximum(terminated, truncated), episode_return=episode_return,
                            episode_length=step_count, invalid=invalid, warned=self.raw.warned(inner))
        return stepped, result, reset_key

    def _reset_where_done(self, stepped: EnvState, done: jax.Array, reset_key: jax.Array) -> EnvState:
        reset_inner, reset_obs = self.raw.reset(reset_key)
        is_done = done > 0

        def select(fresh, old):
            fresh = jnp.asarray(fresh)
            return jnp.where(is_done, fresh, old).astype(fresh.dtype)

        return EnvState(inner=jax.tree_util.tree_map(select, reset_inner, stepped.inner),
                        obs=jnp.where(is_done, jnp.asarray(reset_obs, self.dtype), stepped.obs),
                        step_count=jnp.where(is_done, 0, stepped.step_count).astype(jnp.int32),
                        episode_return=jnp.where(is_done, 0.0, stepped.episode_return).astype(self.dtype),
                        key=stepped.key)

    def advance_batch(self, states: EnvState, actions: jax.Array) -> tuple[EnvState, StepResult]:
        """`jax.vmap(step)` without the autoreset (an ended env steps on, meaningless from then on):
        for a fixed horizon that masks each episode's end, such as an evaluation, whose program
        then holds no reset and compiles a good deal faster."""
        stepped, result, _ = jax.vmap(self._advance)(states, actions)
        return stepped, result

    def step(self, state: EnvState, action: jax.Array) -> tuple[EnvState, StepResult]:
        stepped, result, reset_key = self._advance(state, action)
        # Resetting unconditionally and selecting keeps the step branch-free, which vmap needs.
        return self._reset_where_done(stepped, result.done, reset_key), result

    def step_batch(self, states: EnvState, actions: jax.Array, any_done=None) -> tuple[EnvState, StepResult]:
        """`jax.vmap(step)`, but the resets run only on steps where some env finished (a `lax.cond`:
        a reset can cost far more than a step, Playground's CheetahRun's is 200 physics steps).
        Under a further vmap pass `any_done`, which makes this batch's "some env ended" the
        decision of all the batches mapped beside it (a collective over the vmap's axis): with a
        predicate that differs per batch the cond becomes a select that resets every step, and
        MuJoCo Warp's physics cannot be batched that way at all."""
        stepped, result, reset_keys = jax.vmap(self._advance)(states, actions)
        restart = lambda: jax.vmap(self._reset_where_done)(stepped, result.done, reset_keys)  # noqa: E731
        ended = jnp.any(result.done > 0)
        # Envs whose episode did not end keep their state either way.
        return jax.lax.cond(ended if any_done is None else any_done(ended), restart, lambda: stepped), result
