"""The tanh-Gaussian: log-prob against the seed's formula and an independent float64 one."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxsac import distributions


def seed_log_prob(u, mean, std, epsilon=1e-6):
    """The seed's formula, summed over the action axis, in numpy float64."""
    gauss = stats.norm.logpdf(u, loc=mean, scale=std)
    return np.sum(gauss - np.log(1.0 - np.tanh(u) ** 2 + epsilon), axis=-1)


def exact_log_prob(u, mean, std):
    """Independent float64 form: 1 - tanh(u)^2 = sech(u)^2, so log of it = -2 log cosh(u)."""
    gauss = stats.norm.logpdf(u, loc=mean, scale=std)
    return np.sum(gauss + 2.0 * np.log(np.cosh(u)), axis=-1)


def _inputs(seed, n, dim, u_max):
    rng = np.random.default_rng(seed)
    mean = rng.uniform(-u_max, u_max, (n, dim))
    log_std = rng.uniform(-3.0, 1.0, (n, dim))
    u = np.clip(mean + np.exp(log_std) * rng.standard_normal((n, dim)), -u_max, u_max)
    return u, mean, log_std


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matches_seed_formula_in_float64_where_it_is_exact(seed):
    u, mean, log_std = _inputs(seed, 512, 6, 3.0)
    with jax.enable_x64(True):
        ours = np.asarray(distributions.log_prob_from_pre_tanh(jnp.asarray(u), jnp.asarray(mean), jnp.asarray(log_std)))
        assert ours.dtype == np.float64
    std = np.exp(log_std)
    # With its 1e-6 guard removed the seed's formula is the exact density.
    np.testing.assert_allclose(ours, seed_log_prob(u, mean, std, epsilon=0.0), rtol=1e-11, atol=1e-11)
    # With the guard it differs by exactly sum log(1 + 1e-6 / (1 - tanh^2)), which is small here.
    guard = np.sum(np.log1p(1e-6 / (1.0 - np.tanh(u) ** 2)), axis=-1)
    np.testing.assert_allclose(ours - seed_log_prob(u, mean, std), guard, rtol=1e-6, atol=1e-12)
    assert np.max(guard) < 1e-3


def test_stays_exact_for_large_pre_tanh_values_where_seed_formula_fails():
    u = np.concatenate([np.linspace(-20.0, 20.0, 401)[:, None]] * 6, axis=1)
    mean = np.zeros_like(u) + 0.5 * np.sign(u) * np.abs(u)
    log_std = np.full_like(u, 0.5)
    ours32 = np.asarray(distributions.log_prob_from_pre_tanh(jnp.float32(u), jnp.float32(mean), jnp.float32(log_std)))
    ref = exact_log_prob(u, mean, np.exp(log_std))
    assert np.all(np.isfinite(ours32))
    np.testing.assert_allclose(ours32, ref, rtol=2e-6, atol=2e-4)
    # The seed's formula is off by tens of nats at |u| = 20 (tanh(u)^2 rounds to 1).
    seed_err = np.abs(seed_log_prob(u, mean, np.exp(log_std)) - ref)
    assert seed_err[np.abs(u[:, 0]) >= 15].min() > 10.0
    # In float32 the seed's formula is already wrong at |u| = 6.
    with np.errstate(divide="ignore"):
        seed32 = np.sum(
            stats.norm.logpdf(u, mean, np.exp(log_std)).astype(np.float32)
            - np.log(np.float32(1.0) - np.tanh(u.astype(np.float32)) ** 2 + np.float32(1e-6)),
            axis=-1,
        )
    assert np.abs(seed32 - ref)[np.abs(u[:, 0]) >= 8].min() > 1.0


def test_sample_uses_independent_noise_per_element_and_matches_log_prob():
    key = jax.random.key(0)
    mean = jnp.zeros((4096, 6))
    log_std = jnp.zeros((4096, 6))
    u = distributions.sample_pre_tanh(key, mean, log_std)
    # Per-element noise: columns and rows differ, and each element is standard normal.
    assert float(jnp.std(u[:, 0] - u[:, 1])) > 1.0
    assert float(jnp.std(u[0] - u[1])) > 0.5
    assert stats.kstest(np.asarray(u).ravel(), "norm").pvalue > 1e-3
    action, log_prob = distributions.sample_and_log_prob(key, mean, log_std)
    np.testing.assert_allclose(np.asarray(action), np.tanh(np.asarray(u)), rtol=1e-6, atol=1e-7)
    ref = exact_log_prob(np.asarray(u, np.float64), np.zeros((4096, 6)), np.ones((4096, 6)))
    np.testing.assert_allclose(np.asarray(log_prob), ref, rtol=1e-5, atol=1e-4)


def test_log_prob_is_the_density_of_the_squashed_action():
    # Monte Carlo check in 1-D: histogram density of a = tanh(u) equals exp(log pi(a)).
    key = jax.random.key(1)
    mean, log_std = jnp.full((200_000, 1), 0.3), jnp.full((200_000, 1), -0.2)
    action, _ = distributions.sample_and_log_prob(key, mean, log_std)
    hist, edges = np.histogram(np.asarray(action[:, 0]), bins=40, range=(-0.95, 0.95))
    centres = 0.5 * (edges[1:] + edges[:-1])
    density = hist / (200_000 * (edges[1] - edges[0]))
    u = np.arctanh(centres)[:, None]
    predicted = np.exp(np.asarray(distributions.log_prob_from_pre_tanh(
        jnp.float32(u), jnp.full((40, 1), 0.3), jnp.full((40, 1), -0.2))))
    np.testing.assert_allclose(density, predicted, rtol=0.06, atol=0.01)


def test_mode_is_tanh_of_mean():
    mean = jnp.linspace(-5, 5, 11)
    np.testing.assert_allclose(np.asarray(distributions.mode(mean)), np.tanh(np.linspace(-5, 5, 11)), rtol=1e-6)
