"""Named hyperparameter sets for `jaxsac train --preset NAME`: `TrainConfig` field values that
explicit flags override. Some depend on the env (the v1 paper scales Humanoid rewards by 20),
so a preset is resolved together with the env the user asked for. A registered variant brings
its own presets, and each algo names the preset it starts from on an env (`default`)."""

from __future__ import annotations

import math
from typing import Callable, Optional

from jaxsac.config import ConfigError
from jaxsac.envs import playground
from jaxsac.envs.pendulum import NAMES as PENDULUM_NAMES

# The settings known to solve Pendulum-v1 on a laptop CPU in 20k env steps.
_PENDULUM = dict(env="Pendulum-v1", hidden_sizes=(64, 64), policy_lr=1e-3, q_lr=1e-3, v_lr=1e-3, alpha_lr=1e-3,
                 total_steps=20_000, learning_starts=1_000, log_every=1_000, eval_every=2_000, eval_episodes=10,
                 checkpoint_every=5_000)

# log(0.001): Brax's SAC's std = softplus(x) + 0.001.
BRAX_LOG_STD_MIN = math.log(1e-3)

# Haarnoja et al. 2018, "Soft Actor-Critic: Off-Policy Maximum Entropy Deep RL with a Stochastic
# Actor", appendix D (shared by both papers apart from the temperature).
_PAPER = dict(env="halfcheetah", hidden_sizes=(256, 256), activation="relu", policy_lr=3e-4, q_lr=3e-4, v_lr=3e-4,
              alpha_lr=3e-4, batch_size=256, buffer_size=1_000_000, gamma=0.99, tau=0.005, updates_per_iteration=1,
              num_envs=1, total_steps=1_000_000, log_every=5_000, eval_every=10_000, eval_episodes=10,
              checkpoint_every=50_000)

# The v1 paper's per-env reward scale; every other env uses 5.
_V1_REWARD_SCALE = {"humanoid": 20.0, "humanoidstandup": 20.0}

# MuJoCo Playground's tuned SAC config for its DM Control Suite envs (`brax_sac_config` of
# mujoco_playground/config/dm_control_suite_params.py, playground 0.2.0, run through Brax 0.14.2's
# `sac.train`, whose defaults fill what the file leaves). Where each value comes from: the
# README's table "The playground-dmc preset".
_PLAYGROUND_DMC = dict(
    env="CheetahRun", algo="v2", num_envs=128, batch_size=512, updates_per_iteration=8,
    policy_lr=1e-3, q_lr=1e-3, v_lr=1e-3, alpha_lr=3e-4, alpha=1.0, target_entropy_per_action=-0.5,
    log_std_param="softplus", log_std_min=BRAX_LOG_STD_MIN, gamma=0.99, tau=0.005, reward_scale=1.0,
    hidden_sizes=(256, 256), activation="relu", q_layer_norm=True, normalize_obs=True,
    buffer_size=4_194_304, learning_starts=8_192, eval_episodes=128, log_every=16_384, checkpoint_every=524_288)

# The file's num_timesteps: 5M, and 10M for these envs (its "PendulumSwingUp" matches no env:
# Playground spells it "PendulumSwingup", which therefore trains 5M steps, here too).
_PLAYGROUND_10M_PREFIXES = ("Acrobot", "Swimmer", "Finger", "Hopper")
_PLAYGROUND_10M = ("CheetahRun", "HumanoidWalk", "PendulumSwingUp", "WalkerRun")
PLAYGROUND_EVALS = 10  # the file: num_evals=10


