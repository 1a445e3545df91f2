"""MJX's Newton solver as a loop of fixed length, or inlined: env options solver_loop="fixed", "unrolled".

`mjx.solve` iterates with `jax.lax.while_loop` until converged or `opt.iterations` is reached.
Under vmap a while loop runs until every env's condition is false, and each env keeps only the
iterations its own condition allowed. A scan of `opt.iterations` trips that applies the body
where the condition holds computes the same per-env result, because the condition already caps
the count at `opt.iterations`. What changes is the program: a loop of known length, which XLA
can unroll into one CUDA graph, instead of a data-dependent loop. With 128 walker2d envs the
while loop ran all 4 trips in 795 of 800 solves (random actions, CPU, experiments/newton_trips.py),
so the fixed loop does almost no work that the while loop would have skipped.

Unrolled, the trips and each trip's line search (a scan of `opt.ls_iterations` steps) are
inlined: no solver loop is left whose carried buffers XLA copies from trip to trip. In the H200
env step those copies were 6 per line-search trip and 2 per Newton trip, about 416 of the step's
~499 copy kernels (`python experiments/hlo_kernels.py` on the saved HLO; BENCHMARKS.md, "A kernel
trace of the step").

The loop is swapped in while the env's step is traced, through the name `jax` in MJX's solver
module only (`mjx_swap.py`): nothing else sees it, and an MJX whose solve no longer calls
`jax.lax.while_loop` makes `fixed_newton_loop` raise rather than silently change nothing.
`trips` must be at least `opt.iterations`, or iterations are lost: the env passes its own
`solver_iterations`, which is what it wrote into `opt.iterations`. The swap is a module global,
so trace from one thread.
Trips past an env's convergence still run the body (its results are discarded), so
`jax_debug_nans` can flag a NaN there that the while loop would never have computed.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
from mujoco.mjx._src import solver as mjx_solver

from qdrl_jax import mjx_swap


@contextlib.contextmanager
def solver_while_loop(replacement, **lax_replacements):
    """Within the block, MJX's solver module calls `replacement(cond, body, init)` where it calls
    `jax.lax.while_loop` (and each `jax.lax` name in `lax_replacements` in place of jax's); every
    other name it reaches through `jax` is jax's own."""
    with mjx_swap.swapped((mjx_solver,), "lax", while_loop=replacement, **lax_replacements):
        yield


@contextlib.contextmanager
def fixed_newton_loop(trips: int, unroll: bool = False):
    """Within the block, tracing mjx.step runs the Newton solve as `trips` guarded iterations.

    unroll=True also inlines every trip, of the Newton loop and of the line search inside it
    (MJX's `_while_loop_scan`, the solver module's only `jax.lax.scan`): the solver becomes
    straight-line code. Its results then equal the loops' to f32 rounding, not bit for bit
    (presumably XLA fuses the inlined trips differently). With trips == 1 MJX runs no Newton
    loop, and only the line search is inlined. The block raises if MJX traced no loop that it
    was asked to replace: no while loop with trips > 1, no scan with unroll."""
    if int(trips) < 1:
        raise ValueError(f"trips must be at least 1, got {trips}")
    while_calls: list = []
    scan_calls: list = []

    def guarded_scan(cond, body, init):
        while_calls.append(1)

        def trip(carry, _):
            keep = cond(carry)
            stepped = body(carry)
            return jax.tree_util.tree_map(lambda new, old: jnp.where(keep, new, old), stepped, carry), None

        return jax.lax.scan(trip, init, None, length=int(trips), unroll=bool(unroll))[0]

    def unrolled_scan(*args, **kwargs):
        scan_calls.append(1)
        return jax.lax.scan(*args, **kwargs, unroll=True)

    with solver_while_loop(guarded_scan, **({"scan": unrolled_scan} if unroll else {})):
        yield
    if int(trips) > 1 and not while_calls:
        raise RuntimeError("mjx's solver traced no jax.lax.while_loop: solver_loop='fixed' or 'unrolled' has nothing "
                           "to replace (with opt.iterations == 1 MJX runs no loop; use solver_loop='while')")
    if unroll and not scan_calls:
        raise RuntimeError("mjx's solver traced no jax.lax.scan: solver_loop='unrolled' found no line search to inline")
