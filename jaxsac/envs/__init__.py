"""Environments with one API: pure-JAX Pendulum-v1, every Brax env on every backend, and MuJoCo
Playground's DM Control Suite envs on MJX-JAX or MuJoCo Warp. `make(name)` returns an
`AutoResetEnv`: one env per `reset`/`step` (vmap them), actions in [-1, 1], time limit, autoreset."""

from __future__ import annotations

from jaxsac.envs import brax_env, pendulum, playground
from jaxsac.envs.base import AutoResetEnv, EnvState, RawEnv, StepResult, check_positive_int
from jaxsac.envs.brax_env import BACKENDS, DEFAULT_BACKEND, BraxEnv
from jaxsac.envs.pendulum import Pendulum
from jaxsac.envs.playground import IMPLS, PlaygroundEnv

__all__ = ["BACKENDS", "DEFAULT_BACKEND", "IMPLS", "AutoResetEnv", "BraxEnv", "EnvState", "Pendulum",
           "PlaygroundEnv", "RawEnv", "StepResult", "make", "names", "preload", "refused"]


def _brax_names():
    # The first import of brax imports MJX, which prints a notice when warp is missing.
    with playground.quiet():
        return brax_env.registry()


def names() -> list[str]:
    """Every name `make` accepts, sorted (Playground's only when it is installed)."""
    return sorted({*pendulum.NAMES, *_brax_names(), *playground.names()})


def refused() -> dict[str, str]:
    """Env names `make` knows but refuses, each with its one-line reason."""
    return playground.refused()


def preload(name: str) -> None:
    """Import what env `name` needs that takes seconds (MuJoCo Playground), if it is installed;
    nothing for an unknown name or a suite not installed (`make` then says why, in one line)."""
    if playground.is_playground(name) and playground.refusal(name) is None:
        playground.registry()


def make(name: str, *, backend: str | None = None, impl: str | None = None, episode_length: int | None = None,
         **options) -> AutoResetEnv:
    """Env `name`; `options` go to the raw env (brax kwargs, or `PlaygroundEnv`'s action_repeat, obs_keys,
    config_overrides). `backend` is a Brax env's physics, `impl` a Playground env's; `episode_length`
    defaults to 200 for Pendulum, 1000 for Brax, 1000 control steps / action_repeat for Playground."""
    if episode_length is not None:  # refused before a slow env load
        check_positive_int(episode_length, "episode_length")
    if impl is not None and not playground.is_playground(name):
        raise ValueError(f"impl is for MuJoCo Playground envs; {name!r} is not one (got impl {impl!r})")
    if name in pendulum.NAMES:
        if backend is not None:
            raise ValueError(f"env {name!r} has no physics backend; pass backend=None, got {backend!r}")
        raw: RawEnv = Pendulum(name, **options)
    elif playground.is_playground(name):
        if backend is not None:
            raise ValueError(f"backend is for Brax envs; {name!r} is a MuJoCo Playground env, whose physics is "
                             f"chosen by impl ({', '.join(IMPLS)}), got backend {backend!r}")
        raw = PlaygroundEnv(name, impl, **options)
    elif name in _brax_names():
        backend = DEFAULT_BACKEND if backend is None else backend
        if backend not in BACKENDS:
            raise ValueError(f"unknown backend {backend!r}; valid backends: {', '.join(BACKENDS)}")
        raw = BraxEnv(name, backend, **options)
    else:
        raise ValueError(f"unknown env {name!r}; valid names: {', '.join(names())}")
    return AutoResetEnv(raw, raw.default_episode_length if episode_length is None else episode_length)
