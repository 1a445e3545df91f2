"""How walker2d's default env step changes MJX while it is traced: a Newton loop of fixed length
and the dense factorisations written out, so that the whole step records into a CUDA graph.

MJX modules reach jax through their own module global `jax` (`jax.lax.while_loop`,
`jax.scipy.linalg.cho_factor`, ...). `swapped` replaces that one name, for the duration of a
block, by a view of jax in which a few attributes are ours: it changes what MJX traces inside the
block and nothing outside it (no other module, no program traced before or after). Views stack,
so blocks nest. The swap is a module global: trace from one thread.

Fixed Newton loop. `mjx.solve` iterates with `jax.lax.while_loop` until converged or
`opt.iterations` is reached. Under vmap a while loop runs until every env's condition is false,
and each env keeps only the iterations its own condition allowed. A scan of `opt.iterations`
trips that applies the body where the condition holds computes the same per-env result, because
the condition already caps the count at `opt.iterations`; the program becomes a loop of known
length, which XLA records into a graph, instead of a data-dependent loop that reads its
predicate back to the host at every trip. Trips past an env's convergence still run the body
(its results are discarded), so `jax_debug_nans` can flag a NaN there that the while loop would
never have computed.

Inline Cholesky. `jax.scipy.linalg.cho_factor` and `cho_solve` lower to a cuSOLVER `potrf` and
triangular solves, library calls a graph cannot hold. Written entry by entry, each env's
factorisation is a few hundred scalar multiply-adds that XLA fuses into elementwise kernels over
the envs. XLA will not duplicate a division or square root into each consumer, so the only such
op, each pivot's reciprocal square root, is computed from the float's bits and refined by Newton
steps (multiplies and adds). The work grows as n³, so only matrices of up to `MAX_INLINE_SIZE`
rows are inlined. Results equal jax's to f32 rounding (another order of operations); a pivot
that is not positive gives NaN, as jax's does.
"""

from __future__ import annotations

import contextlib
import io
import re
import sys
from types import ModuleType

import jax
import jax.numpy as jnp
from jax import lax


def _import_mjx_quietly() -> None:
    """mujoco.mjx prints "Failed to import warp" (and mujoco_warp) on import where its optional
    Warp backend is not installed, a backend nothing here uses; anything else it prints passes."""
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        import mujoco.mjx  # noqa: F401
    for line in printed.getvalue().splitlines():
        if not re.fullmatch(r"Failed to import (mujoco_)?warp: No module named '(mujoco_)?warp'", line):
            print(line, file=sys.stdout)


_import_mjx_quietly()

from mujoco.mjx._src import forward as mjx_forward  # noqa: E402
from mujoco.mjx._src import smooth as mjx_smooth  # noqa: E402
from mujoco.mjx._src import solver as mjx_solver  # noqa: E402

MJX_MODULES = (mjx_solver, mjx_smooth, mjx_forward)  # those that factorise
MAX_INLINE_SIZE = 16  # walker2d's 9 rows; humanoid's 23 would be ~2,000 multiply-adds a factorisation


class _View:
    """`base` with some attributes replaced; every other attribute is base's own."""

    def __init__(self, base, replacements: dict):
        self._base = base
        self.__dict__.update(replacements)

    def __getattr__(self, name):
        return getattr(self._base, name)


def _view(base, path: tuple[str, ...], replacements: dict):
    if not path:
        return _View(base, replacements)
    return _View(base, {path[0]: _view(getattr(base, path[0]), path[1:], replacements)})


@contextlib.contextmanager
def swapped(modules: tuple[ModuleType, ...], path: str, **replacements):
    """Within the block, each module's `jax.<path>.<name>` is `replacements[name]`.

    `path` is dotted below jax ("lax", "scipy.linalg"); each module must use the name `jax`."""
    parts = tuple(path.split(".")) if path else ()
    saved = []
    try:
        for module in modules:
            saved.append((module, module.jax))
            module.jax = _view(module.jax, parts, replacements)
        yield
    finally:
        for module, real in reversed(saved):
            module.jax = real


# -- the Newton loop ------------------------------------------------------------------------------
@contextlib.contextmanager
def fixed_newton_loop(trips: int):
    """Within the block, tracing mjx.step runs the Newton solve as `trips` guarded iterations.

    `trips` must be at least `opt.iterations`, or iterations are lost (the env passes the
    `solver_iterations` it wrote there). Raises if MJX traced no while loop (with
    opt.iterations == 1 MJX runs none), rather than silently changing nothing."""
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

    with swapped((mjx_solver,), "lax", while_loop=guarded_scan):
        yield
    if not calls:
        raise RuntimeError("mjx's solver traced no jax.lax.while_loop: solver_loop='fixed' has nothing to replace "
                           "(with opt.iterations == 1 MJX runs no loop; use solver_loop='while')")


