"""Flax networks of SAC: the tanh-Gaussian policy, a twin-Q ensemble and the soft V. As in the
seed, hidden layers use PyTorch's default init (uniform in +-1/sqrt(fan_in)) and output layers
uniform in +-`init_w` (3e-3).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "relu": nn.relu, "tanh": jnp.tanh, "elu": nn.elu, "gelu": nn.gelu, "silu": nn.silu, "leaky_relu": nn.leaky_relu}

# How the policy's std head becomes a std (`Policy.log_std_param`).
LOG_STD_PARAMS = ("clip", "softplus")
# Input types of the hidden layers' matrix products (`TorchDense.matmul_dtype`).
MATMUL_DTYPES = ("float32", "bfloat16")


def get_activation(name: str) -> Callable[[jax.Array], jax.Array]:
    try:
        return ACTIVATIONS[name]
    except KeyError:
        raise ValueError(f"unknown activation {name!r}; choose one of {', '.join(sorted(ACTIVATIONS))}") from None


def uniform(key, shape, dtype=jnp.float32, low=0.0, high=1.0) -> jax.Array:
    """`jax.random.uniform(key, shape, dtype, low, high)`, drawn as the first values of a draw whose
    length is a power of two. Partitionable threefry numbers its values by their flat index, so
    they are the same; a network's parameters then share a few compiled kernels, not one a shape."""
    size = math.prod(shape)
    typed = jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)
    impl = str(jax.random.key_impl(key)) if typed else jax.config.jax_default_prng_impl
    if impl != "threefry2x32" or not jax.config.jax_threefry_partitionable:
        return jax.random.uniform(key, shape, dtype, low, high)
    return jax.random.uniform(key, (1 << (size - 1).bit_length(),), dtype, low, high)[:size].reshape(shape)


def uniform_init(scale: float):
    def init(key, shape, dtype=jnp.float32):
        return uniform(key, shape, dtype, -scale, scale)

    return init


class TorchDense(nn.Module):
    """Dense layer with PyTorch's default init: kernel and bias uniform in +-1/sqrt(fan_in).
    `matmul_dtype` "bfloat16": the product's inputs rounded to bfloat16, accumulated in float32."""

    features: int
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        bound = 1.0 / float(x.shape[-1]) ** 0.5
        kernel = self.param("kernel", uniform_init(bound), (x.shape[-1], self.features))
        bias = self.param("bias", uniform_init(bound), (self.features,))
        if self.matmul_dtype == "float32":
            return x @ kernel + bias
        dt = jnp.dtype(self.matmul_dtype)
        return jnp.matmul(x.astype(dt), kernel.astype(dt), preferred_element_type=jnp.float32) + bias


class MLPTorso(nn.Module):
    """Dense + activation per hidden size, each followed by a LayerNorm when `layer_norm` is set:
    the order of Brax's `MLP(layer_norm=True)` (its SAC's `q_network_layer_norm`)."""

    hidden_sizes: Sequence[int] = (256, 256)
    activation: str = "relu"
    layer_norm: bool = False
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        act = get_activation(self.activation)
        for i, width in enumerate(self.hidden_sizes):
            x = act(TorchDense(width, self.matmul_dtype, name=f"hidden_{i}")(x))
            if self.layer_norm:
                x = nn.LayerNorm(name=f"layer_norm_{i}")(x)
        return x


def _head(features: int, init_w: float, name: str) -> nn.Dense:
    return nn.Dense(features, kernel_init=uniform_init(init_w), bias_init=uniform_init(init_w), name=name)


class Policy(nn.Module):
    """pi_phi(.|s): mean and log-std heads. `log_std_param` "clip": log-std = the head clamped
    to [log_std_min, log_std_max]; "softplus": std = softplus(head) + exp(log_std_min), its log
    clamped above at log_std_max."""

    action_size: int
    hidden_sizes: Sequence[int] = (256, 256)
    activation: str = "relu"
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    log_std_param: str = "clip"
    init_w: float = 3e-3
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        h = MLPTorso(self.hidden_sizes, self.activation, matmul_dtype=self.matmul_dtype, name="torso")(obs)
        mean = _head(self.action_size, self.init_w, "mean")(h)
        log_std = _head(self.action_size, self.init_w, "log_std")(h)
        if self.log_std_param == "softplus":
            log_std = jnp.log(jax.nn.softplus(log_std) + math.exp(self.log_std_min))
            return mean, jnp.minimum(log_std, self.log_std_max)
        if self.log_std_param != "clip":
            raise ValueError(f"unknown log_std_param {self.log_std_param!r}; choose one of {', '.join(LOG_STD_PARAMS)}")
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


class _QNetwork(nn.Module):
    hidden_sizes: Sequence[int]
    activation: str
    init_w: float
    layer_norm: bool = False
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        h = MLPTorso(self.hidden_sizes, self.activation, self.layer_norm, self.matmul_dtype, name="torso")(x)
        return _head(1, self.init_w, "out")(h)[..., 0]


class QEnsemble(nn.Module):
    """`num_critics` soft Q networks with stacked parameters (leading axis num_critics, each its
    own init key), evaluated by one vmap. Output: [num_critics, *batch]."""

    hidden_sizes: Sequence[int] = (256, 256)
    activation: str = "relu"
    num_critics: int = 2
    init_w: float = 3e-3
    layer_norm: bool = False
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(_QNetwork, variable_axes={"params": 0}, split_rngs={"params": True}, in_axes=None,
                           out_axes=0, axis_size=self.num_critics)
        return ensemble(self.hidden_sizes, self.activation, self.init_w, self.layer_norm, self.matmul_dtype,
                        name="critics")(obs, action)


class VNetwork(nn.Module):
    """V_psi(s): the soft state value of SAC v1. Output: [*batch]."""

    hidden_sizes: Sequence[int] = (256, 256)
    activation: str = "relu"
    init_w: float = 3e-3
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        h = MLPTorso(self.hidden_sizes, self.activation, matmul_dtype=self.matmul_dtype, name="torso")(obs)
        return _head(1, self.init_w, "out")(h)[..., 0]
