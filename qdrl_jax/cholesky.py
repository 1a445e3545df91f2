"""MJX's dense Cholesky factorisations as inlined scalar arithmetic: env option cholesky="inline".

Each walker2d substep factorises seven 9×9 matrices: the inertia (`smooth.factor_m`), the Euler
step's damped inertia, and the Newton Hessian at the solver's start and after each of its 4
trips; 28 factorisations per env step of 4 substeps. `jax.scipy.linalg.cho_factor` and `cho_solve`
lower each to a cuSOLVER `potrf` and two triangular solves, with pointer-setup kernels: 196
kernels and 0.378 ms per env step in the H200's trace (BENCHMARKS.md, "A kernel trace of the
step"), all on the solver's chain of dependent kernels. Here the factorisation and the solves
are written entry by entry, so each env's work is a few hundred multiply-adds on scalars: XLA
can fuse it with its neighbours into elementwise kernels over the envs, with no library call.
That pays only for small matrices (the work and the program both grow as n³): `inline_cholesky`
leaves matrices larger than `max_size` to jax's own.

Written with divisions and square roots, one factorisation and solve of 128 batched 9×9
matrices compiled to 76 CPU kernels in a chain 39 deep: XLA will not copy an "expensive" op
(division, square root) into each of its consumers, so nearly every entry became a kernel of its
own. Here the only such op, each pivot's reciprocal square root, is computed from the float's
bits and refined by Newton steps, which are multiplies and adds. On the CPU that gives 40 kernels
in a chain 7 deep, against jax's 7 kernels (two LAPACK calls) 6 deep
(`python experiments/cholesky_kernels.py`; the division form's numbers from the same count on
commit 20cde86's code). So on the CPU the chain is no shorter; what goes is the library calls,
which in the H200's trace took 13.5 µs per factorisation and solve (0.378 ms / 28). A GPU's
fusion differs and is to be measured.

The results equal jax's to f32 rounding, not bit for bit (another order of operations). A pivot
that is not positive (a matrix that is not positive definite) gives NaN, as jax's does.
"""

from __future__ import annotations

import contextlib

import jax
import jax.numpy as jnp
from jax import lax
from mujoco.mjx._src import forward as mjx_forward
from mujoco.mjx._src import smooth as mjx_smooth
from mujoco.mjx._src import solver as mjx_solver

from qdrl_jax import mjx_swap

MJX_MODULES = (mjx_solver, mjx_smooth, mjx_forward)
MAX_INLINE_SIZE = 16  # walker2d's 9 rows; humanoid's 23 would be ~2,000 multiply-adds a factorisation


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
    rows = [[factor[i][j] if j <= i else zero for j in range(n)] for i in range(n)]
    c = jnp.stack([jnp.stack(row) for row in rows])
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

    with mjx_swap.swapped(MJX_MODULES, "scipy.linalg", cho_factor=factor, cho_solve=solve):
        yield
    if not inlined:
        raise RuntimeError(f"mjx traced no jax.scipy.linalg.cho_factor of at most {max_size} rows: "
                           "cholesky='inline' has nothing to replace")
