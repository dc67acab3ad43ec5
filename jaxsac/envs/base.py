"""Shared environment types and the contract every backend implements."""

from __future__ import annotations

import abc
from typing import Any, NamedTuple

import jax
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
    """

    next_obs: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    done: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array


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

    @abc.abstractmethod
    def reset(self, key: jax.Array) -> tuple[Any, jax.Array]:
        """Returns `(inner_state, obs)` of a fresh episode."""

    @abc.abstractmethod
    def step(self, inner: Any, action: jax.Array) -> tuple[Any, jax.Array, jax.Array, jax.Array]:
        """Returns `(inner_state, obs, reward, terminated)` for an action in env units."""
