"""Orbax checkpoints of the full training state (params, optimisers, replay, RNG, counters)."""

from __future__ import annotations

import os
import signal

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp


def _placeholders(tree):
    """Zero-size leaves (e.g. MJX's `act` for models without activation states), which orbax
    refuses to save, become one-element placeholders; restore() gives back the real shapes."""
    return jax.tree_util.tree_map(lambda x: np.zeros((1,), x.dtype) if np.prod(x.shape) == 0 else x, tree)


class Checkpointer:
    def __init__(self, directory: str, max_to_keep: int = 3):
        self.directory = os.path.abspath(directory)
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True)
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def latest_step(self) -> int | None:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._manager.all_steps())

    def save(self, step: int, state) -> None:
        # Orbax copies device arrays to host before returning, then writes in the background
        # into a temporary directory that it renames only once complete.
        self._manager.save(step, args=ocp.args.StandardSave(_placeholders(state)))
        if os.environ.get("QDRL_FAULT_KILL_IN_SAVE") == str(step):
            # Fault injection for the crash-safety tests: die while the write is in flight.
            os.kill(os.getpid(), signal.SIGKILL)

    def restore(self, step: int, like):
        """Restore into the structure of `like` (arrays or ShapeDtypeStructs)."""
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, _placeholders(like))
        stored = self._manager.restore(step, args=ocp.args.StandardRestore(abstract))
        return jax.tree_util.tree_map(
            lambda x, target: jnp.zeros(target.shape, target.dtype) if np.prod(target.shape) == 0 else x, stored, like)

    def wait(self) -> None:
        self._manager.wait_until_finished()

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()
