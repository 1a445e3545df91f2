"""Spread independent work over GPUs with jax.sharding: one program, no pmap.

Sweep members are independent, so sharding their leading (member) axis over a 1-D mesh lets
XLA's SPMD partitioner run each device's members locally with no communication.
"""

from __future__ import annotations

import numpy as np

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

AXIS = "members"


def usable_devices(count: int, devices=None) -> list:
    """The most devices (of ``devices``, default all) that divide ``count`` items evenly."""
    devices = list(jax.devices() if devices is None else devices)
    n = max(d for d in range(1, len(devices) + 1) if count % d == 0)
    return devices[:n]


def mesh_for(count: int, devices=None, axis: str = AXIS) -> Mesh:
    return Mesh(np.array(usable_devices(count, devices)), (axis,))


def _leading(x, mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(mesh.axis_names[0]) if getattr(x, "ndim", 0) > 0 else P())


def shard_leading(tree, mesh: Mesh):
    """Place every leaf split along its leading axis over the mesh (scalars replicated)."""
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, _leading(x, mesh)), tree)


def leading_shapes(tree, mesh: Mesh):
    """Shapes and dtypes of `tree` (arrays or ShapeDtypeStructs) placed as shard_leading places
    them: what a program compiled ahead of its inputs lowers on."""
    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=_leading(x, mesh),
                                                             weak_type=getattr(x, "weak_type", False)), tree)
