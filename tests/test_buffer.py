"""Tests for the device ring replay buffer."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chisquare

from jaxsac.buffer import MAX_CAPACITY, ReplayBuffer, _wrapping_add, estimate_nbytes
from jaxsac.types import Transition

OBS_DIM = 2
EXAMPLE = Transition(
    obs=jnp.zeros((OBS_DIM,), jnp.float32),
    action=jnp.zeros((1,), jnp.float32),
    reward=jnp.zeros((), jnp.float32),
    next_obs=jnp.zeros((OBS_DIM,), jnp.float32),
    terminated=jnp.zeros((), jnp.bool_),
)


def make_rows(ids) -> Transition:
    """Transitions whose every field encodes its id, so any slot can be traced back."""
    ids = jnp.asarray(ids, jnp.float32)
    return Transition(
        obs=jnp.stack([ids] * OBS_DIM, axis=-1),
        action=(-ids)[..., None],
        reward=ids,
        next_obs=jnp.stack([ids + 0.5] * OBS_DIM, axis=-1),
        terminated=(ids.astype(jnp.int32) % 2) == 1,
    )


def assert_consistent(t: Transition) -> np.ndarray:
    """Check that the fields of each row belong to the same transition; return the ids."""
    ids = np.asarray(t.reward)
    np.testing.assert_array_equal(np.asarray(t.obs), np.stack([ids] * OBS_DIM, -1))
    np.testing.assert_array_equal(np.asarray(t.action)[..., 0], -ids)
    np.testing.assert_array_equal(np.asarray(t.next_obs), np.stack([ids + 0.5] * OBS_DIM, -1))
    np.testing.assert_array_equal(np.asarray(t.terminated), ids.astype(np.int64) % 2 == 1)
    return ids


def fill(buf: ReplayBuffer, total: int, chunk: int, start: int = 0) -> ReplayBuffer:
    for lo in range(start, start + total, chunk):
        hi = min(lo + chunk, start + total)
        buf = buf.add(make_rows(np.arange(lo, hi)))
    return buf


def test_wraparound_keeps_newest_rows():
    capacity, chunk = 10, 3  # 3 does not divide 10, so some chunk straddles the ring end
    buf = ReplayBuffer.create(capacity, EXAMPLE)
    total = 0
    for _ in range(9):
        buf = buf.add(make_rows(np.arange(total, total + chunk)))
        total += chunk
        assert int(buf.position) == total % capacity
        assert int(buf.size) == min(total, capacity)
        assert buf.position.dtype == jnp.int32 and buf.size.dtype == jnp.int32

    ids = assert_consistent(buf.data)
    # Each id sits in slot id % capacity and exactly the newest `capacity` ids survive.
    assert sorted(ids.astype(int)) == list(range(total - capacity, total))
    for slot, i in enumerate(ids.astype(int)):
        assert i % capacity == slot


_jit_add = jax.jit(lambda b, r: b.add(r))


# Small ranges keep the number of distinct (capacity, n) compilations low.
@settings(max_examples=15, deadline=None)
@given(
    capacity=st.integers(1, 6),
    chunks=st.lists(st.integers(1, 6), min_size=1, max_size=8),
)
def test_matches_reference_ring(capacity, chunks):
    buf = ReplayBuffer.create(capacity, EXAMPLE)
    model = [None] * capacity
    pos = size = next_id = 0
    for n in chunks:
        n = min(n, capacity)
        ids = list(range(next_id, next_id + n))
        next_id += n
        buf = _jit_add(buf, make_rows(ids))
        for i in ids:
            model[pos] = i
            pos = (pos + 1) % capacity
            size = min(size + 1, capacity)
        assert (int(buf.position), int(buf.size)) == (pos, size)
    filled = np.array([m is not None for m in model])
    assert filled.sum() == size
    stored = assert_consistent(jax.tree.map(lambda x: x[filled], buf.data)).astype(int)
    assert list(stored) == [m for m in model if m is not None]


def test_samples_only_written_slots():
    buf = fill(ReplayBuffer.create(100, EXAMPLE), total=37, chunk=5)
    batch = jax.jit(lambda b, k: b.sample(k, 5000))(buf, jax.random.key(0))
    ids = assert_consistent(batch)
    assert ids.min() >= 0 and ids.max() < 37
    assert set(ids.astype(int)) == set(range(37))


def test_sample_batches_draws_independent_batches_of_written_slots():
    buf = fill(ReplayBuffer.create(100, EXAMPLE), total=37, chunk=5)
    batches = jax.jit(lambda b, k: b.sample_batches(k, 32, 200))(buf, jax.random.key(2))
    for got, ex in zip(batches, EXAMPLE):
        assert got.shape == (32, 200, *ex.shape) and got.dtype == ex.dtype
    ids = assert_consistent(jax.tree.map(lambda x: x.reshape(32 * 200, *x.shape[2:]), batches)).reshape(32, 200)
    assert ids.min() >= 0 and ids.max() < 37 and set(ids.astype(int).ravel()) == set(range(37))
    assert len({tuple(row) for row in ids.astype(int)}) == 32  # no two batches repeat


def test_sample_shapes_and_dtypes():
    buf = fill(ReplayBuffer.create(20, EXAMPLE), total=25, chunk=4)
    batch = buf.sample(jax.random.key(1), 7)
    for got, ex in zip(batch, EXAMPLE):
        assert got.shape == (7, *ex.shape)
        assert got.dtype == ex.dtype


# Uniformity: the same chi-square check must accept the real sampler and reject biased ones.
SAMPLES = 100_000
P_THRESHOLD = 1e-3


def _uniformity_pvalue(ids: np.ndarray, size: int) -> float:
    counts = np.bincount(ids.astype(int), minlength=size)
    assert counts.shape == (size,), "ids outside [0, size)"
    return float(chisquare(counts).pvalue)


def _biased_wraps_extra(buf: ReplayBuffer, key) -> jax.Array:
    # A classic modulo bias: slot 0 is drawn twice as often as the others.
    idx = jax.random.randint(key, (SAMPLES,), 0, buf.size + 1) % buf.size
    return buf.data.reward[idx]


def _biased_skips_last(buf: ReplayBuffer, key) -> jax.Array:
    # Off-by-one upper bound: the newest-or-last slot is never drawn.
    idx = jax.random.randint(key, (SAMPLES,), 0, buf.size - 1)
    return buf.data.reward[idx]


@pytest.mark.parametrize("total", [30, 73])  # partly filled, and wrapped around
def test_sampling_is_uniform(total):
    capacity = 50
    buf = fill(ReplayBuffer.create(capacity, EXAMPLE), total=total, chunk=7)
    size = int(buf.size)
    key = jax.random.key(123)

    # Map ids back to slots so the bins are [0, size) whether or not the ring has wrapped.
    def slots(rewards):
        return np.asarray(rewards).astype(int) % capacity

    good = buf.sample(key, SAMPLES).reward
    assert _uniformity_pvalue(slots(good), size) > P_THRESHOLD

    for biased in (_biased_wraps_extra, _biased_skips_last):
        assert _uniformity_pvalue(slots(biased(buf, key)), size) < P_THRESHOLD, biased.__name__


def _big_buffer(capacity: int = 10_000, obs_dim: int = 64) -> tuple[ReplayBuffer, Transition]:
    example = Transition(
        obs=jnp.zeros((obs_dim,)),
        action=jnp.zeros((8,)),
        reward=jnp.zeros(()),
        next_obs=jnp.zeros((obs_dim,)),
        terminated=jnp.zeros((), jnp.bool_),
    )
    buf = ReplayBuffer.create(capacity, example)
    rows = jax.tree.map(lambda x: jnp.ones((16, *x.shape[1:]), x.dtype), buf.data)
    return buf, rows


def _full_size_copies(hlo: str, capacity: int) -> list[str]:
    """HLO copy instructions whose result has a `capacity`-sized axis, i.e. a buffer copy."""
    pattern = re.compile(rf"= \w+\[(\d+,)*{capacity}[,\]]\S* copy\(")
    return [line.strip() for line in hlo.splitlines() if pattern.search(line)]


@pytest.mark.parametrize("stacked", [False, True])
def test_donated_add_is_in_place(stacked):
    capacity = 10_000
    buf, rows = _big_buffer(capacity)
    add = lambda b, r: b.add(r)  # noqa: E731
    if stacked:
        buf = buf.replicate(3)
        rows = jax.tree.map(lambda x: jnp.stack([x] * 3), rows)
        add = jax.vmap(add)
    nbytes = buf.nbytes()
    assert nbytes > 5_000_000

    donated = jax.jit(add, donate_argnums=0).lower(buf, rows).compile()
    copying = jax.jit(add).lower(buf, rows).compile()

    mem = donated.memory_analysis()
    if mem is None:
        pytest.skip("backend reports no memory analysis")
    # The output is the input buffer itself; scratch space is only the size of the new rows.
    assert mem.alias_size_in_bytes == nbytes
    assert mem.temp_size_in_bytes < nbytes / 100
    assert mem.output_size_in_bytes - mem.alias_size_in_bytes < nbytes / 100
    assert "input_output_alias" in donated.as_text()
    assert _full_size_copies(donated.as_text(), capacity) == []
    assert "scatter(" in donated.as_text()

    # Without donation the same program must copy every field first; this is what the
    # assertions above rule out, so they are not vacuous.
    mem_copy = copying.memory_analysis()
    assert mem_copy.alias_size_in_bytes == 0
    assert len(_full_size_copies(copying.as_text(), capacity)) == len(EXAMPLE)

    # Donation is honoured at run time on this backend and the result is still right.
    old_leaf = buf.data.obs
    new = donated(buf, rows)
    assert old_leaf.is_deleted()
    np.testing.assert_array_equal(np.asarray(new.size).reshape(-1), 16)
    np.testing.assert_array_equal(np.asarray(new.data.obs)[..., :16, :], 1.0)
    np.testing.assert_array_equal(np.asarray(new.data.obs)[..., 16:, :], 0.0)


def _stack(buffers):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *buffers)


def _unstack(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def test_jit_and_vmap_match_unbatched():
    capacity, chunk = 7, 3
    # Three buffers with different histories: different data, positions and sizes.
    singles = [
        fill(ReplayBuffer.create(capacity, EXAMPLE), total=t, chunk=2, start=1000 * k)
        for k, t in enumerate([2, 5, 9])
    ]
    stacked = _stack(singles)
    assert stacked.capacity == capacity
    np.testing.assert_array_equal(stacked.position, [2, 5, 2])
    np.testing.assert_array_equal(stacked.size, [2, 5, 7])

    vadd = jax.jit(jax.vmap(lambda b, r: b.add(r)))
    jadd = jax.jit(lambda b, r: b.add(r))
    vsample = jax.jit(jax.vmap(lambda b, k: b.sample(k, 16)))
    for step in range(4):
        rows = [make_rows(np.arange(chunk) + 1000 * k + 100 + step * chunk) for k in range(3)]
        stacked = vadd(stacked, _stack(rows))
        singles = [jadd(b, r) for b, r in zip(singles, rows)]
        for k in range(3):
            jax.tree.map(np.testing.assert_array_equal, _unstack(stacked, k), singles[k])

        keys = jax.random.split(jax.random.key(step), 3)
        batches = vsample(stacked, keys)
        for k in range(3):
            want = singles[k].sample(keys[k], 16)
            jax.tree.map(np.testing.assert_array_equal, _unstack(batches, k), want)
            ids = assert_consistent(_unstack(batches, k))
            assert np.all((ids >= 1000 * k) & (ids < 1000 * (k + 1)))


def test_replicate_and_vmapped_create_agree():
    base = ReplayBuffer.create(5, EXAMPLE)
    rep = base.replicate(3)
    via_vmap = jax.vmap(lambda _: ReplayBuffer.create(5, EXAMPLE))(jnp.arange(3))
    assert jax.tree.structure(rep) == jax.tree.structure(via_vmap)
    for a, b in zip(jax.tree.leaves(rep), jax.tree.leaves(via_vmap)):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    assert rep.data.obs.shape == (3, 5, OBS_DIM)
    assert rep.position.shape == (3,)


def test_counters_near_ring_end():
    capacity = 7
    buf = fill(ReplayBuffer.create(capacity, EXAMPLE), total=capacity, chunk=capacity)
    buf = buf.replace(position=jnp.int32(capacity - 1), size=jnp.int32(capacity))
    buf = buf.add(make_rows([100, 101, 102]))
    assert int(buf.position) == 2 and int(buf.size) == capacity
    ids = np.asarray(buf.data.reward).astype(int)
    assert ids[6] == 100 and ids[0] == 101 and ids[1] == 102

    # A full-capacity add from any position lands back on the same position.
    for pos in range(capacity):
        b = buf.replace(position=jnp.int32(pos)).add(make_rows(np.arange(capacity)))
        assert int(b.position) == pos and int(b.size) == capacity


def test_many_adds_keep_counters_in_range():
    capacity, n, steps = 7, 5, 100_000

    def body(i, carry):
        buf, ok = carry
        buf = buf.add(make_rows(i * n + jnp.arange(n)))
        ok &= (buf.position >= 0) & (buf.position < capacity)
        ok &= buf.size == jnp.minimum((i + 1) * n, capacity)
        return buf, ok

    @jax.jit
    def run(buf):
        return jax.lax.fori_loop(0, steps, body, (buf, jnp.bool_(True)))

    buf, ok = run(ReplayBuffer.create(capacity, EXAMPLE))
    total = n * steps
    assert bool(ok)
    assert int(buf.position) == total % capacity and int(buf.size) == capacity
    ids = assert_consistent(buf.data).astype(int)
    assert sorted(ids) == list(range(total - capacity, total))


def test_counter_arithmetic_does_not_overflow_at_int32_capacity():
    # A buffer this large cannot be allocated here, so exercise the counter update directly
    # at the largest capacity the buffer accepts, where a naive `position + n` would wrap.
    cap = MAX_CAPACITY
    for pos, n in [(cap - 1, 1), (cap - 1, 5), (cap - 3, cap), (0, cap), (cap - 10, 4)]:
        got = int(_wrapping_add(jnp.int32(pos), jnp.int32(n), cap))
        assert got == (pos + n) % cap
        assert 0 <= got < cap


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(capacity=0), r"capacity must be >= 1, got 0"),
        (dict(capacity=-5), r"capacity must be >= 1, got -5"),
        (dict(capacity=10, batch_size=11), r"capacity \(10\) is smaller than batch_size \(11\)"),
        (dict(capacity=10, num_envs=16), r"capacity \(10\) is smaller than num_envs \(16\)"),
        (dict(capacity=2**31), r"exceeds the int32 limit"),
    ],
)
def test_create_rejects_bad_capacity(kwargs, match):
    with pytest.raises(ValueError, match=match) as info:
        ReplayBuffer.create(example=EXAMPLE, **kwargs)
    assert "\n" not in str(info.value)


def test_create_accepts_equal_bounds():
    buf = ReplayBuffer.create(8, EXAMPLE, batch_size=8, num_envs=8)
    assert buf.capacity == 8


def test_add_rejects_bad_rows():
    buf = ReplayBuffer.create(4, EXAMPLE)
    with pytest.raises(ValueError, match="1..4 rows"):
        buf.add(make_rows(np.arange(5)))
    bad = make_rows(np.arange(2))._replace(obs=jnp.zeros((2, OBS_DIM + 1)))
    with pytest.raises(ValueError, match="row shape"):
        buf.add(bad)


def test_dtypes_and_nbytes():
    example = Transition(
        obs=jnp.zeros((3, 4), jnp.uint8),
        action=jnp.zeros((2,), jnp.float32),
        reward=jnp.zeros((), jnp.float32),
        next_obs=jax.ShapeDtypeStruct((3, 4), jnp.uint8),
        terminated=jax.ShapeDtypeStruct((), jnp.bool_),
    )
    capacity = 9
    buf = ReplayBuffer.create(capacity, example)
    for stored, ex in zip(buf.data, example):
        assert stored.shape == (capacity, *ex.shape) and stored.dtype == ex.dtype

    rows = Transition(
        obs=jnp.full((4, 3, 4), 200, jnp.uint8),
        action=jnp.ones((4, 2), jnp.float32),
        reward=jnp.arange(4, dtype=jnp.float32),
        next_obs=jnp.full((4, 3, 4), 255, jnp.uint8),
        terminated=jnp.array([True, False, True, False]),
    )
    buf = jax.jit(lambda b, r: b.add(r))(buf, rows)
    batch = buf.sample(jax.random.key(0), 5)
    for tree in (buf.data, batch):
        for got, ex in zip(tree, example):
            assert got.dtype == ex.dtype
    assert int(np.asarray(buf.data.next_obs).max()) == 255

    leaf_bytes = sum(x.nbytes for x in jax.tree.leaves(buf))
    assert buf.nbytes() == leaf_bytes
    assert estimate_nbytes(capacity, example) == buf.nbytes()
    specs = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), example)
    assert estimate_nbytes(capacity, specs) == buf.nbytes()
    assert buf.replicate(3).nbytes() == 3 * buf.nbytes()

    # Sizing a buffer far beyond host memory must be instant arithmetic, not an allocation.
    per_row = 12 + 8 + 4 + 12 + 1
    assert estimate_nbytes(10**10, example) == 10**10 * per_row + 8
