"""MJX's Newton solver as a loop of fixed length, for the env option solver_loop="fixed".

`mjx.solve` iterates with `jax.lax.while_loop` until converged or `opt.iterations` is reached.
Under vmap a while loop runs until every env's condition is false, and each env keeps only the
iterations its own condition allowed. A scan of `opt.iterations` trips that applies the body
where the condition holds computes the same per-env result, because the condition already caps
the count at `opt.iterations`. What changes is the program: a loop of known length, which XLA
can unroll into one CUDA graph, instead of a data-dependent loop whose carried buffers are
copied at every trip. With 128 walker2d envs the while loop ran all 4 trips in 795 of 800
solves (random actions, CPU, experiments/newton_trips.py), so the fixed loop does almost no
work that the while loop would have skipped.

The loop is swapped in while the env's step is traced, through the name `jax` in MJX's solver
module only: nothing else sees it, and an MJX whose solve no longer calls `jax.lax.while_loop`
makes `fixed_newton_loop` raise rather than silently change nothing. `trips` must be at least
`opt.iterations`, or iterations are lost: the env passes its own `solver_iterations`, which is
what it wrote into `opt.iterations`. The swap is a module global, so trace from one thread.
Trips past an env's convergence still run the body (its results are discarded), so
`jax_debug_nans` can flag a NaN there that the while loop would never have computed.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
from mujoco.mjx._src import solver as mjx_solver


class _Lax:
    def __init__(self, while_loop):
        self.while_loop = while_loop

    def __getattr__(self, name):
        return getattr(jax.lax, name)


class _Jax:
    def __init__(self, lax: _Lax):
        self.lax = lax

    def __getattr__(self, name):
        return getattr(jax, name)


@contextlib.contextmanager
def solver_while_loop(replacement):
    """Within the block, MJX's solver module calls `replacement(cond, body, init)` where it calls
    `jax.lax.while_loop`; every other name it reaches through `jax` is jax's own."""
    real = mjx_solver.jax
    mjx_solver.jax = _Jax(_Lax(replacement))
    try:
        yield
    finally:
        mjx_solver.jax = real


@contextlib.contextmanager
def fixed_newton_loop(trips: int):
    """Within the block, tracing mjx.step runs the Newton solve as `trips` guarded iterations."""
    if int(trips) < 1:
        raise ValueError(f"trips must be at least 1, got {trips}")
    calls: list = []

    def guarded_scan(cond, body, init):
        calls.append(1)

        def trip(carry, _):
            keep = cond(carry)
            stepped = body(carry)
            return jax.tree_util.tree_map(lambda new, old: jnp.where(keep, new, old), stepped, carry), None

        return jax.lax.scan(trip, init, None, length=int(trips))[0]

    with solver_while_loop(guarded_scan):
        yield
    if not calls:
        raise RuntimeError("mjx's solver traced no jax.lax.while_loop: solver_loop='fixed' has nothing to replace "
                           "(with opt.iterations == 1 MJX runs no loop; use solver_loop='while')")
