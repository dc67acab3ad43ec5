"""Frozen configuration records with validation that names the bad field in one line."""

from __future__ import annotations

import dataclasses
import math
from typing import Literal, Optional

from jaxsac.envs.playground import IMPLS
from jaxsac.networks import ACTIVATIONS, LOG_STD_PARAMS, MATMUL_DTYPES

FLOAT32_MAX = 3.4028234663852886e38
UINT32_MAX = 2**32 - 1
INT32_MAX = 2**31 - 1


class ConfigError(ValueError):
    """A configuration value is invalid; the message is one line naming the field."""


def _positive(name: str, value, *, allow_zero: bool = False) -> None:
    ok = value >= 0 if allow_zero else value > 0
    if not ok:
        raise ConfigError(f"{name} must be {'>= 0' if allow_zero else '> 0'}, got {value}")


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _require_type(cfg, names, ok, what: str) -> None:
    for name in names:
        if not ok(getattr(cfg, name)):
            raise ConfigError(f"{name} must be {what}, got {getattr(cfg, name)!r}")


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Hyperparameters of the SAC update (both variants)."""

    algo: str = "v1"
    """SAC variant: v1 (soft V, twin Q, target V, fixed alpha) or v2 (twin Q, target Q, learned alpha)."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layer widths of every network."""
    activation: str = "relu"
    """Hidden activation: relu, tanh, elu, gelu, silu or leaky_relu."""
    num_critics: int = 2
    """Soft Q networks in the ensemble (2 = twin Q; targets take their minimum)."""
    q_layer_norm: bool = False
    """LayerNorm after each hidden layer's activation in the Q networks, as Brax's
    q_network_layer_norm (MuJoCo Playground's tuned SAC config turns it on)."""
    matmul_dtype: str = "float32"
    """Input type of the hidden layers' matrix products: float32, or bfloat16 (inputs and weights
    rounded to bfloat16, products accumulated in float32; parameters, output heads, losses and
    optimizer stay float32)."""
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
    """v2: target entropy; default target_entropy_per_action x |A|."""
    target_entropy_per_action: float = -1.0
    """v2: the target entropy per action dimension when target_entropy is not given: -1 gives
    the v2 paper's -|A|, -0.5 Brax's SAC's -|A|/2."""
    reward_scale: float = 1.0
    """Rewards are multiplied by this in the critic target (the v1 paper uses 5, Humanoid 20)."""
    log_std_min: float = -20.0
    """Lower bound of the policy's log-std (a clamp, or the floor of the softplus form)."""
    log_std_max: float = 2.0
    """Upper clamp of the policy's log-std."""
    log_std_param: Literal["clip", "softplus"] = "clip"
    """How the policy's std head becomes a std: clip (log-std = clamp(x); no gradient outside
    the bounds) or softplus (std = softplus(x) + exp(log_std_min), as Brax's SAC)."""

    def __post_init__(self) -> None:
        validate_sac(self)

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)

    def target_entropy_for(self, action_size: int) -> float:
        """The v2 temperature's target entropy for an action space of `action_size` dimensions."""
        if self.target_entropy is not None:
            return float(self.target_entropy)
        return float(self.target_entropy_per_action) * action_size


_SAC_NUMBERS = ("policy_lr", "q_lr", "v_lr", "alpha_lr", "gamma", "tau", "alpha", "reward_scale",
                "target_entropy_per_action", "log_std_min", "log_std_max")


def validate_sac(cfg: SACConfig) -> None:
    # Types first, so a config read from JSON with a string or list in the wrong place fails
    # with the field's name rather than deep inside a comparison.
    _require_type(cfg, _SAC_NUMBERS, _is_number, "a number")
    _require_type(cfg, ("target_entropy",), lambda v: v is None or _is_number(v), "a number or None")
    # The update computes in float32: a value that is not a finite float32 turns the run NaN.
    for name in (*_SAC_NUMBERS, "target_entropy"):
        value = getattr(cfg, name)
        if value is not None and not (math.isfinite(value) and abs(value) <= FLOAT32_MAX):
            raise ConfigError(f"{name} must be finite and within float32 range (|x| <= 3.4e38), got {value}")
    _require_type(cfg, ("algo", "activation", "log_std_param", "matmul_dtype"), lambda v: isinstance(v, str), "a string")
    _require_type(cfg, ("hidden_sizes",), lambda v: isinstance(v, (tuple, list)) and all(map(_is_int, v)),
                  "a sequence of integers")
    _require_type(cfg, ("num_critics",), _is_int, "an integer")
    _require_type(cfg, ("learn_alpha", "q_layer_norm"), lambda v: isinstance(v, bool), "true or false")
    from jaxsac import agents  # the registry: a variant registered by the user is valid too

    if cfg.algo not in agents.names():
        raise ConfigError(f"algo must be one of {', '.join(agents.names())}, got {cfg.algo!r}")
    if cfg.log_std_param not in LOG_STD_PARAMS:
        raise ConfigError(f"log_std_param must be one of {', '.join(LOG_STD_PARAMS)}, got {cfg.log_std_param!r}")
    if cfg.matmul_dtype not in MATMUL_DTYPES:
        raise ConfigError(f"matmul_dtype must be one of {', '.join(MATMUL_DTYPES)}, got {cfg.matmul_dtype!r}")
    if cfg.activation not in ACTIVATIONS:
        raise ConfigError(f"activation must be one of {', '.join(sorted(ACTIVATIONS))}, got {cfg.activation!r}")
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
        raise ConfigError(f"log_std_min must be < log_std_max, got {cfg.log_std_min} >= {cfg.log_std_max}")


