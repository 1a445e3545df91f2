"""How the training programs run on a GPU: as CUDA graphs whose independent kernels overlap.

XLA:GPU records a program's kernels into CUDA graphs ("command buffers"). With its defaults
each command waits for the one before it (scheduling mode LHS), and while loops stay on the
host, cutting the graph at every loop. A SAC step at brax's notebook config is ~2,600 tiny
kernels, so launch latency, not arithmetic, sets its time, and the twin critics, the target and
the actor pass, or the env step and the updates of a pipelined step, are independent work that
could run side by side. CONCURRENT mode builds each graph from the kernels' buffer dependencies
instead, WHILE/CONDITIONAL keep loops inside the graph, and loops of known length are unrolled
into it. BENCHMARKS.md ("Concurrent CUDA graphs") measures each part.

Scheduling changes the order of GPU work, never what is computed: the training step has no
cross-kernel reductions whose order the mode could change. Off a GPU these options do nothing,
so none are passed.
"""

from __future__ import annotations

import jax

# XLA's default command types (xla/debug_options_flags.cc), plus loops and conditionals.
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
