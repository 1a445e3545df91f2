"""How the training programs run on a GPU: as CUDA graphs whose independent kernels overlap.

XLA:GPU records a program's kernels into CUDA graphs ("command buffers"). With its defaults
each command waits for the one before it, and while loops stay on the host, cutting the graph
at every loop. A training step is thousands of tiny kernels (32 SAC updates, then the env step),
so launch latency, not arithmetic, sets its time, while much of the work is independent: the
twin critics, the target and the actor pass within an update, and parts of the physics.
CONCURRENT scheduling builds each graph from the kernels' buffer dependencies instead, WHILE and
CONDITIONAL keep loops inside the graph, and loops of known length are unrolled into it. Off a
GPU the options would do nothing, so none are passed. Scheduling reorders GPU work; it does not
change what is computed.

A loop stays on the host when its body holds a call XLA cannot record, such as MJX's Newton
while loop around cuSOLVER's Cholesky. Walker2d's default step has neither
(qdrl_jax/mjx_patches.py), so the whole env step records. Then the loops over env steps (the
prefill, a chunk's steps, a run's chunks, an evaluation's episode) would be unrolled into graphs of
64 or more env steps and their updates, hundreds of thousands of nodes, while a loop of unknown
length recorded inside an unrolled one is refused by XLA. `scan` with `hide_length` runs those
loops as while loops whose length XLA cannot see, so that each records once, as a loop on the
device. The same holds for the updates' loop under `--shots`, whose binomial draws are loops of
unknown length (sac.py).

The evaluation (1,000 trips of one env step of a few envs and one policy pass) records whole in
the same way where its policy is an MLP, and then runs at the env step's own speed. A circuit's
policy recorded in such a loop ran several times slower than the same loop under XLA's defaults,
driven from the host a trip at a time, so a quantum evaluation compiles that way (make_train's
``evaluation_options`` and ``eval_loop``; BENCHMARKS.md, "The evaluation's compile").
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# XLA's default command types plus loops and conditionals: the value replaces the default list
# (tests/test_cuda_graphs.py checks it against this jaxlib's defaults).
COMMAND_TYPES = "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,DYNAMIC_SLICE_FUSION,WHILE,CONDITIONAL"

CONCURRENT_GRAPHS = {
    "xla_gpu_command_buffer_scheduling_mode": "CONCURRENT",
    "xla_gpu_enable_command_buffer": COMMAND_TYPES,
    "xla_gpu_command_buffer_unroll_loops": True,
}


def compiler_options(backend: str | None = None) -> dict:
    """The jax.jit compiler options of the training programs (init, chunks, sweep segments):
    concurrent graphs on a GPU, none elsewhere."""
    return dict(CONCURRENT_GRAPHS) if (backend or jax.default_backend()) == "gpu" else {}


def scan(body, init, length: int, hide_length: bool, xs=None):
    """``jax.lax.scan(body, init, xs, length)``; with ``hide_length`` the same trips as a while
    loop whose bound passes an optimization barrier, so XLA finds no trip count to unroll by.
    Rows of ``xs`` are read and rows of the outputs written by selecting on the trip's index, not
    by dynamic slices: XLA records a slice whose offset moves with the trip only into a loop it
    unrolls."""
    if not hide_length:
        return jax.lax.scan(body, init, xs, length=length)
    for a in jax.tree_util.tree_leaves(xs):
        if a.shape[:1] != (length,):
            raise ValueError(f"scan: xs rows {a.shape[:1]} do not match length {length}")
    rows = jnp.arange(length)

    def hit(i, ndim):
        return (rows == i).reshape((length,) + (1,) * ndim)

    def at(i, a):  # the row's exact bits: every other row selects to zero before the sum
        if a.dtype == jnp.bool_:
            return jnp.any(hit(i, a.ndim - 1) & a, axis=0)
        if jnp.issubdtype(a.dtype, jnp.complexfloating):
            raise TypeError("scan with hide_length reads no complex xs")
        bits = a if jnp.issubdtype(a.dtype, jnp.integer) else jax.lax.bitcast_convert_type(
            a, jnp.dtype(f"uint{8 * a.dtype.itemsize}"))
        row = jnp.sum(jnp.where(hit(i, a.ndim - 1), bits, jnp.zeros((), bits.dtype)), axis=0, dtype=bits.dtype)
        return row if bits is a else jax.lax.bitcast_convert_type(row, a.dtype)

    def put(i, a, v):
        return jnp.where(hit(i, jnp.ndim(v)), jnp.asarray(v, a.dtype)[None], a)

    x_at = lambda i: None if xs is None else jax.tree_util.tree_map(lambda a: at(i, a), xs)  # noqa: E731
    x_shape = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(a.shape[1:], a.dtype), xs)
    y_shapes = jax.eval_shape(lambda c, x: body(c, x)[1], init, x_shape)
    ys = jax.tree_util.tree_map(lambda s: jnp.zeros((length, *s.shape), s.dtype), y_shapes)

    def trip(loop):
        i, bound, carry, ys = loop
        carry, y = body(carry, x_at(i))
        return i + 1, bound, carry, jax.tree_util.tree_map(lambda a, v: put(i, a, v), ys, y)

    bound = jax.lax.optimization_barrier(jnp.int32(length))
    _, _, carry, ys = jax.lax.while_loop(lambda loop: loop[0] < loop[1], trip, (jnp.int32(0), bound, init, ys))
    return carry, ys
