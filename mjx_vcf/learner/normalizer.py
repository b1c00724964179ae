"""Running mean/std normalisation of observations and goals (as every Fetch HER implementation does).

Statistics are merged with Chan et al.'s parallel update (exact for any batch size, no float32
catastrophic cancellation of the naive sum-of-squares form).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct
from jax.typing import ArrayLike


@struct.dataclass
class RunningStats:
    count: jax.Array  # () float32
    mean: jax.Array  # [d]
    m2: jax.Array  # [d] sum of squared deviations

    @property
    def std(self) -> jax.Array:
        return jnp.sqrt(self.m2 / jnp.maximum(self.count, 1.0))


def init(size: int) -> RunningStats:
    return RunningStats(jnp.float32(0.0), jnp.zeros((size,), jnp.float32), jnp.zeros((size,), jnp.float32))


def update(stats: RunningStats, x: jax.Array) -> RunningStats:
    """Merge a batch ``x [..., d]`` into the statistics."""
    x = x.reshape(-1, stats.mean.shape[0]).astype(jnp.float32)
    n = jnp.float32(x.shape[0])
    batch_mean = jnp.mean(x, axis=0)
    batch_m2 = jnp.sum(jnp.square(x - batch_mean), axis=0)
    total = stats.count + n
    delta = batch_mean - stats.mean
    mean = stats.mean + delta * (n / total)
    m2 = stats.m2 + batch_m2 + jnp.square(delta) * stats.count * n / total
    return RunningStats(total, mean, m2)


def normalize(stats: RunningStats, x: jax.Array, clip: ArrayLike, min_std: float = 1e-2) -> jax.Array:
    """(x - mean) / max(std, min_std), clipped to [-clip, clip]; identity before any data."""
    std = jnp.maximum(stats.std, min_std)
    z = (x - stats.mean) / std
    z = jnp.where(stats.count > 0, z, x)
    return jnp.clip(z, -clip, clip)
