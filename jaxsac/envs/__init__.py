"""Environments with one API: pure-JAX Pendulum-v1 and every Brax env on every backend.

`make(name)` returns an `AutoResetEnv` whose `reset(key)` / `step(state, action)` act on ONE
env (vmap them for a batch), take actions in [-1, 1], apply the time limit and autoreset.
"""

from __future__ import annotations

from jaxsac.envs import brax_env, pendulum
from jaxsac.envs.base import EnvState, RawEnv, StepResult
from jaxsac.envs.brax_env import BACKENDS, DEFAULT_BACKEND, BraxEnv
from jaxsac.envs.pendulum import Pendulum
from jaxsac.envs.wrappers import AutoResetEnv, check_episode_length

__all__ = [
    "BACKENDS",
    "DEFAULT_BACKEND",
    "AutoResetEnv",
    "BraxEnv",
    "EnvState",
    "Pendulum",
    "RawEnv",
    "StepResult",
    "make",
    "names",
]


def names() -> list[str]:
    """Every name `make` accepts, sorted."""
    return sorted({*pendulum.NAMES, *brax_env.registry()})


def make(
    name: str,
    *,
    backend: str | None = None,
    episode_length: int | None = None,
    **options,
) -> AutoResetEnv:
    """Builds env `name`; `options` go to the underlying env (brax constructor kwargs).

    `backend` picks the Brax physics pipeline (default "generalized"); Pendulum has none.
    `episode_length` is the time limit (default 200 for Pendulum, 1000 for Brax).
    """
    if episode_length is not None:
        check_episode_length(episode_length)
    if name in pendulum.NAMES:
        if backend is not None:
            raise ValueError(f"env {name!r} has no physics backend; pass backend=None, got {backend!r}")
        raw: RawEnv = Pendulum(name, **options)
    elif name in brax_env.registry():
        backend = DEFAULT_BACKEND if backend is None else backend
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; valid backends: {', '.join(BACKENDS)}")
        raw = BraxEnv(name, backend, **options)
    else:
        raise ValueError(f"unknown env {name!r}; valid names: {', '.join(names())}")
    if episode_length is None:
        episode_length = raw.default_episode_length
    return AutoResetEnv(raw, episode_length)