@dataclasses.dataclass(frozen=True)
class TrainConfig(SACConfig):
    """A whole training run: the SAC hyperparameters plus the env and the loop."""

    env: str = "Pendulum-v1"
    """Environment: Pendulum-v1, any Brax env name (ant, halfcheetah, hopper, ...) or a MuJoCo
    Playground DM Control Suite env (CheetahRun, WalkerRun, HopperHop, ...)."""
    backend: Optional[str] = None
    """Brax physics backend: generalized, positional, spring or mjx (Brax envs only)."""
    impl: Optional[str] = None
    """MuJoCo Playground physics: jax (MJX-JAX) or warp (MuJoCo Warp); default warp on a CUDA
    GPU with warp-lang installed, jax otherwise (Playground envs only)."""
    episode_length: Optional[int] = None
    """Time limit in env steps (default 200 for Pendulum, 1000 for Brax, 1000 control steps / action
    repeat for Playground); truncation bootstraps."""
    seed: int = 0
    """Random seed; with num_seeds = n the run trains seeds seed, seed+1, ..., seed+n-1."""
    num_seeds: int = 1
    """Independent agents trained together in one vmapped program."""
    total_steps: int = 20_000
    """Env steps per agent (summed over its num_envs envs); rounded up to whole chunks."""
    num_envs: int = 1
    """Parallel envs per agent; one iteration steps all of them once."""
    batch_size: int = 256
    """Transitions per gradient step."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity in transitions (at most the run's length, rounded up to whole chunks, is allocated)."""
    learning_starts: int = 1_000
    """Env steps of uniform random actions before the policy acts and updates begin."""
    updates_per_iteration: int = 1
    """Gradient steps after each iteration (each step of all num_envs envs)."""
    normalize_obs: bool = False
    """Normalize observations by running mean and variance (the buffer keeps raw ones)."""
    eval_every: int = 5_000
    """Deterministic evaluation every this many env steps (at the end of a chunk)."""
    eval_episodes: int = 10
    """Evaluation episodes (run in parallel, deterministic actions tanh(mean))."""
    log_every: int = 1_000
    """Env steps per compiled chunk; metrics are reported once a chunk."""
    checkpoint_every: int = 5_000
    """Command line: save a checkpoint every this many env steps (at the end of a chunk) and at the end."""
    keep_checkpoints: int = 3
    """Command line: checkpoints kept on disk; older ones are deleted."""
    checkpoint_buffer: bool = True
    """Command line: include the replay buffer in checkpoints (exact resume; off saves disk)."""

    def __post_init__(self) -> None:
        validate_sac(self)
        validate_train(self)


def validate_train(cfg: TrainConfig) -> None:
    _require_type(cfg, ("env",), lambda v: isinstance(v, str), "a string")
    _require_type(cfg, ("backend",), lambda v: v is None or isinstance(v, str), "a string")
    if cfg.impl is not None and cfg.impl not in IMPLS:
        raise ConfigError(f"unknown impl {cfg.impl!r}; choose one of {', '.join(IMPLS)}")
    if not _is_int(cfg.seed) or cfg.seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {cfg.seed!r}")
    _require_type(cfg, ("episode_length",), lambda v: v is None or _is_int(v), "an integer")
    _require_type(cfg, ("normalize_obs", "checkpoint_buffer"), lambda v: isinstance(v, bool), "true or false")
    for name in ("num_seeds", "total_steps", "num_envs", "batch_size", "buffer_size", "updates_per_iteration",
                 "eval_every", "eval_episodes", "log_every", "learning_starts", "checkpoint_every", "keep_checkpoints"):
        _require_type(cfg, (name,), _is_int, "an integer")
        _positive(name, getattr(cfg, name), allow_zero=name == "learning_starts")
    # Seeds become uint32 keys on the device, episode lengths and env step counters int32.
    if cfg.seed + cfg.num_seeds - 1 > UINT32_MAX:
        raise ConfigError(f"seed + num_seeds - 1 must be <= 2**32 - 1, got seed {cfg.seed} with {cfg.num_seeds} seeds")
    if cfg.episode_length is not None and cfg.episode_length > INT32_MAX:
        raise ConfigError(f"episode_length must be <= 2**31 - 1, got {cfg.episode_length}")
    if cfg.total_steps > 2**31 - 1 - cfg.log_every - cfg.num_envs:
        raise ConfigError(f"total_steps must be below 2**31 - log_every - num_envs, got {cfg.total_steps}")
    if cfg.episode_length is not None and cfg.episode_length <= 0:
        raise ConfigError(f"episode_length must be > 0, got {cfg.episode_length}")
    if cfg.batch_size > cfg.buffer_size:
        raise ConfigError(f"batch_size ({cfg.batch_size}) is larger than buffer_size ({cfg.buffer_size})")
    if cfg.num_envs > cfg.buffer_size:
        raise ConfigError(f"num_envs ({cfg.num_envs}) is larger than buffer_size ({cfg.buffer_size})")
