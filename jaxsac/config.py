"""Frozen configuration records with validation that names the bad field in one line."""

from __future__ import annotations

import dataclasses
from typing import Literal, Optional

from jaxsac.networks import ACTIVATIONS

ALGOS = ("v1", "v2")


class ConfigError(ValueError):
    """A configuration value is invalid; the message is one line naming the field."""


def _positive(name: str, value, *, allow_zero: bool = False) -> None:
    ok = value >= 0 if allow_zero else value > 0
    if not ok:
        raise ConfigError(f"{name} must be {'>= 0' if allow_zero else '> 0'}, got {value}")


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Hyperparameters of the SAC update (both variants)."""

    algo: Literal["v1", "v2"] = "v1"
    """SAC variant: v1 (soft V, twin Q, target V, fixed alpha) or v2 (twin Q, target Q, learned alpha)."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layer widths of every network."""
    activation: str = "relu"
    """Hidden activation: relu, tanh, elu, gelu, silu or leaky_relu."""
    num_critics: int = 2
    """Soft Q networks in the ensemble (2 = twin Q; targets take their minimum)."""
    policy_lr: float = 3e-4
    """Adam learning rate of the policy."""
    q_lr: float = 3e-4
    """Adam learning rate of the Q ensemble."""
    v_lr: float = 3e-4
    """Adam learning rate of the V network (v1 only)."""
    alpha_lr: float = 3e-4
    """Adam learning rate of log alpha (v2 with learned temperature)."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak rate of the target network: target <- tau * online + (1 - tau) * target."""
    alpha: float = 1.0
    """Entropy temperature: fixed in v1 (and in v2 with --no-learn-alpha), the initial value otherwise."""
    learn_alpha: bool = True
    """v2: learn the temperature against the target entropy."""
    target_entropy: Optional[float] = None
    """v2: target entropy; default -|A|."""
    reward_scale: float = 1.0
    """Rewards are multiplied by this in the critic target (the v1 paper uses 5, Humanoid 20)."""
    log_std_min: float = -20.0
    """Lower clamp of the policy's log-std."""
    log_std_max: float = 2.0
    """Upper clamp of the policy's log-std."""

    def __post_init__(self) -> None:
        validate_sac(self)

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)


def validate_sac(cfg: SACConfig) -> None:
    if cfg.algo not in ALGOS:
        raise ConfigError(f"unknown algo {cfg.algo!r}; choose one of {', '.join(ALGOS)}")
    if cfg.activation not in ACTIVATIONS:
        raise ConfigError(
            f"unknown activation {cfg.activation!r}; choose one of {', '.join(sorted(ACTIVATIONS))}"
        )
    if not cfg.hidden_sizes or any(int(h) <= 0 for h in cfg.hidden_sizes):
        raise ConfigError(f"hidden_sizes must be non-empty positive widths, got {cfg.hidden_sizes}")
    if cfg.num_critics < 1:
        raise ConfigError(f"num_critics must be >= 1, got {cfg.num_critics}")
    for name in ("policy_lr", "q_lr", "v_lr", "alpha_lr", "alpha", "reward_scale"):
        _positive(name, getattr(cfg, name))
    if not 0.0 <= cfg.gamma <= 1.0:
        raise ConfigError(f"gamma must be in [0, 1], got {cfg.gamma}")
    if not 0.0 < cfg.tau <= 1.0:
        raise ConfigError(f"tau must be in (0, 1], got {cfg.tau}")
    if cfg.log_std_min >= cfg.log_std_max:
        raise ConfigError(
            f"log_std_min must be < log_std_max, got {cfg.log_std_min} >= {cfg.log_std_max}"
        )
