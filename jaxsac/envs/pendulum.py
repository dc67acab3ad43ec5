"""Pure-JAX replica of gymnasium's `Pendulum-v1` (classic-control swing-up)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxsac.envs.base import RawEnv

NAMES = ("Pendulum-v1", "pendulum")

MAX_SPEED = 8.0
MAX_TORQUE = 2.0
DT = 0.05
MASS = 1.0
LENGTH = 1.0
# gymnasium samples theta in [-pi, pi] and theta_dot in [-1, 1] by default.
INIT_HIGH = (np.pi, 1.0)


def angle_normalize(x: jax.Array) -> jax.Array:
    """Wraps an angle to [-pi, pi)."""
    return ((x + jnp.pi) % (2 * jnp.pi)) - jnp.pi


class Pendulum(RawEnv):
    """Inner state is `[theta, theta_dot]`; the episode never terminates. `dtype` float64 (with
    `jax.enable_x64`) reproduces gymnasium's trajectories to rounding, where float32's grows."""

    backend = None
    observation_size = 3
    action_size = 1
    default_episode_length = 200

    def __init__(self, name: str = "Pendulum-v1", g: float = 10.0, dtype=jnp.float32):
        self.name = name
        self.g = float(g)
        self.dtype = jnp.dtype(dtype)
        self.action_low = np.full((1,), -MAX_TORQUE, np.float32)
        self.action_high = np.full((1,), MAX_TORQUE, np.float32)

    def _obs(self, state: jax.Array) -> jax.Array:
        th, thdot = state[0], state[1]
        return jnp.stack([jnp.cos(th), jnp.sin(th), thdot]).astype(self.dtype)

    def reset(self, key):
        high = jnp.asarray(INIT_HIGH, self.dtype)
        state = jax.random.uniform(key, (2,), self.dtype, -high, high)
        return state, self._obs(state)

    def step(self, inner, action):
        th, thdot = inner[0], inner[1]
        u = jnp.clip(jnp.asarray(action, self.dtype).reshape(-1)[0], -MAX_TORQUE, MAX_TORQUE)
        # gymnasium scores the state the action is taken in, not the one it leads to.
        costs = angle_normalize(th) ** 2 + 0.1 * thdot**2 + 0.001 * u**2
        newthdot = thdot + (3 * self.g / (2 * LENGTH) * jnp.sin(th) + 3.0 / (MASS * LENGTH**2) * u) * DT
        newthdot = jnp.clip(newthdot, -MAX_SPEED, MAX_SPEED)
        newth = th + newthdot * DT
        state = jnp.stack([newth, newthdot]).astype(self.dtype)
        return state, self._obs(state), (-costs).astype(self.dtype), jnp.zeros((), self.dtype)
