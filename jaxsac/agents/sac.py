"""What both SAC variants share: their networks, their hyperparameters and how they act."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxsac import distributions
from jaxsac.losses import SACNetworks  # noqa: F401  (re-exported)
from jaxsac.networks import Policy, QEnsemble, VNetwork

# The config fields both variants trace (a sweep may vary them); each variant adds its own.
SHARED_HPARAMS = ("policy_lr", "q_lr", "gamma", "tau", "reward_scale", "alpha")


def networks(cfg, action_size: int, with_v: bool) -> SACNetworks:
    hidden = tuple(int(h) for h in cfg.hidden_sizes)
    mm = cfg.matmul_dtype
    policy = Policy(action_size=action_size, hidden_sizes=hidden, activation=cfg.activation, log_std_min=cfg.log_std_min,
                    log_std_max=cfg.log_std_max, log_std_param=cfg.log_std_param, matmul_dtype=mm)
    q = QEnsemble(hidden, cfg.activation, cfg.num_critics, layer_norm=cfg.q_layer_norm, matmul_dtype=mm)
    v = VNetwork(hidden_sizes=hidden, activation=cfg.activation, matmul_dtype=mm) if with_v else None
    return SACNetworks(policy=policy, q=q, v=v)


def hparams(cfg, names) -> dict:
    return {name: float(getattr(cfg, name)) for name in names}


def act(nets: SACNetworks, policy_params, obs: jax.Array, key=None, deterministic: bool = False) -> jax.Array:
    mean, log_std = nets.policy.apply(policy_params, obs)
    if deterministic:
        return distributions.mode(mean)
    return distributions.sample_and_log_prob(key, mean, log_std)[0]


def example_inputs(observation_size: int, action_size: int):
    return jnp.zeros((1, observation_size), jnp.float32), jnp.zeros((1, action_size), jnp.float32)


def policy_metrics(pi_aux: dict, alpha: jax.Array) -> dict:
    log_prob = jnp.mean(pi_aux["log_prob"])
    return {"log_prob": log_prob, "entropy": -log_prob, "alpha": alpha}
