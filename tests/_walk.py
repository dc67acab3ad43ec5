"""A toy env for the tests of what does not depend on the physics (autoreset, evaluation): it
compiles in a fraction of a physics engine's time."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxsac import envs


class Walk(envs.RawEnv):
    """A walk towards 1 from a random start in [0, 0.5], at a speed the action sets: it ends
    (terminates) where it crosses 1, after a number of steps that differs per start and policy."""
    name, backend, observation_size, action_size, default_episode_length = "walk", None, 1, 1, 100
    action_low, action_high = np.array([-1.0], np.float32), np.array([1.0], np.float32)

    def reset(self, key):
        x = jax.random.uniform(key, (), minval=0.0, maxval=0.5)
        return x, x[None]

    def step(self, x, action):
        x = x + 0.02 + 0.015 * action[0]
        return x, x[None], 1.0 + action[0], (x >= 1.0).astype(jnp.float32)


def walk(episode_length: int = 100) -> envs.AutoResetEnv:
    return envs.AutoResetEnv(Walk(), episode_length)
