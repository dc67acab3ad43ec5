"""Shared environment types and the contract every backend implements."""

from __future__ import annotations

import abc
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct


@struct.dataclass
class EnvState:
    """State of ONE environment between steps (vmap it for a batch).

    `obs` is the observation to act on next; right after an autoreset it is the reset
    observation, while the episode's true last observation went out in `StepResult.next_obs`.
    """

    inner: Any
    obs: jax.Array
    step_count: jax.Array
    episode_return: jax.Array
    key: jax.Array


class StepResult(NamedTuple):
    """What one `step` reports about the transition it just made.

    `episode_return` and `episode_length` describe the episode ending at this step and are
    meaningful only where `done` is 1.

    `invalid` (float32 0/1) marks a transition that must not be learned from: its `next_obs`
    or `reward` is not finite (NaN or inf), or the simulator itself reports broken physics
    (MuJoCo Playground's `done`, which in its DM Control Suite envs means NaN in qpos/qvel).
    It is neither a termination nor a truncation: the env is not reset (its state stays
    broken), and a training loop should stop the run rather than store or learn from it.
    """

    next_obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    done: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array
    invalid: jax.Array


class RawEnv(abc.ABC):
    """An episodic simulator without time limits or resets, acting in its own action units.

    Subclasses set `name`, `backend`, `observation_size`, `action_size`, `action_low` and
    `action_high` (float32 numpy arrays of shape [action_size]).
    """

    name: str
    backend: str | None
    observation_size: int
    action_size: int
    action_low: np.ndarray
    action_high: np.ndarray
    default_episode_length: int
    # False for an env whose reset cannot run inside a lax.cond that a vmap (over seeds) batches
    # (MuJoCo Warp's physics is a custom_vmap, which JAX refuses there): `step_batch` then
    # computes the reset on every step instead of only on the steps where an episode ended.
    resets_in_cond: bool = True

    @abc.abstractmethod
    def reset(self, key: jax.Array) -> tuple[Any, jax.Array]:
        """Returns `(inner_state, obs)` of a fresh episode."""

    @abc.abstractmethod
    def step(self, inner: Any, action: jax.Array) -> tuple[Any, jax.Array, jax.Array, jax.Array]:
        """Returns `(inner_state, obs, reward, terminated)` for an action in env units."""

    def step_checked(self, inner: Any, action: jax.Array) -> tuple[Any, jax.Array, jax.Array, jax.Array, jax.Array]:
        """`step` plus `invalid` (float32 0/1): 1 where the simulator itself flags the
        transition as broken physics. The default flags nothing; `AutoResetEnv` adds its own
        check (observation or reward not finite) for every env either way."""
        inner, obs, reward, terminated = self.step(inner, action)
        return inner, obs, reward, terminated, jnp.zeros((), jnp.float32)
