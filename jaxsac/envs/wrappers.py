"""Time limit, action scaling and autoreset, shared by every backend."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxsac.envs.base import EnvState, RawEnv, StepResult


def check_episode_length(episode_length) -> None:
    """Raises ValueError unless `episode_length` is a positive int."""
    valid = isinstance(episode_length, (int, np.integer)) and not isinstance(episode_length, bool)
    if not valid or episode_length <= 0:
        raise ValueError(f"episode_length must be a positive int, got {episode_length!r}")


class AutoResetEnv:
    """Wraps a `RawEnv` into the public API: actions in [-1, 1], a time limit, autoreset.

    `reset` and `step` handle ONE environment and are pure, so they can be jitted and
    vmapped over a batch of states. When an episode ends (terminated or truncated), the
    env is reset from a fresh key split off `state.key`, `state.obs` becomes the reset
    observation and `StepResult.next_obs` keeps the true last observation.

    Every step also reports `StepResult.invalid`: 1 where the next observation or the reward
    is not finite or the raw env flags broken physics (`RawEnv.step_checked`). An invalid
    step ends nothing by itself; the run that sees one should stop.
    """

    def __init__(self, raw: RawEnv, episode_length: int):
        check_episode_length(episode_length)
        self.raw = raw
        self.name = raw.name
        self.backend = raw.backend
        # MuJoCo Playground's physics implementation (jax or warp); None for other envs.
        self.impl = getattr(raw, "impl", None)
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
        return EnvState(
            inner=inner,
            obs=jnp.asarray(obs, self.dtype),
            step_count=jnp.zeros((), jnp.int32),
            episode_return=jnp.zeros((), self.dtype),
            key=key,
        )

    def _advance(self, state: EnvState, action: jax.Array):
        """The step without its reset: the stepped state, the transition and the reset key."""
        inner, next_obs, reward, terminated, flagged = self._raw_step(state.inner, self.scale_action(action))
        next_obs = jnp.asarray(next_obs, self.dtype)
        reward = jnp.asarray(reward, self.dtype)
        terminated = (jnp.asarray(terminated) > 0).astype(jnp.float32)
        # NaN physics (or an overflow) must not pass for a transition: see StepResult.invalid.
        finite = jnp.all(jnp.isfinite(next_obs)) & jnp.isfinite(reward)
        invalid = ((jnp.asarray(flagged) > 0) | ~finite).astype(jnp.float32)
        step_count = state.step_count + 1
        episode_return = state.episode_return + reward
        at_limit = step_count >= self.episode_length
        truncated = (at_limit & (terminated == 0)).astype(jnp.float32)
        done = jnp.maximum(terminated, truncated)
        key, reset_key = jax.random.split(state.key)
        stepped = EnvState(
            inner=inner, obs=next_obs, step_count=step_count, episode_return=episode_return, key=key
        )
        result = StepResult(
            next_obs=next_obs,
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            done=done,
            episode_return=episode_return,
            episode_length=step_count,
            invalid=invalid,
        )
        return stepped, result, reset_key

    def _raw_step(self, inner, action):
        """The raw env's step with its own invalid flag (0 for envs that flag nothing)."""
        step_checked = getattr(self.raw, "step_checked", None)
        if step_checked is not None:
            return step_checked(inner, action)
        inner, obs, reward, terminated = self.raw.step(inner, action)
        return inner, obs, reward, terminated, jnp.zeros((), jnp.float32)

    def _reset_where_done(self, stepped: EnvState, done: jax.Array, reset_key: jax.Array) -> EnvState:
        reset_inner, reset_obs = self.raw.reset(reset_key)
        is_done = done > 0

        def select(fresh, old):
            fresh = jnp.asarray(fresh)
            return jnp.where(is_done, fresh, old).astype(fresh.dtype)

        return EnvState(
            inner=jax.tree_util.tree_map(select, reset_inner, stepped.inner),
            obs=jnp.where(is_done, jnp.asarray(reset_obs, self.dtype), stepped.obs),
            step_count=jnp.where(is_done, 0, stepped.step_count).astype(jnp.int32),
            episode_return=jnp.where(is_done, 0.0, stepped.episode_return).astype(self.dtype),
            key=stepped.key,
        )

    def advance_batch(self, states: EnvState, actions: jax.Array) -> tuple[EnvState, StepResult]:
        """`jax.vmap(step)` without the autoreset: an env whose episode ended keeps stepping on
        from its last state (its results are meaningless from then on). For a fixed horizon
        that masks everything after each episode's end, such as an evaluation; its program
        holds no reset, which makes it a good deal faster to compile."""
        stepped, result, _ = jax.vmap(self._advance)(states, actions)
        return stepped, result

    def step(self, state: EnvState, action: jax.Array) -> tuple[EnvState, StepResult]:
        stepped, result, reset_key = self._advance(state, action)
        # Resetting unconditionally and selecting keeps the step branch-free, which vmap needs.
        return self._reset_where_done(stepped, result.done, reset_key), result

    def step_batch(self, states: EnvState, actions: jax.Array) -> tuple[EnvState, StepResult]:
        """`jax.vmap(step)` over a batch of envs, but the resets are computed only on the
        iterations where some env finished (a `lax.cond`): a reset costs about as much as a
        physics step, and most steps end no episode. Same results as `vmap(step)`; under a
        further vmap (over seeds) the cond becomes a select and both paths run. A raw env whose
        reset cannot be traced inside a cond (`RawEnv.resets_in_cond`) resets on every step."""
        stepped, result, reset_keys = jax.vmap(self._advance)(states, actions)
        restart = lambda: jax.vmap(self._reset_where_done)(stepped, result.done, reset_keys)  # noqa: E731
        if not getattr(self.raw, "resets_in_cond", True):
            return restart(), result  # the same results: envs whose episode did not end are kept
        return jax.lax.cond(jnp.any(result.done > 0), restart, lambda: stepped), result
