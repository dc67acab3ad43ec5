"""The tanh-squashed diagonal Gaussian of SAC's policy: u = mean + std * eps (eps per element),
a = tanh(u), log pi(a|s) = sum_i [log N(u_i; mean_i, std_i) - log(1 - tanh(u_i)^2)] (SAC paper,
eq. 21). log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)) is exact for every u, where the
seed's log(1 - a^2 + 1e-6) loses all precision once |u| > ~4 (tanh(u)^2 rounds to 1).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

_LOG_2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def log_one_minus_tanh_sq(u: jax.Array) -> jax.Array:
    """log(1 - tanh(u)^2), the log-Jacobian of tanh, in its numerically stable form."""
    return 2.0 * (_LOG_2 - u - jax.nn.softplus(-2.0 * u))


def log_prob_from_pre_tanh(u: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """log pi(tanh(u) | s), summed over the last (action) axis."""
    log_gaussian = -0.5 * jnp.square((u - mean) * jnp.exp(-log_std)) - log_std - _HALF_LOG_2PI
    return jnp.sum(log_gaussian - log_one_minus_tanh_sq(u), axis=-1)


def sample_pre_tanh(key: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """u = mean + std * eps with independent noise for every element (reparameterized)."""
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    return mean + jnp.exp(log_std) * eps


def sample_and_log_prob(key: jax.Array, mean: jax.Array, log_std: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Reparameterized a = tanh(mean + std * eps) and its summed log-probability."""
    u = sample_pre_tanh(key, mean, log_std)
    return jnp.tanh(u), log_prob_from_pre_tanh(u, mean, log_std)


def mode(mean: jax.Array) -> jax.Array:
    """The deterministic action tanh(mean), used for evaluation."""
    return jnp.tanh(mean)
