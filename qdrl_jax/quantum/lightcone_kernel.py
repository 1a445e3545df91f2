"""The light cone of lightcone.py as one Pallas kernel per pass (forward, and backward).

Why: at SAC batch sizes the XLA light cone is bound by kernel launches, not arithmetic (its
forward+backward compiles to ~36 fusions for 256 x 17 cones of 32 amplitudes; BENCHMARKS.md).
Here each cone is one lane of a kernel that keeps its 2^(2L+1) amplitudes in registers: the
whole cone program (product state, CZ signs, fused 2x2 layers, Z readout) is straight-line
real arithmetic, unrolled at trace time from lightcone.cone_program. The backward kernel
recomputes the forward and runs the adjoint method on it (tests check it against jax.vjp of
the forward and against lightcone.expvals). What stays in XLA is the per-qubit gate
preparation (fused_layers) and the gather of each cone's 2x2s into a [K, lanes] table, with
their autodiff.

Same circuit, same maths as lightcone.expvals (tests compare them); CZ ring only, 2L+1 < n.
On a CPU backend the kernels run in Pallas' interpreter (for tests); on a GPU through Triton.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt

from . import lightcone
from .gates import fused_layers, real_and_complex_dtypes
from .lightcone import cone_program

LANES = 128  # default cones per kernel program (its block of the lane axis; one thread per lane)
# Fewer lanes per program give more programs, i.e. more of the GPU's SMs busy at small batches
# (B=256 at n=17 is 34 programs of 128): bench_circuit.py --kernel-lanes compares them.
LANE_CHOICES = (32, 64, 128)
# Each cone is unrolled into straight-line code that grows ~4x per layer (twice the amplitudes,
# twice the gates): L=2 (the paper's circuit) compiles in ~30 s on a CPU, L=3 exhausted 24 GB;
# through Triton on an H100 the L=2 backward had not compiled after a minute (BENCHMARKS.md).
# Deeper circuits: method="lightcone".
MAX_LAYERS = 2


def supports(n, L):
    """Whether the kernel handles an n-qubit, L-layer circuit (its limits, checked by expvals
    and by the CLI's config validation)."""
    return 1 <= L <= MAX_LAYERS and 2 * L + 1 < n


def _table_rows(L):
    """Static layout of one cone's inputs: v0 window (w qubits x 2 amplitudes) then one 2x2
    per gate of the cone program, each complex entry as (re, im) rows."""
    w = 2 * L + 1
    _, steps, _ = cone_program(L)
    gates = [(j, b) for j, gbits, _ in steps for b in gbits]
    return w, gates, 2 * (2 * w + 4 * len(gates))


def _negated(w, edges):
    """Which of the 2^w amplitudes the CZs on `edges` negate."""
    return [bool(s < 0) for s in lightcone._signs(w, edges).ravel()]


def _mul(a, b):
    return a[0] * b[0] - a[1] * b[1], a[0] * b[1] + a[1] * b[0]


def _cmul(a, b):  # conj(a) * b
    return a[0] * b[0] + a[1] * b[1], a[0] * b[1] - a[1] * b[0]


def _add(a, b):
    return a[0] + b[0], a[1] + b[1]


def _parse(rows, L):
    """rows[k] -> (load_v, [(bit, load_m)] per gate, in program order): load_v() gives v
    [w][2] complex, load_m() a gate's m [2][2] complex (m[out][in]). Loading at the point of
    use (and again in the backward pass) keeps a GPU lane's live values to the state, not the
    whole table."""
    w, gate_bits, _ = _table_rows(L)

    def cplx(k):
        return rows[k], rows[k + 1]

    def load_v():
        return [[cplx(4 * b + 2 * a) for a in range(2)] for b in range(w)]

    def loader(g):
        o = 4 * w + 8 * g
        return lambda: [[cplx(o + 4 * r + 2 * c) for c in range(2)] for r in range(2)]

    return load_v, [(b, loader(g)) for g, (_, b) in enumerate(gate_bits)]


class _RefRows:
    """A kernel's table ref, read a row (one value per lane) at a time."""

    def __init__(self, ref):
        self.ref = ref

    def __getitem__(self, k):
        return self.ref[k, :]


def _product_state(v):
    amps = [v[0][0], v[0][1]]
    for b in range(1, len(v)):  # index = old * 2 + bit: bit b is MSB-first, as in lightcone
        amps = [_mul(a, v[b][bit]) for a in amps for bit in (0, 1)]
    return amps


def _flip(amps, w, edges):
    return [(-a[0], -a[1]) if s else a for a, s in zip(amps, _negated(w, edges))]


def _gate(amps, w, b, m, adjoint=False):
    """m (or m^+) on bit b of the 2^w amplitudes."""
    stride = 1 << (w - 1 - b)
    new = list(amps)
    for i0 in range(2**w):
        if i0 & stride:
            continue
        a0, a1 = amps[i0], amps[i0 | stride]
        if adjoint:
            new[i0] = _add(_cmul(m[0][0], a0), _cmul(m[1][0], a1))
            new[i0 | stride] = _add(_cmul(m[0][1], a0), _cmul(m[1][1], a1))
        else:
            new[i0] = _add(_mul(m[0][0], a0), _mul(m[0][1], a1))
            new[i0 | stride] = _add(_mul(m[1][0], a0), _mul(m[1][1], a1))
    return new


def _schedule(L):
    """The cone program as a flat list of ("flip", edges) and ("gate", gate number, bit)."""
    init, steps, center = cone_program(L)
    ops, g = [("flip", init)], 0
    for _, gbits, edges in steps:
        for b in gbits:
            ops.append(("gate", g, b))
            g += 1
        if edges:
            ops.append(("flip", edges))
    return ops, center


def _forward(rows, L):
    """The final cone state (before readout) and what the backward pass needs."""
    w = 2 * L + 1
    load_v, gates = _parse(rows, L)
    ops, center = _schedule(L)
    amps = _product_state(load_v())
    for op in ops:
        amps = _flip(amps, w, op[1]) if op[0] == "flip" else _gate(amps, w, op[2], gates[op[1]][1]())
    return amps, load_v, gates, ops, center


def _cone_z(rows, L):
    """<Z_center> of one cone per lane, from its K input rows (each a [lanes] vector)."""
    amps, *_, center = _forward(rows, L)
    stride = 1 << (2 * L - center)  # bit `center` of the w = 2L+1, MSB first
    z = 0.0
    for i, a in enumerate(amps):
        p = a[0] * a[0] + a[1] * a[1]
        z = z - p if i & stride else z + p
    return z


def _product_state_grads(v, lam):
    """Complex gradients of the v[b][a] of a product state, given the state's: for bit b, lam
    contracted with conj(v) over every other bit, as a left (prefix) times a right (suffix)
    contraction -- ~4 * 2^w complex products instead of w * 2^w * (w-1)."""
    w = len(v)
    right = [None] * w  # right[b]: lam contracted over bits > b; indexed by bits 0..b, MSB first
    right[w - 1] = lam
    for b in range(w - 1, 0, -1):
        r = right[b]
        right[b - 1] = [_add(_cmul(v[b][0], r[2 * p]), _cmul(v[b][1], r[2 * p + 1])) for p in range(len(r) // 2)]
    out, left = [], None  # left: the product state of v[0..b-1]
    for b in range(w):
        for a in range(2):
            if left is None:
                total = right[b][a]
            else:
                total = _cmul(left[0], right[b][a])
                for p in range(1, len(left)):
                    total = _add(total, _cmul(left[p], right[b][2 * p + a]))
            out += list(total)
        left = list(v[0]) if left is None else [_mul(q, v[b][bit]) for q in left for bit in (0, 1)]
    return out


def _cone_grad(rows, ct, L, emit=None):
    """d(ct * <Z_center>)/d(rows) by the adjoint method, uncomputing the state through the
    (unitary) gates instead of storing it: for y = M a, dL/da = M^+ dL/dy and dL/dM[o][i] =
    sum over amplitude pairs of dL/dy_o conj(a_i), with complex gradients written dRe + i dIm.
    (jax.vjp of _cone_z gives the same and compiles about as slowly on a CPU, but keeps every
    intermediate state live where this keeps two, the state and its adjoint: the better fit for
    a GPU's registers.) Each gradient row goes to emit(k, row) as soon as it is known, so that
    a kernel stores it rather than holding it; without emit, the rows are returned in order."""
    if emit is None:
        out = {}
        _cone_grad(rows, ct, L, emit=out.__setitem__)
        return [out[k] for k in sorted(out)]
    w = 2 * L + 1
    amps, load_v, gates, ops, center = _forward(rows, L)
    stride = 1 << (w - 1 - center)
    lam = [((-2 * ct) * a[0], (-2 * ct) * a[1]) if i & stride else ((2 * ct) * a[0], (2 * ct) * a[1])
           for i, a in enumerate(amps)]
    for op in reversed(ops):
        if op[0] == "flip":
            amps, lam = _flip(amps, w, op[1]), _flip(lam, w, op[1])
            continue
        g, b = op[1], op[2]
        m = gates[g][1]()
        amps = _gate(amps, w, b, m, adjoint=True)  # the state before this gate
        st = 1 << (w - 1 - b)
        acc = [[(0.0, 0.0), (0.0, 0.0)], [(0.0, 0.0), (0.0, 0.0)]]
        for i0 in range(2**w):
            if i0 & st:
                continue
            a, y = (amps[i0], amps[i0 | st]), (lam[i0], lam[i0 | st])
            for o in range(2):
                for i in range(2):
                    acc[o][i] = _add(acc[o][i], _cmul(a[i], y[o]))
        for o in range(2):
            for i in range(2):
                k = 4 * w + 8 * g + 4 * o + 2 * i
                emit(k, acc[o][i][0])
                emit(k + 1, acc[o][i][1])
        lam = _gate(lam, w, b, m, adjoint=True)
    for k, g in enumerate(_product_state_grads(load_v(), lam)):
        emit(k, g)


def _interpret():
    return jax.default_backend() == "cpu"


def _forward_kernel(table_ref, z_ref, *, L, K):
    z_ref[...] = _cone_z(_RefRows(table_ref), L)


def _backward_kernel(table_ref, ct_ref, grad_ref, *, L, K):
    ct = ct_ref[...]

    def emit(k, row):
        grad_ref[k, :] = row

    _cone_grad(_RefRows(table_ref), ct, L, emit)
    for k in range(K, grad_ref.shape[0]):  # the padding rows
        grad_ref[k, :] = jnp.zeros_like(ct)


def _call(kernel, table, extra, out_shape, out_rows, lanes):
    K, M = table.shape
    spec_rows = pl.BlockSpec((K, lanes), lambda i: (0, i))
    spec_lane = pl.BlockSpec((lanes,), lambda i: (i,))
    return pl.pallas_call(
        kernel, grid=(M // lanes,), out_shape=out_shape,
        in_specs=[spec_rows] + [spec_lane] * len(extra),
        out_specs=spec_rows if out_rows else spec_lane,
        compiler_params=plt.CompilerParams(num_warps=max(1, lanes // 32)),
        interpret=_interpret())(table, *extra)


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2))
def _cones(table, L, lanes):
    M = table.shape[1]
    return _call(functools.partial(_forward_kernel, L=L, K=_table_rows(L)[2]), table, [],
                 jax.ShapeDtypeStruct((M,), table.dtype), out_rows=False, lanes=lanes)


def _cones_fwd(table, L, lanes):
    return _cones(table, L, lanes), table


def _cones_bwd(L, lanes, table, ct):
    grad = _call(functools.partial(_backward_kernel, L=L, K=_table_rows(L)[2]), table, [ct],
                 jax.ShapeDtypeStruct(table.shape, table.dtype), out_rows=True, lanes=lanes)
    return (grad,)


_cones.defvjp(_cones_fwd, _cones_bwd)


def cone_table(x, theta, lam, lanes=LANES):
    """The kernels' input: every cone's gates as a real [K padded, B*n padded] table (rows in
    _parse's order, one lane per (sample, qubit)), differentiable in x, theta and lam."""
    rdt, cdt = real_and_complex_dtypes(x, theta, lam)
    x, theta, lam = x.astype(rdt), theta.astype(rdt), lam.astype(rdt)
    (B, n), L = x.shape, lam.shape[0]
    w, gates, K = _table_rows(L)
    v0, F = fused_layers(x, theta, lam, cdt)  # [n, 2], [B, L, n, 2, 2]
    idx = (np.arange(n)[:, None] + np.arange(w)[None, :] - L) % n  # cone i, bit b -> qubit
    vw = jnp.broadcast_to(v0[idx].reshape(1, n, 2 * w), (B, n, 2 * w))
    mats = [F[:, j - 1, idx[:, b]].reshape(B, n, 4) for j, b in gates]
    entries = jnp.concatenate([vw] + mats, axis=-1)  # [B, n, K/2] complex
    table = jnp.stack([jnp.real(entries), jnp.imag(entries)], -1).reshape(B * n, K).T
    # Triton wants power-of-two blocks: zero rows (never read) and zero lanes (cut off later).
    return jnp.pad(table, ((0, (1 << (K - 1).bit_length()) - K), (0, -(B * n) % lanes)))


def expvals(x, theta, lam, *, entangler="cz", lanes=LANES):
    """<Z_i> for x [B, n] (flat batch), as lightcone.expvals, with the cones in Pallas kernels
    of `lanes` cones each (one of LANE_CHOICES)."""
    if lanes not in LANE_CHOICES:
        raise ValueError(f"lanes must be one of {LANE_CHOICES} (got {lanes!r})")
    if entangler != "cz":
        raise ValueError(f"the light-cone kernel needs the diagonal CZ ring (got entangler={entangler!r}); "
                         "use method='statevector'")
    (B, n), L = x.shape, lam.shape[0]
    if not supports(n, L):
        raise ValueError(f"the light-cone kernel needs 1 <= L <= {MAX_LAYERS} and 2L+1 < n (got n={n}, L={L}); "
                         "use method='lightcone'")
    if real_and_complex_dtypes(x, theta, lam)[0] != jnp.float32:
        raise ValueError("the light-cone kernel computes in float32; use method='lightcone' for float64")
    return _cones(cone_table(x, theta, lam, lanes), L, lanes)[:B * n].reshape(B, n)
