"""Running observation statistics for input normalization."""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

# The sample count is an exact int32 that stops growing here (a float32 count stalls at 2**24, an
# int32 overflows past 2**31): past it the statistics become a moving average over ~1e9 samples,
# already finer than a float32 mean resolves.
COUNT_CAP = 2**30


@flax.struct.dataclass
class RunningStats:
    """Running per-feature mean and (population) variance, merged batch by batch with Chan et al.'s
    parallel update, which avoids the cancellation of sum / sum-of-squares forms."""

    mean: jax.Array  # [size] float32
    var: jax.Array  # [size] float32, ddof=0; 1 before any data so normalize is the identity
    count: jax.Array  # int32 scalar, saturates at COUNT_CAP

    @classmethod
    def create(cls, size: int) -> RunningStats:
        return cls(mean=jnp.zeros((size,), jnp.float32), var=jnp.ones((size,), jnp.float32),
                   count=jnp.zeros((), jnp.int32))

    def update(self, batch: jax.Array) -> RunningStats:
        """Merge a batch `[..., size]`; all leading axes are treated as samples."""
        size = self.mean.shape[-1]
        batch = jnp.asarray(batch)
        if batch.ndim < 1 or batch.shape[-1] != size:
            raise ValueError(f"batch last axis must be {size}, got shape {batch.shape}")
        batch = batch.reshape(-1, size).astype(self.mean.dtype)
        n = batch.shape[0]
        if n == 0:
            return self
        if n > COUNT_CAP:
            raise ValueError(f"batch of {n} samples exceeds COUNT_CAP {COUNT_CAP}")

        batch_mean = jnp.mean(batch, axis=0)
        # Two-pass variance: centring first keeps precision when |mean| >> std.
        batch_var = jnp.mean(jnp.square(batch - batch_mean), axis=0)

        # Weights from the exact integer counts: one float32 rounding each, no product na*nb.
        na = self.count.astype(jnp.float32)
        nb = jnp.float32(n)
        total = na + nb
        wa = na / total
        wb = nb / total
        delta = batch_mean - self.mean
        mean = self.mean + delta * wb
        var = wa * self.var + wb * batch_var + jnp.square(delta) * (wa * wb)

        count = jnp.where(self.count >= COUNT_CAP - n, jnp.int32(COUNT_CAP), self.count + n)
        return self.replace(mean=mean, var=var, count=count)

    def normalize(self, x: jax.Array, clip: float | None = 10.0, eps: float = 1e-8) -> jax.Array:
        """`(x - mean) / sqrt(var + eps)`, clipped to `[-clip, clip]` unless `clip` is None."""
        y = (jnp.asarray(x, self.mean.dtype) - self.mean) * jax.lax.rsqrt(self.var + eps)
        if clip is not None:
            y = jnp.clip(y, -clip, clip)
        return y
