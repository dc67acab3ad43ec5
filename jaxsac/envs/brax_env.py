"""Brax environments (any registered name, any physics backend) as `RawEnv`s."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxsac.envs.base import RawEnv

BACKENDS = ("generalized", "positional", "spring", "mjx")
DEFAULT_BACKEND = "generalized"


def registry() -> dict:
    """Brax's name -> class registry, read live so later registrations are seen."""
    from brax import envs as brax_envs
    return brax_envs._envs


def _self_scaling_classes() -> tuple[type, ...]:
    from brax.envs import humanoid, humanoidstandup, inverted_pendulum, pusher
    return humanoid.Humanoid, humanoidstandup.HumanoidStandup, inverted_pendulum.InvertedPendulum, pusher.Pusher


def action_bounds(env) -> tuple[np.ndarray, np.ndarray]:
    """The range of raw actions `env.step` responds to. Most brax envs pass the action straight to
    the actuators, whose ctrl range is then the true bound (the pipelines clip to it); a few map
    [-1, 1] onto the ctrl range inside `step` (`_self_scaling_classes`), so theirs is [-1, 1], as is
    that of unlimited actuators or envs without a system."""
    n = int(env.action_size)
    actuator = getattr(getattr(env, "sys", None), "actuator", None)
    if actuator is not None and not isinstance(env, _self_scaling_classes()):
        ctrl = np.asarray(actuator.ctrl_range, np.float64)
        if ctrl.shape == (n, 2) and np.all(np.isfinite(ctrl)):
            return ctrl[:, 0].astype(np.float32), ctrl[:, 1].astype(np.float32)
    return np.full((n,), -1.0, np.float32), np.full((n,), 1.0, np.float32)


class BraxEnv(RawEnv):
    """Inner state is brax's own `State`; `terminated` is its `done`."""

    default_episode_length = 1000

    def __init__(self, name: str, backend: str = DEFAULT_BACKEND, **options):
        from brax import envs as brax_envs
        self.name, self.backend = name, backend
        self.env = brax_envs.get_environment(name, backend=backend, **options)
        # eval_shape traces without compiling or running the (slow, eager) brax reset.
        obs = jax.eval_shape(self.env.reset, jax.random.PRNGKey(0)).obs
        if not hasattr(obs, "shape") or len(obs.shape) != 1:
            raise ValueError(f"brax env {name!r} must produce a flat observation vector, got {obs}")
        self.observation_size = int(obs.shape[0])
        self.action_size = int(self.env.action_size)
        self.action_low, self.action_high = action_bounds(self.env)

    def reset(self, key):
        s = self.env.reset(key)
        return s, s.obs.astype(jnp.float32)

    def step(self, inner, action):
        s = self.env.step(inner, action)
        return s, s.obs.astype(jnp.float32), jnp.asarray(s.reward, jnp.float32), jnp.asarray(s.done, jnp.float32)
