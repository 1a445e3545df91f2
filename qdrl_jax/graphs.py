"""How the training programs run on a GPU: as CUDA graphs whose independent kernels overlap.

XLA:GPU records a program's kernels into CUDA graphs ("command buffers"). With its defaults
each command waits for the one before it (scheduling mode LHS), and while loops stay on the
host, cutting the graph at every loop. A training step at brax's notebook config is thousands
of tiny kernels (81 per SAC update, 32 updates, then the env step), so launch latency, not
arithmetic, sets its time, while much of the work is independent: the twin critics, the target
and the actor pass within an update, and parts of the physics. CONCURRENT mode builds each
graph from the kernels' buffer dependencies instead, WHILE and CONDITIONAL keep loops inside the
graph, and loops of known length are unrolled into it. On an H100 this made the walker2d step
1.35x faster for the MLP actor and 1.36x for the quantum one (BENCHMARKS.md, "Concurrent CUDA
graphs"). Off a GPU the options would do nothing, so none are passed.

Scheduling reorders GPU work; it is not meant to change what is computed. That cannot be
checked bit for bit on a GPU: there a chunk of training steps rerun from the same state differs
already under XLA's defaults. The evidence is learning: 1M steps under these options reached
the returns of earlier runs (BENCHMARKS.md).
"""

from __future__ import annotations

import jax

# XLA's default command types plus loops and conditionals: the value replaces the default list
# (tests/test_graphs.py checks it against this jaxlib's defaults).
COMMAND_TYPES = "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,DYNAMIC_SLICE_FUSION,WHILE,CONDITIONAL"

CONCURRENT_GRAPHS = {
    "xla_gpu_command_buffer_scheduling_mode": "CONCURRENT",
    "xla_gpu_enable_command_buffer": COMMAND_TYPES,
    "xla_gpu_command_buffer_unroll_loops": True,
}


def compiler_options(enabled: bool, backend: str | None = None) -> dict:
    """The jax.jit compiler options for the training programs: concurrent graphs on a GPU."""
    if enabled and (backend or jax.default_backend()) == "gpu":
        return dict(CONCURRENT_GRAPHS)
    return {}
