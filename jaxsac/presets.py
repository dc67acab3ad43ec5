"""Named hyperparameter sets for `jaxsac train --preset NAME`.

A preset is a set of `TrainConfig` field values; explicit command-line flags override it. Some
depend on the env (the v1 paper scales Humanoid rewards by 20), so a preset is resolved
together with the env the user asked for.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Optional

from jaxsac.config import ConfigError
from jaxsac.envs import playground
from jaxsac.envs.pendulum import NAMES as PENDULUM_NAMES

# The settings known to solve Pendulum-v1 on a laptop CPU in 20k env steps.
_PENDULUM = dict(
    env="Pendulum-v1",
    hidden_sizes=(64, 64),
    policy_lr=1e-3,
    q_lr=1e-3,
    v_lr=1e-3,
    alpha_lr=1e-3,
    total_steps=20_000,
    learning_starts=1_000,
    log_every=1_000,
    eval_every=2_000,
    eval_episodes=10,
    checkpoint_every=5_000,
)

# log(0.001): Brax's SAC's std = softplus(x) + 0.001.
BRAX_LOG_STD_MIN = math.log(1e-3)

# Haarnoja et al. 2018, "Soft Actor-Critic: Off-Policy Maximum Entropy Deep RL with a Stochastic
# Actor", appendix D (shared by both papers apart from the temperature).
_PAPER = dict(
    env="halfcheetah",
    hidden_sizes=(256, 256),
    activation="relu",
    policy_lr=3e-4,
    q_lr=3e-4,
    v_lr=3e-4,
    alpha_lr=3e-4,
    batch_size=256,
    buffer_size=1_000_000,
    gamma=0.99,
    tau=0.005,
    updates_per_iteration=1,
    num_envs=1,
    total_steps=1_000_000,
    log_every=5_000,
    eval_every=10_000,
    eval_episodes=10,
    checkpoint_every=50_000,
)

# The v1 paper's per-env reward scale; every other env uses 5.
_V1_REWARD_SCALE = {"humanoid": 20.0, "humanoidstandup": 20.0}


# MuJoCo Playground's tuned SAC config for its DM Control Suite envs: `brax_sac_config` in
# mujoco_playground/config/dm_control_suite_params.py of playground 0.2.0 ("the file" below),
# with what the file leaves to the defaults of Brax's SAC (brax/training/agents/sac/train.py,
# losses.py, networks.py and training/distribution.py of brax 0.14.2). Playground runs it through
# Brax's `sac.train`.
_PLAYGROUND_DMC = dict(
    env="CheetahRun",  # jaxsac's choice: the first env of the Playground benchmark; any DMC env works
    algo="v2",  # Brax's SAC is SAC v2: twin Q with target Q networks, learned temperature
    num_envs=128,  # the file: num_envs=128
    batch_size=512,  # the file: batch_size=512
    updates_per_iteration=8,  # the file: grad_updates_per_step=8 (per step of all 128 envs)
    policy_lr=1e-3,  # the file: learning_rate=1e-3 (Brax uses it for the policy and the Q networks)
    q_lr=1e-3,  # the file: learning_rate=1e-3
    v_lr=1e-3,  # unused by v2; kept equal to the other rates
    alpha_lr=3e-4,  # Brax's SAC: its temperature optimizer is optax.adam(3e-4), whatever learning_rate is
    alpha=1.0,  # Brax's SAC: log_alpha starts at 0
    target_entropy_per_action=-0.5,  # Brax's SAC losses: target_entropy = -0.5 * action_size
    log_std_param="softplus",  # Brax's NormalTanhDistribution: std = softplus(x) + min_std
    log_std_min=BRAX_LOG_STD_MIN,  # ... with min_std = 0.001
    gamma=0.99,  # the file: discounting=0.99
    tau=0.005,  # Brax's sac.train default (the file leaves it)
    reward_scale=1.0,  # the file: reward_scaling=1.0
    hidden_sizes=(256, 256),  # Brax's make_sac_networks default (the file leaves it)
    activation="relu",  # Brax's make_sac_networks default
    q_layer_norm=True,  # the file: network_factory.q_network_layer_norm=True (the policy has none)
    normalize_obs=True,  # the file: normalize_observations=True
    # The file: max_replay_size=1048576 * 4; jaxsac allocates at most what the run writes.
    buffer_size=4_194_304,
    # The file: min_replay_size=8192 transitions before the first update (Brax prefills them
    # with its initial policy; jaxsac acts uniformly at random until then).
    learning_starts=8_192,
    # The file: num_evals=10 evaluations per run (Brax counts one at step 0; jaxsac evaluates
    # every total_steps / 10 and at the end). Brax's sac.train evaluates num_eval_envs=128
    # episodes, with the stochastic policy (deterministic_eval=False); jaxsac's evaluation is
    # deterministic.
    eval_episodes=128,
    # jaxsac's choices (no counterpart in the file): 128 iterations per chunk, a checkpoint
    # every 2**19 env steps.
    log_every=16_384,
    checkpoint_every=524_288,
    # Not settable here: episode_length and action_repeat are the env's (1000 control steps,
    # action repeat 1: the file's episode_length=env_config.episode_length, action_repeat=1);
    # impl is the machine's default (warp on a CUDA GPU with warp-lang, else jax).
)

# The file's num_timesteps: 5M, and 10M for these envs. Its "PendulumSwingUp" (also given
# action_repeat=4 there) matches no env: Playground's registry spells it "PendulumSwingup",
# so Playground itself trains that env for 5M steps with action repeat 1, and so does this preset.
_PLAYGROUND_10M_PREFIXES = ("Acrobot", "Swimmer", "Finger", "Hopper")
_PLAYGROUND_10M = ("CheetahRun", "HumanoidWalk", "PendulumSwingUp", "WalkerRun")
PLAYGROUND_EVALS = 10  # the file: num_evals=10


def _playground_dmc(env: str) -> dict:
    env = env or _PLAYGROUND_DMC["env"]
    total = 10_000_000 if env.startswith(_PLAYGROUND_10M_PREFIXES) or env in _PLAYGROUND_10M else 5_000_000
    return dict(_PLAYGROUND_DMC, env=env, total_steps=total, eval_every=total // PLAYGROUND_EVALS)


@dataclasses.dataclass(frozen=True)
class Preset:
    name: str
    description: str
    resolve: Callable[[str], dict]
    """env name -> TrainConfig field values."""


def _fixed(values: dict) -> Callable[[str], dict]:
    return lambda env: dict(values)


def _v1_paper(env: str) -> dict:
    return dict(_PAPER, algo="v1", alpha=1.0, reward_scale=_V1_REWARD_SCALE.get(env.lower(), 5.0))


def _v2_paper(env: str) -> dict:
    return dict(_PAPER, algo="v2", alpha=1.0, learn_alpha=True, target_entropy=None, reward_scale=1.0)


PRESETS: dict[str, Preset] = {
    p.name: p
    for p in (
        Preset(
            "pendulum-v1",
            "SAC v1 on Pendulum-v1, 20k steps, 2x64 networks, lr 1e-3, reward scale 10 (the default)",
            _fixed(dict(_PENDULUM, algo="v1", reward_scale=10.0)),
        ),
        Preset(
            "pendulum-v2",
            "SAC v2 on Pendulum-v1, 20k steps, 2x64 networks, lr 1e-3 (alpha too), reward scale 1",
            _fixed(dict(_PENDULUM, algo="v2", reward_scale=1.0)),
        ),
        Preset(
            "v1-paper",
            "the v1 paper: Adam 3e-4, batch 256, buffer 1e6, 2x256 ReLU, tau 0.005, reward scale 5 "
            "(Humanoid 20), alpha 1, 1M steps; env halfcheetah unless --env",
            _v1_paper,
        ),
        Preset(
            "v2-paper",
            "the v2 paper: as v1-paper with learned alpha, target entropy -|A|, reward scale 1",
            _v2_paper,
        ),
        Preset(
            "brax-halfcheetah",
            "Brax-notebook style: halfcheetah (generalized), 128 envs, 32 updates per iteration, "
            "batch 512, lr 6e-4, normalized obs, buffer 2**20, v2, 1M steps; Brax's temperature "
            "(target entropy -|A|/2, alpha lr 3e-4) and std (softplus + 0.001)",
            _fixed(
                dict(
                    env="halfcheetah",
                    backend="generalized",
                    algo="v2",
                    num_envs=128,
                    updates_per_iteration=32,
                    batch_size=512,
                    policy_lr=6e-4,
                    q_lr=6e-4,
                    v_lr=6e-4,
                    # Brax's SAC's temperature and std: on 32 agents these diverged on none
                    # where the v2 paper's (-|A|, alpha lr 6e-4, log-std clamp) diverged on two,
                    # and learned faster (benchmarks/NOTES.md, 2026-12-17).
                    alpha_lr=3e-4,
                    target_entropy_per_action=-0.5,
                    log_std_param="softplus",
                    log_std_min=BRAX_LOG_STD_MIN,
                    gamma=0.99,
                    normalize_obs=True,
                    buffer_size=1_048_576,
                    learning_starts=8_192,
                    total_steps=1_000_000,
                    log_every=16_384,
                    eval_every=65_536,
                    eval_episodes=16,
                    checkpoint_every=131_072,
                )
            ),
        ),
        Preset(
            "playground-dmc",
            "MuJoCo Playground's tuned SAC for its DM Control Suite envs: CheetahRun unless --env, v2, "
            "128 envs, 8 updates per iteration, batch 512, lr 1e-3, gamma 0.99, buffer 2**22, 8,192 "
            "warm-up steps, normalized obs, LayerNorm critics, Brax's temperature and std; 5M steps "
            "(10M for the envs Playground gives 10M)",
            _playground_dmc,
        ),
    )
}

DEFAULT = "pendulum-v1"


def names() -> list[str]:
    return list(PRESETS)


def resolve(name: str, env: Optional[str] = None) -> dict:
    """The field values of preset `name` for `env` (None: the preset's own env)."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    values = PRESETS[name].resolve(env or "")
    if env is not None:
        values["env"] = env
        # A Brax preset moved onto Pendulum or a Playground env keeps its hyperparameters but
        # has no Brax physics backend there.
        if env in PENDULUM_NAMES or playground.is_playground(env):
            values["backend"] = None
    return values
