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
    """An episodic simulator without time limits or resets, acting in its own action units;
    `action_low` and `action_high` are float32 arrays of shape [action_size]."""

    name: str
    backend: str | None
    observation_size: int
    action_size: int
    action_low: np.ndarray
    action_high: np.ndarray
    default_episode_length: int
    # False where the reset cannot run inside a lax.cond that a vmap batches (MuJoCo Warp's
    # custom_vmap physics): `step_batch` then resets on every step.
    resets_in_cond: bool = True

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