# -- the factorisations ---------------------------------------------------------------------------
def _rsqrt(x: jax.Array) -> jax.Array:
    """1/sqrt(x) from multiplies and adds, for f32 (other dtypes: lax.rsqrt); NaN where x <= 0.

    The bit-level guess (0x5F375A86, Lomont) is within 1.8e-3; each Newton step squares the
    relative error (times 1.5), so three reach f32 rounding."""
    if x.dtype != jnp.float32:
        return jnp.where(x > 0, lax.rsqrt(x), jnp.nan)
    guess = lax.bitcast_convert_type(jnp.int32(0x5F375A86) - (lax.bitcast_convert_type(x, jnp.int32) >> 1), x.dtype)
    for _ in range(3):
        guess = guess * (1.5 - 0.5 * x * guess * guess)
    return jnp.where(x > 0, guess, jnp.nan)


def _lower_entries(a: jax.Array, lower: bool) -> list[list]:
    """The Cholesky factor L (a = L Lᵀ) as scalars, read from a's lower (or upper) triangle only, as
    LAPACK reads it; entries above the diagonal are None."""
    n = a.shape[-1]
    entry = (lambda i, j: a[i, j]) if lower else (lambda i, j: a[j, i])
    factor: list[list] = [[None] * n for _ in range(n)]
    for j in range(n):
        pivot = entry(j, j) - sum(factor[j][k] * factor[j][k] for k in range(j))
        inverse = _rsqrt(pivot)
        factor[j][j] = pivot * inverse
        for i in range(j + 1, n):
            factor[i][j] = (entry(i, j) - sum(factor[i][k] * factor[j][k] for k in range(j))) * inverse
    return factor


def cho_factor(a: jax.Array, lower: bool = False, overwrite_a: bool = False, check_finite: bool = True):
    """jax.scipy.linalg.cho_factor for one square matrix: (c, lower), c triangular, zero elsewhere."""
    del overwrite_a, check_finite  # as jax ignores them
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"cho_factor inline takes one square matrix, got shape {a.shape}")
    factor = _lower_entries(a, bool(lower))
    zero = jnp.zeros((), a.dtype)
    n = a.shape[0]
    c = jnp.stack([jnp.stack([factor[i][j] if j <= i else zero for j in range(n)]) for i in range(n)])
    return (c if lower else c.T), lower


def cho_solve(c_and_lower, b: jax.Array, overwrite_b: bool = False, check_finite: bool = True) -> jax.Array:
    """jax.scipy.linalg.cho_solve: x with (L Lᵀ) x = b, for b of shape (n,) or (n, k)."""
    del overwrite_b, check_finite
    c, lower = c_and_lower
    n = c.shape[0]
    if c.ndim != 2 or c.shape[1] != n or b.shape[0] != n:
        raise ValueError(f"cho_solve inline takes an (n, n) factor and (n, ...) b, got {c.shape} and {b.shape}")
    low = (lambda i, j: c[i, j]) if lower else (lambda i, j: c[j, i])
    inverse = [_rsqrt(low(i, i) * low(i, i)) for i in range(n)]  # 1/L_ii, L_ii > 0
    y: list = []
    for i in range(n):  # L y = b
        y.append((b[i] - sum(low(i, k) * y[k] for k in range(i))) * inverse[i])
    x: list = [None] * n
    for i in reversed(range(n)):  # Lᵀ x = y
        x[i] = (y[i] - sum(low(k, i) * x[k] for k in range(i + 1, n))) * inverse[i]
    return jnp.stack(x)


@contextlib.contextmanager
def inline_cholesky(max_size: int = MAX_INLINE_SIZE):
    """Within the block, MJX's dense Cholesky factorisations and solves of at most `max_size`
    rows are `cho_factor` and `cho_solve` above; larger ones stay jax's. Raises if MJX traced no
    factorisation in the block (an MJX that no longer calls jax.scipy's would otherwise change
    nothing, silently)."""
    real_factor, real_solve = jax.scipy.linalg.cho_factor, jax.scipy.linalg.cho_solve
    inlined: list = []

    def factor(a, lower=False, **kwargs):
        if a.ndim == 2 and a.shape[0] <= max_size:
            inlined.append(a.shape[0])
            return cho_factor(a, lower, **kwargs)
        return real_factor(a, lower, **kwargs)

    def solve(c_and_lower, b, **kwargs):
        c = c_and_lower[0]
        if c.ndim == 2 and c.shape[0] <= max_size:
            return cho_solve(c_and_lower, b, **kwargs)
        return real_solve(c_and_lower, b, **kwargs)

    with swapped(MJX_MODULES, "scipy.linalg", cho_factor=factor, cho_solve=solve):
        yield
    if not inlined:
        raise RuntimeError(f"mjx traced no jax.scipy.linalg.cho_factor of at most {max_size} rows: "
                           "cholesky='inline' has nothing to replace")