def _playground_dmc(env: str) -> dict:
    env = env or _PLAYGROUND_DMC["env"]
    total = 10_000_000 if env.startswith(_PLAYGROUND_10M_PREFIXES) or env in _PLAYGROUND_10M else 5_000_000
    return dict(_PLAYGROUND_DMC, env=env, total_steps=total, eval_every=total // PLAYGROUND_EVALS)


# The GPU-native recipe for the same envs: the GPU runs 8x the envs and 4x the batch of
# `playground-dmc` in about the time of its 128 envs and batch 512 (both are latency-bound on one
# H100/H200), so an iteration collects 1,024 transitions and updates on 2,048 per step.
# The policy and the temperature step once per 2 updates (the critics at every one), at twice
# Playground's learning rates: an iteration's updates cost about a fifth less for the same env
# steps to Brax's return. benchmarks/README.md has the measurements behind each value
# (`benchmarks/suite.py pg_warp_tune`, `pg_warp_single_d1`).
_FAST = dict(num_envs=1024, batch_size=2048, updates_per_iteration=16, log_every=65_536, learning_starts=16_384,
             eval_every=262_144, checkpoint_every=1_048_576, policy_delay=2, policy_lr=2e-3, alpha_lr=6e-4)
FAST_TOTAL_STEPS = 3_145_728  # 48 chunks of 64 iterations of 1,024 envs


def _fast(env: str) -> dict:
    return dict(_playground_dmc(env), **_FAST, total_steps=FAST_TOTAL_STEPS)


def _fixed(values: dict) -> Callable[[str], dict]:
    return lambda env: dict(values)


def _v1_paper(env: str) -> dict:
    return dict(_PAPER, algo="v1", alpha=1.0, reward_scale=_V1_REWARD_SCALE.get(env.lower(), 5.0))


def _v2_paper(env: str) -> dict:
    return dict(_PAPER, algo="v2", alpha=1.0, learn_alpha=True, target_entropy=None, reward_scale=1.0)


# Name -> (env name -> TrainConfig field values); the preset table of the README describes each.
PRESETS: dict[str, Callable[[str], dict]] = {
    "pendulum-v1": _fixed(dict(_PENDULUM, algo="v1", reward_scale=10.0)),
    "pendulum-v2": _fixed(dict(_PENDULUM, algo="v2", reward_scale=1.0)),
    "v1-paper": _v1_paper,
    "v2-paper": _v2_paper,
    # Brax's temperature and std: on 32 agents these diverged on none where the v2 paper's
    # (-|A|, alpha lr 6e-4, log-std clamp) diverged on two (benchmarks/NOTES.md, 2026-12-17).
    "brax-halfcheetah": _fixed(dict(
        env="halfcheetah", backend="generalized", algo="v2", num_envs=128, updates_per_iteration=32, batch_size=512,
        policy_lr=6e-4, q_lr=6e-4, v_lr=6e-4, alpha_lr=3e-4, target_entropy_per_action=-0.5, log_std_param="softplus",
        log_std_min=BRAX_LOG_STD_MIN, gamma=0.99, normalize_obs=True, buffer_size=1_048_576, learning_starts=8_192,
        total_steps=1_000_000, log_every=16_384, eval_every=65_536, eval_episodes=16, checkpoint_every=131_072)),
    "playground-dmc": _playground_dmc,
    "fast": _fast,
}


def _table() -> dict[str, Callable[[str], dict]]:
    from jaxsac.agents import registry
    return {**PRESETS, **{name: fn for v in registry.loaded() for name, fn in v.presets.items()}}


def names() -> list[str]:
    return list(_table())


def resolve(name: str, env: Optional[str] = None) -> dict:
    """The field values of preset `name` for `env` (None: the preset's own env)."""
    table = _table()
    if name not in table:  # perhaps a preset of an installed variant not loaded yet
        from jaxsac.agents import registry
        registry.load_installed()
        table = _table()
    if name not in table:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(table)}")
    values = table[name](env or "")
    if env is not None:
        values["env"] = env
        # A Brax preset moved onto Pendulum or a Playground env has no Brax physics backend there.
        if env in PENDULUM_NAMES or playground.is_playground(env):
            values["backend"] = None
    return values


def default(algo: str, env: Optional[str]) -> Optional[str]:
    """The preset `--algo algo` starts from on `env` (None: the default env) without --preset."""
    from jaxsac.agents import registry
    if algo not in registry.names():
        return None  # refused with the valid names once the config is built
    variant = registry.variant(algo)
    env = env or variant.config.env
    return variant.default_presets.get("Pendulum-v1" if env in PENDULUM_NAMES else env)


def start(preset: Optional[str] = None, env: Optional[str] = None, algo: Optional[str] = None) -> dict:
    """The field values `jaxsac train` starts from: those of `preset`, else of the default
    preset of `algo` (default v1) on `env`, else none (the config class's defaults)."""
    name = preset if preset is not None else default(algo or "v1", env)
    values = {} if name is None else resolve(name, env)
    return values if algo is None else dict(values, algo=algo)
