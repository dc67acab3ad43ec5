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


def _check(cfg, names, ok, what: str) -> None:
    """ConfigError "NAME must be WHAT, got VALUE" for the first of `names` whose value is not `ok`."""
    for name in names:
        if not ok(getattr(cfg, name)):
            raise ConfigError(f"{name} must be {what}, got {getattr(cfg, name)!r}")


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Hyperparameters of the SAC update (both variants)."""

    algo: str = "v1"
    """The agent: v1 (soft V, twin Q, target V, fixed alpha), v2 (twin Q, target Q, learned alpha)
    or a variant registered with `jaxsac.agents.register`."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layer widths of every network."""
    activation: str = "relu"
    """Hidden activation: relu, tanh, elu, gelu, silu or leaky_relu."""
    num_critics: int = 2
    """Soft Q networks in the ensemble (2 = twin Q; SAC's targets take their minimum)."""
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
    from jaxsac.agents import registry  # a variant registered or installed by the user is valid too

    # Types first, so that a config read from JSON with a string in the wrong place fails with the
    # field's name; then values (the update computes in float32: a value beyond it turns a run NaN).
    _check(cfg, _SAC_NUMBERS, _is_number, "a number")
    _check(cfg, ("target_entropy",), lambda v: v is None or _is_number(v), "a number or None")
    _check(cfg, (*_SAC_NUMBERS, "target_entropy"), lambda v: v is None or (math.isfinite(v) and abs(v) <= FLOAT32_MAX),
           "finite and within float32 range (|x| <= 3.4e38)")
    _check(cfg, ("algo", "activation", "log_std_param", "matmul_dtype"), lambda v: isinstance(v, str), "a string")
    _check(cfg, ("hidden_sizes",), lambda v: isinstance(v, (tuple, list)) and all(map(_is_int, v)),
           "a sequence of integers")
    _check(cfg, ("num_critics",), _is_int, "an integer")
    _check(cfg, ("learn_alpha", "q_layer_norm"), lambda v: isinstance(v, bool), "true or false")
    if cfg.algo not in registry.names():
        raise ConfigError(f"algo must be one of {', '.join(registry.names())}, got {cfg.algo!r} (another package's "
                          f"variant: {registry.HOW})")
    for name, choices in (("log_std_param", LOG_STD_PARAMS),
                          ("matmul_dtype", MATMUL_DTYPES), ("activation", sorted(ACTIVATIONS))):
        _check(cfg, (name,), lambda v: v in choices, "one of " + ", ".join(choices))
    _check(cfg, ("hidden_sizes",), lambda v: len(v) > 0 and all(h > 0 for h in v), "non-empty positive widths")
    _check(cfg, ("num_critics",), lambda v: v >= 1, ">= 1")
    _check(cfg, ("policy_lr", "q_lr", "v_lr", "alpha_lr", "alpha", "reward_scale"), lambda v: v > 0, "> 0")
    _check(cfg, ("gamma",), lambda v: 0.0 <= v <= 1.0, "in [0, 1]")
    _check(cfg, ("tau",), lambda v: 0.0 < v <= 1.0, "in (0, 1]")
    if cfg.log_std_min >= cfg.log_std_max:
        raise ConfigError(f"log_std_min must be < log_std_max, got {cfg.log_std_min} >= {cfg.log_std_max}")


@dataclasses.dataclass(frozen=True)
class TrainConfig(SACConfig):
    """A whole training run: the SAC hyperparameters plus the env and the loop. Its defaults are
    the library's, not a preset's: `TrainConfig.from_preset(...)` is what `jaxsac train` starts
    from. A variant with settings of its own has its runs in a subclass (`agents.register`)."""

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
    policy_delay: int = 1
    """Gradient steps per policy step: the critics (and their targets) step at every gradient step,
    the policy and the temperature at the last of each policy_delay of them (TD3's delayed policy
    update). It must divide updates_per_iteration; 1 steps everything every time, as the papers do."""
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
        from jaxsac.agents import registry
        expected = registry.config_class(self.algo)
        if type(self) is not expected:
            raise ConfigError(f"algo {self.algo} has its runs in {expected.__module__}.{expected.__qualname__}, not "
                              f"{type(self).__qualname__}: build it with that or TrainConfig.from_preset(algo=...)")

    @classmethod
    def from_preset(cls, preset: Optional[str] = None, **fields) -> "TrainConfig":
        """The config of `jaxsac train [--preset PRESET] [--FIELD VALUE ...]`: the preset's values
        (default: the algo's preset for the env, pendulum-v1 on Pendulum), then `fields`, in the
        algo's config class (this class's algo unless the preset or `fields` name one)."""
        from jaxsac import presets
        from jaxsac.agents import registry
        own = cls.__dataclass_fields__["algo"].default
        values = presets.start(preset, fields.get("env"), fields.get("algo", own if preset is None else None))
        values = {"algo": own, **values, **fields}
        config = registry.config_class(values["algo"])
        unknown = sorted(set(values) - {f.name for f in dataclasses.fields(config)})
        if unknown:
            raise ConfigError(f"{unknown[0]} is not a setting of algo {values['algo']}")
        return config(**values)


_COUNTS = ("num_seeds", "total_steps", "num_envs", "batch_size", "buffer_size", "updates_per_iteration",
           "policy_delay", "eval_every", "eval_episodes", "log_every", "checkpoint_every", "keep_checkpoints")


def validate_train(cfg: TrainConfig) -> None:
    _check(cfg, ("env",), lambda v: isinstance(v, str), "a string")
    _check(cfg, ("backend",), lambda v: v is None or isinstance(v, str), "a string")
    if cfg.impl is not None and cfg.impl not in IMPLS:
        raise ConfigError(f"unknown impl {cfg.impl!r}; choose one of {', '.join(IMPLS)}")
    _check(cfg, ("seed",), lambda v: _is_int(v) and v >= 0, "a non-negative integer")
    _check(cfg, ("episode_length",), lambda v: v is None or _is_int(v), "an integer")
    _check(cfg, ("normalize_obs", "checkpoint_buffer"), lambda v: isinstance(v, bool), "true or false")
    _check(cfg, (*_COUNTS, "learning_starts"), _is_int, "an integer")
    _check(cfg, _COUNTS, lambda v: v > 0, "> 0")
    _check(cfg, ("learning_starts",), lambda v: v >= 0, ">= 0")
    _check(cfg, ("episode_length",), lambda v: v is None or v > 0, "> 0")
    # Seeds become uint32 keys on the device, episode lengths and env step counters int32.
    if cfg.seed + cfg.num_seeds - 1 > UINT32_MAX:
        raise ConfigError(f"seed + num_seeds - 1 must be <= 2**32 - 1, got seed {cfg.seed} with {cfg.num_seeds} seeds")
    _check(cfg, ("episode_length",), lambda v: v is None or v <= INT32_MAX, "<= 2**31 - 1")
    if cfg.total_steps > 2**31 - 1 - cfg.log_every - cfg.num_envs:
        raise ConfigError(f"total_steps must be below 2**31 - log_every - num_envs, got {cfg.total_steps}")
    if cfg.updates_per_iteration % cfg.policy_delay:
        raise ConfigError(f"policy_delay ({cfg.policy_delay}) must divide updates_per_iteration "
                          f"({cfg.updates_per_iteration}): each iteration's updates are whole groups of policy_delay")
    for name in ("batch_size", "num_envs"):
        if getattr(cfg, name) > cfg.buffer_size:
            raise ConfigError(f"{name} ({getattr(cfg, name)}) is larger than buffer_size ({cfg.buffer_size})")
