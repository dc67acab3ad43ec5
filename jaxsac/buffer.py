"""Fixed-capacity ring replay buffer that lives on the device as a pytree; pure, jit/vmap-able
operations (stacked buffers share their static `capacity`)."""

from __future__ import annotations

import math
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from jaxsac.types import Transition

# Slots are addressed with int32, so the last slot index must fit in it.
MAX_CAPACITY = 2**31 - 1


def _leaf_spec(x: Any) -> jax.ShapeDtypeStruct:
    """Shape and canonical dtype of one example leaf, without touching device memory."""
    if not (hasattr(x, "shape") and hasattr(x, "dtype")):
        x = np.asarray(x)
    # Canonical: a float64 example under x64-off is sized as the float32 array `jnp.zeros` allocates.
    return jax.ShapeDtypeStruct(tuple(x.shape), jax.dtypes.canonicalize_dtype(x.dtype))


def _leaf_nbytes(shape: tuple[int, ...], dtype: Any) -> int:
    return math.prod(shape) * np.dtype(dtype).itemsize


def estimate_nbytes(capacity: int, example: Any) -> int:
    """`ReplayBuffer.create(capacity, example).nbytes()` (the two int32 counters included), unallocated."""
    specs = jax.tree.leaves(jax.tree.map(_leaf_spec, example))
    return int(sum(_leaf_nbytes((capacity, *s.shape), s.dtype) for s in specs)) + 2 * np.dtype(np.int32).itemsize


def _check_capacity(capacity: Any, batch_size: int | None, num_envs: int | None) -> int:
    if isinstance(capacity, bool) or not isinstance(capacity, (int, np.integer)):
        raise ValueError(f"replay buffer capacity must be an int, got {capacity!r}")
    capacity = int(capacity)
    if capacity < 1:
        raise ValueError(f"replay buffer capacity must be >= 1, got {capacity}")
    if capacity > MAX_CAPACITY:
        raise ValueError(f"replay buffer capacity {capacity} exceeds the int32 limit {MAX_CAPACITY}")
    if batch_size is not None and capacity < batch_size:
        raise ValueError(f"replay buffer capacity ({capacity}) is smaller than batch_size ({batch_size})")
    if num_envs is not None and capacity < num_envs:
        raise ValueError(f"replay buffer capacity ({capacity}) is smaller than num_envs ({num_envs}): "
                         "one step of transitions would not fit")
    return capacity


def _wrapping_add(a: jax.Array, b: jax.Array, capacity: int) -> jax.Array:
    """`(a + b) % capacity` for 0 <= a < capacity, 0 <= b <= capacity. Comparing against
    `capacity - b` instead of forming `a + b` never overflows int32, even near its limit."""
    room = capacity - b
    return jnp.where(a >= room, a - room, a + b)


@flax.struct.dataclass
class ReplayBuffer:
    """Ring buffer of transitions: every leaf of `data` has a leading [capacity] axis; `position`
    (int32, the next slot to write) stays in [0, capacity) and `size` (int32) saturates at it."""

    data: Transition
    position: jax.Array
    size: jax.Array
    capacity: int = flax.struct.field(pytree_node=False)

    @classmethod
    def create(cls, capacity: int, example: Transition, *, batch_size: int | None = None,
               num_envs: int | None = None) -> ReplayBuffer:
        """An empty (zero-filled) buffer shaped by one `example` transition (arrays or
        ShapeDtypeStructs); refuses a capacity below `batch_size` or one step of `num_envs`."""
        capacity = _check_capacity(capacity, batch_size, num_envs)
        specs = jax.tree.map(_leaf_spec, example)
        data = jax.tree.map(lambda s: jnp.zeros((capacity, *s.shape), s.dtype), specs)
        return cls(data=data, position=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32), capacity=capacity)

    def replicate(self, num: int) -> ReplayBuffer:
        """Stack `num` copies along a new leading axis, for use with `jax.vmap`."""
        return jax.tree.map(lambda x: jnp.broadcast_to(x, (num, *x.shape)).copy(), self)

    def add(self, rows: Transition) -> ReplayBuffer:
        """Write `n` rows (1 <= n <= capacity) at the ring position: a scatter per field, in place if donated."""
        if jax.tree.structure(rows) != jax.tree.structure(self.data):
            raise ValueError(f"rows structure {jax.tree.structure(rows)} does not match "
                             f"buffer structure {jax.tree.structure(self.data)}")
        row_leaves = jax.tree.leaves(rows)
        counts = {np.shape(r)[0] if np.ndim(r) else None for r in row_leaves}
        if len(counts) != 1 or None in counts:
            raise ValueError(f"all rows fields need the same leading axis, got sizes {counts}")
        (n,) = counts
        if not 1 <= n <= self.capacity:
            raise ValueError(f"can add 1..{self.capacity} rows at once, got {n}")
        for r, b in zip(row_leaves, jax.tree.leaves(self.data)):
            if tuple(np.shape(r)[1:]) != tuple(b.shape[1:]):
                raise ValueError(f"row shape {tuple(np.shape(r)[1:])} does not match stored shape {tuple(b.shape[1:])}")

        idx = _wrapping_add(self.position, jnp.arange(n, dtype=jnp.int32), self.capacity)
        # n <= capacity makes the slots distinct, which lets XLA skip conflict handling.
        data = jax.tree.map(lambda b, r: b.at[idx].set(jnp.asarray(r, b.dtype), unique_indices=True,
                                                       mode="promise_in_bounds"), self.data, rows)
        n32 = jnp.int32(n)
        position = _wrapping_add(self.position, n32, self.capacity)
        # Same overflow-free form as the position: never computes size + n past capacity.
        size = jnp.where(self.size >= self.capacity - n32, jnp.int32(self.capacity), self.size + n32)
        return self.replace(data=data, position=position, size=size)

    def sample(self, key: jax.Array, batch_size: int) -> Transition:
        """`batch_size` transitions drawn uniformly with replacement from slots [0, size). An empty
        buffer (which cannot raise under jit) returns the zero-filled slot 0."""
        return self._draw(key, (batch_size,))

    def sample_batches(self, key: jax.Array, num_batches: int, batch_size: int) -> Transition:
        """`num_batches` batches ([num_batches, batch_size] leaves) in one gather, as `sample` draws."""
        return self._draw(key, (num_batches, batch_size))

    def _draw(self, key: jax.Array, shape: tuple[int, ...]) -> Transition:
        idx = jax.random.randint(key, shape, 0, jnp.maximum(self.size, 1), jnp.int32)
        return jax.tree.map(lambda b: b.at[idx].get(mode="promise_in_bounds"), self.data)

    def nbytes(self) -> int:
        """Bytes held by the buffer: stored fields plus the two counters (all stacked copies)."""
        return int(sum(_leaf_nbytes(x.shape, x.dtype) for x in jax.tree.leaves(self)))
