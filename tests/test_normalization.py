"""Tests for running observation statistics."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxsac.loop import COUNT_CAP, RunningStats

SIZE = 4
# Columns with very different offsets and scales, including |mean| >> std.
LOC = np.array([0.0, 5.0, -300.0, 1e3])
SCALE = np.array([1.0, 0.1, 20.0, 0.5])


def uneven_batches(rng, num: int):
    """Batches of random sizes, some with an extra leading axis that must be flattened."""
    out = []
    for i in range(num):
        # A few distinct sizes keep recompilation cheap while merges stay uneven.
        n = int(rng.choice([1, 7, 64, 193]))
        shape = (n, SIZE) if i % 3 else (2, n, SIZE)
        out.append(LOC + SCALE * rng.standard_normal(shape))
    return out


def test_matches_numpy_over_uneven_batches():
    rng = np.random.default_rng(0)
    batches = uneven_batches(rng, 60)
    update = jax.jit(lambda s, b: s.update(b))
    stats = RunningStats.create(SIZE)
    for b in batches:
        stats = update(stats, b.astype(np.float32))

    ref = np.concatenate([b.reshape(-1, SIZE) for b in batches]).astype(np.float32)
    ref = ref.astype(np.float64)  # float64 reference of exactly the float32 inputs
    assert int(stats.count) == ref.shape[0]
    assert stats.count.dtype == jnp.int32
    assert stats.mean.dtype == jnp.float32 and stats.var.dtype == jnp.float32
    # Mean is limited by float32 resolution of the offset; compare in units of the std.
    mean_err = np.abs(np.asarray(stats.mean, np.float64) - ref.mean(0))
    assert np.all(mean_err <= 1e-4 * SCALE + 1e-7 * np.abs(LOC)), mean_err
    # float32 E[x^2] - E[x]^2 is off by >100% on the last column; the merge stays within 1e-4.
    np.testing.assert_allclose(stats.var, ref.var(0), rtol=1e-4)


def test_first_update_and_identity_before_data():
    stats = RunningStats.create(SIZE)
    x = jnp.array([[1.0, -2.0, 3.0, 0.5]])
    np.testing.assert_allclose(stats.normalize(x, clip=None), x, rtol=1e-6)

    batch = np.arange(12, dtype=np.float32).reshape(3, SIZE)
    stats = stats.update(batch)
    np.testing.assert_allclose(stats.mean, batch.mean(0), rtol=1e-6)
    np.testing.assert_allclose(stats.var, batch.var(0), rtol=1e-6)
    assert int(stats.count) == 3


def test_single_sample_batches():
    data = np.random.default_rng(1).normal(3.0, 2.0, size=(300, SIZE)).astype(np.float32)
    update = jax.jit(lambda s, b: s.update(b))
    stats = RunningStats.create(SIZE)
    for row in data:
        stats = update(stats, row[None])
    np.testing.assert_allclose(stats.mean, data.astype(np.float64).mean(0), atol=1e-5)
    np.testing.assert_allclose(stats.var, data.astype(np.float64).var(0), rtol=1e-4)


def test_empty_batch_is_noop():
    stats = RunningStats.create(SIZE).update(np.ones((5, SIZE)))
    same = stats.update(np.zeros((0, SIZE)))
    jax.tree.map(np.testing.assert_array_equal, same, stats)


def test_rejects_wrong_feature_size():
    with pytest.raises(ValueError, match="last axis must be 4"):
        RunningStats.create(SIZE).update(np.zeros((3, SIZE + 1)))


def test_normalize_formula_and_clip():
    stats = RunningStats(
        mean=jnp.array([1.0, -1.0, 0.0, 10.0]),
        var=jnp.array([4.0, 0.25, 1.0, 1e-6]),
        count=jnp.int32(100),
    )
    x = jnp.array([[3.0, -1.5, 50.0, 9.0], [1.0, -1.0, -50.0, 10.0]])
    eps = 1e-8
    expected = (np.asarray(x) - np.asarray(stats.mean)) / np.sqrt(np.asarray(stats.var) + eps)
    np.testing.assert_allclose(stats.normalize(x, clip=None, eps=eps), expected, rtol=1e-5)

    clipped = np.asarray(stats.normalize(x, clip=5.0, eps=eps))
    np.testing.assert_allclose(clipped, np.clip(expected, -5.0, 5.0), rtol=1e-5)
    assert clipped.max() == 5.0 and clipped.min() == -5.0

    default = np.asarray(stats.normalize(x))
    assert np.abs(default).max() == 10.0

    # eps keeps a constant feature finite instead of dividing by zero.
    const = RunningStats.create(SIZE).update(np.ones((8, SIZE)))
    assert np.all(np.isfinite(const.normalize(jnp.full((SIZE,), 2.0), clip=None)))


def test_jit_and_vmap_match_unbatched():
    rng = np.random.default_rng(2)
    per_seed = [[(rng.normal(k, 1 + k, size=(n, SIZE))).astype(np.float32) for n in (5, 17, 3)]
                for k in range(3)]

    singles = []
    for batches in per_seed:
        s = RunningStats.create(SIZE)
        for b in batches:
            s = s.update(b)
        singles.append(s)

    stacked = jax.vmap(lambda _: RunningStats.create(SIZE))(jnp.arange(3))
    vupdate = jax.jit(jax.vmap(lambda s, b: s.update(b)))
    for j in range(3):
        stacked = vupdate(stacked, jnp.stack([per_seed[k][j] for k in range(3)]))

    x = jnp.asarray(rng.normal(size=(3, 6, SIZE)), jnp.float32)
    vnorm = jax.jit(jax.vmap(lambda s, v: s.normalize(v, clip=3.0)))(stacked, x)
    for k in range(3):
        got = jax.tree.map(lambda a: a[k], stacked)
        np.testing.assert_allclose(got.mean, singles[k].mean, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(got.var, singles[k].var, rtol=1e-5)
        assert int(got.count) == int(singles[k].count) == 25
        np.testing.assert_allclose(vnorm[k], singles[k].normalize(x[k], clip=3.0), rtol=1e-5)


def test_count_stays_exact_past_float32_integer_range():
    # At 1e8 a float32 count can no longer register one more sample; the int32 count can.
    assert np.float32(1e8) + np.float32(1) == np.float32(1e8)
    stats = RunningStats(mean=jnp.zeros(SIZE), var=jnp.ones(SIZE), count=jnp.int32(10**8))
    stats = stats.update(jnp.full((1, SIZE), 1e4))
    assert int(stats.count) == 10**8 + 1
    np.testing.assert_allclose(stats.mean, 1e4 / (10**8 + 1), rtol=1e-5)


def test_count_saturates_without_overflow():
    stats = RunningStats(mean=jnp.zeros(SIZE), var=jnp.ones(SIZE), count=jnp.int32(COUNT_CAP - 3))
    update = jax.jit(lambda s, b: s.update(b))
    for _ in range(3):
        stats = update(stats, jnp.full((1000, SIZE), 2.0))
        assert int(stats.count) == COUNT_CAP
        assert stats.count.dtype == jnp.int32
    # Past the cap each batch still moves the statistics with weight n / (cap + n).
    assert np.all(np.asarray(stats.mean) > 0)
    assert np.all(np.isfinite(stats.var))
    np.testing.assert_allclose(stats.mean, 2.0 * 3000 / COUNT_CAP, rtol=1e-3)
