"""Spread independent work over GPUs with jax.sharding: one program, no pmap.

Sweep members are independent, so sharding their leading (member) axis over a 1-D mesh lets
XLA's SPMD partitioner run each device's members locally with no communication. The envs of
one run can be sharded the same way along the env axis; the learner then stays replicated
and XLA inserts the gathers that the replay insert needs.

Several hosts: call ``initialize_distributed()`` (``jax.distributed.initialize``) first in every
process, with the coordinator's address, the process count and each process's id given as
arguments or through JAX's environment variables (JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES,
JAX_PROCESS_ID); ``jax.devices()`` then lists every host's devices and the same mesh code spans
them. Only initialisation is tested here (two processes on one machine): a multi-host sweep
also needs its host-side logging restricted to process 0, which is not built.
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


def shard_leading(tree, mesh: Mesh):
    """Place every leaf split along its leading axis over the mesh (scalars replicated)."""
    axis = mesh.axis_names[0]

    def put(x):
        spec = P(axis) if getattr(x, "ndim", 0) > 0 else P()
        return jax.device_put(x, NamedSharding(mesh, spec))

    return jax.tree_util.tree_map(put, tree)


def replicate(tree, mesh: Mesh):
    return jax.tree_util.tree_map(lambda x: jax.device_put(x, NamedSharding(mesh, P())), tree)


def shard_envs(state, mesh: Mesh):
    """A TrainState with its env states split along the env axis and everything else replicated."""
    return replicate(state, mesh).replace(env_state=shard_leading(state.env_state, mesh))


def initialize_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                           process_id: int | None = None) -> None:
    jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes,
                               process_id=process_id)
