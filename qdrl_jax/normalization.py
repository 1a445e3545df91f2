"""Running observation statistics (parallel Welford merge), updated inside the compiled step."""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp

CLIP = 10.0  # normalised observations beyond 10 sigma are outliers, not information


@flax.struct.dataclass
class RunningStats:
    count: jax.Array
    mean: jax.Array
    m2: jax.Array  # sum of squared deviations from the mean


def init(dim: int) -> RunningStats:
    return RunningStats(count=jnp.float32(0.0), mean=jnp.zeros(dim), m2=jnp.zeros(dim))


def update(stats: RunningStats, x: jax.Array, weight: jax.Array) -> RunningStats:
    """Merge a weighted batch x [N, dim]; rows of weight 0 (invalid transitions) are ignored."""
    n = jnp.sum(weight)
    batch_mean = jnp.sum(weight[:, None] * x, 0) / jnp.maximum(n, 1.0)
    batch_m2 = jnp.sum(weight[:, None] * (x - batch_mean) ** 2, 0)
    total = stats.count + n
    delta = batch_mean - stats.mean
    frac = n / jnp.maximum(total, 1.0)
    return RunningStats(
        count=total,
        mean=stats.mean + delta * frac,
        m2=stats.m2 + batch_m2 + delta**2 * stats.count * frac,
    )


def normalize(stats: RunningStats, x: jax.Array) -> jax.Array:
    var = stats.m2 / jnp.maximum(stats.count, 1.0)
    z = (x - stats.mean) / jnp.sqrt(var + 1e-6)
    return jnp.clip(z, -CLIP, CLIP)
