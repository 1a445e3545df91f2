"""Replay buffer in device memory: a ring written at index modulo capacity, sampled uniformly."""

from __future__ import annotations

import flax.struct
import jax
import jax.numpy as jnp


@flax.struct.dataclass
class Transition:
    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array  # the pre-reset observation, so time-limit truncations bootstrap from it
    terminated: jax.Array  # 1.0 only for a real terminal state (no bootstrap)
    valid: jax.Array  # 0.0 for transitions that came out of a non-finite physics state


@flax.struct.dataclass
class Buffer:
    data: Transition  # each leaf [capacity, ...]
    insert_index: jax.Array  # int32, next row to write
    size: jax.Array  # int32, rows holding data


def init(capacity: int, example: Transition) -> Buffer:
    data = jax.tree_util.tree_map(lambda x: jnp.zeros((capacity,) + x.shape, x.dtype), example)
    return Buffer(data=data, insert_index=jnp.int32(0), size=jnp.int32(0))


def capacity(buffer: Buffer) -> int:
    return jax.tree_util.tree_leaves(buffer.data)[0].shape[0]


def insert(buffer: Buffer, batch: Transition) -> Buffer:
    """Write a batch of rows at insert_index, wrapping around; the oldest rows are overwritten."""
    cap = capacity(buffer)
    n = jax.tree_util.tree_leaves(batch)[0].shape[0]
    if n > cap:
        raise ValueError(f"cannot insert {n} rows into a buffer of capacity {cap}")
    rows = (buffer.insert_index + jnp.arange(n, dtype=jnp.int32)) % cap
    data = jax.tree_util.tree_map(lambda d, b: d.at[rows].set(b), buffer.data, batch)
    return Buffer(
        data=data,
        insert_index=(buffer.insert_index + n) % cap,
        size=jnp.minimum(buffer.size + n, cap),
    )


def sample(buffer: Buffer, key: jax.Array, batch_shape: int | tuple[int, ...]) -> Transition:
    """Uniform sample with replacement from the rows written so far; leaves [*batch_shape, ...]."""
    shape = (batch_shape,) if isinstance(batch_shape, int) else tuple(batch_shape)
    rows = jax.random.randint(key, shape, 0, jnp.maximum(buffer.size, 1))
    return jax.tree_util.tree_map(lambda d: d[rows], buffer.data)
