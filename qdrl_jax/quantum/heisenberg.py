"""Exact closed-form <Z_i> for the CZ-ring circuit at L = 1 or 2, in the Heisenberg picture.

Why: the light cone (lightcone.py) still simulates a 2^(2L+1)-amplitude state per cone, and at
the batches SAC uses its time is kernel launches, not arithmetic. Pulling Z_i back through the
circuit as a sum of Pauli strings instead turns the whole computation into real elementwise
arithmetic on [B, n] arrays: two elementwise maps (a per-cone table, a per-sample formula),
which XLA fuses (impl="xla"), which run as one Pallas kernel each way (impl="pallas"), or which
run composed, glue and all, as one kernel forward and one backward (impl="pallas_fused").

Derivation (notation of lightcone.py: U_0 = V_0, U_j = V_j RX(lam[j-1] x) for j >= 1, D the
CZ ring; V = RZ(t2) RY(t1) RX(t0), so U_j = RZ RY RX(t0 + lam x) on each qubit)
-----------------------------------------------------------------------------------------
* For a single-qubit unitary A, A^+ sigma_k A = sum_q R_A[k, q] sigma_q with R_A a 3x3 rotation:
  the Heisenberg image of a Pauli under a rotation R_P(a) = exp(-i a P / 2) is
  sigma_a -> cos(a) sigma_a + sin(a) eps(a, P, b) sigma_b for a != P (b the third axis).
* U_0 carries no data, so the state after U_0 and the first ring is fixed per cone: the product
  state of the Bloch vectors s_q of V_0|0>, conjugated by the path of CZs inside the window.
  For a Pauli string P on the window, CZ-conjugation gives a single string: D P D = phase * Q
  (X and Y on bit b attach Z to both path neighbours), so E[P] = <D P D> = phase * prod_b S_b[Q_b],
  S = (1, s_x, s_y, s_z). Phases and strings are static tables, computed once in numpy.
* L = 1: Z_i -> U_1^+ Z U_1 = sum_b r_b sigma_b on qubit i (r = row z of R_{U_1,i}), so
  <Z_i> = sum_b r_b E[I sigma_b I].
* L = 2: Z_i -> n . sigma on qubit i (n = row z of R_{U_2,i}); the ring edges (i-1, i), (i, i+1)
  map Z_i -> Z_i and X_i, Y_i -> Z_{i-1} X_i Z_{i+1}, Z_{i-1} Y_i Z_{i+1}; U_1 maps each Pauli on
  qubit q to a row of R_{U_1,q}. With u = row z at i-1, w = row z at i+1, v_k = row k at i and
  g = n_x v_x + n_y v_y:
      <Z_i> = n_z sum_b v_z[b] E[I I b I I] + sum_{a,b,c} u_a g_b w_c E[I a b c I].
  That is 27 multiply-adds per (sample, qubit) plus a few trigonometric functions, against
  ~2 x 32-amplitude complex gate applications for the state-vector cone.
Deeper circuits need 4^(2L-1) Pauli coefficients per cone (1024 at L = 3), more than the
2^(2L+1)-amplitude cone state, so for L >= 3 lightcone.py stays the method.
"""

import functools

import jax.numpy as jnp
import numpy as np

from . import elementwise_kernel

MAX_LAYERS = 2
_EPS = np.zeros((3, 3, 3), np.int64)
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _EPS[_i, _j, _k], _EPS[_i, _k, _j] = 1, -1


def supports(n, L):
    """Exact here: 1 <= L <= MAX_LAYERS and the window of 2L+1 qubits fits the ring."""
    return 1 <= L <= MAX_LAYERS and 2 * L + 1 <= n


def _heisenberg(c, axis, cos, sin):
    """Coefficients of R_P^+ (c . sigma) R_P for R_P = exp(-i a P / 2), P = sigma_axis."""
    res = list(c)
    for a in range(3):
        if a != axis:
            b = 3 - a - axis
            res[a] = cos * c[a] + sin * c[b] * _EPS[b, axis, a]
    return tuple(res)


def _unit(like, k):
    """Coefficients of sigma_k, shaped like `like`."""
    one, zero = jnp.ones_like(like), jnp.zeros_like(like)
    return tuple(one if q == k else zero for q in range(3))


_PAULI = [np.eye(2), np.array([[0, 1], [1, 0]]), np.array([[0, -1j], [1j, 0]]), np.diag([1.0, -1.0])]


@functools.lru_cache(maxsize=None)
def _conjugated(string):
    """D P D = phase * Q for the CZ path on len(string) bits; string entries 0=I, 1=X, 2=Y, 3=Z."""
    w = len(string)
    xs = [p in (1, 2) for p in string]
    zs = [p in (2, 3) for p in string]
    zq = [zs[b] ^ (b > 0 and xs[b - 1]) ^ (b + 1 < w and xs[b + 1]) for b in range(w)]
    q = tuple({(0, 0): 0, (1, 0): 1, (1, 1): 2, (0, 1): 3}[(int(x), int(z))] for x, z in zip(xs, zq))
    bits = (np.arange(2**w)[:, None] >> (w - 1 - np.arange(w))) & 1
    d = 1 - 2 * (np.sum(bits[:, :-1] & bits[:, 1:], axis=1) & 1)

    def op(s):
        m = np.ones((1, 1))
        for p in s:
            m = np.kron(m, _PAULI[p])
        return m

    phase = np.trace(op(q).conj().T @ (d[:, None] * op(string) * d[None, :])) / 2**w
    assert abs(phase.imag) < 1e-12 and abs(abs(phase) - 1) < 1e-12, (string, phase)
    return float(phase.real), q


def _expectation(S, string):
    """E[string] per cone i: S[b] = (1, s_x, s_y, s_z) of the qubit at window bit b, each [n]."""
    phase, q = _conjugated(string)
    out = phase * S[0][q[0]]
    for b in range(1, len(q)):
        if q[b]:
            out = out * S[b][q[b]]
    return out


def _xla(fn):
    """fn lifted to stacked arrays for XLA to fuse and differentiate (plain autodiff)."""
    return lambda *stacks: jnp.stack(fn(*(tuple(s) for s in stacks)))


def _shifted(a, o):
    """a [..., n] at qubit i + o, for cone i."""
    return jnp.roll(a, -o, axis=-1)


def _table(L, wrap):
    """The sample-independent part of cone i as a map of per-cone angles to K per-cone numbers:
    E of every Pauli string the data-dependent layers can leave, then the RZ RY stages of the rows
    the data layers need. Inputs: theta[0] on the window (3 per bit), then (t2, t1) of layer j at
    offsets |o| <= L - j, j = 1..L."""
    w = 2 * L + 1

    def fn(t):
        t = list(t)
        S = []
        for _ in range(w):  # Bloch vector of V_0|0>: Heisenberg image of Z at minus angles
            a0, a1, a2 = t.pop(0), t.pop(0), t.pop(0)
            s = _heisenberg(_unit(a0, 2), 0, jnp.cos(a0), -jnp.sin(a0))
            s = _heisenberg(s, 1, jnp.cos(a1), -jnp.sin(a1))
            s = _heisenberg(s, 2, jnp.cos(a2), -jnp.sin(a2))
            S.append((jnp.ones_like(a0),) + s)
        out = [_expectation(S, p) for p in _strings(L)]
        for j in range(1, L + 1):
            for o in range(-(L - j), L - j + 1):
                t2, t1 = t.pop(0), t.pop(0)
                for k in _rows_needed(L, j, o):
                    c = _heisenberg(_unit(t2, k), 2, jnp.cos(t2), jnp.sin(t2))
                    out.extend(_heisenberg(c, 1, jnp.cos(t1), jnp.sin(t1)))
        return tuple(out)

    return wrap(fn)


def _strings(L):
    """Pauli strings (window bits, 0=I 1=X 2=Y 3=Z) whose E the closed form needs, in table order."""
    if L == 1:
        return [(0, b, 0) for b in (1, 2, 3)]
    return [(0, 0, b, 0, 0) for b in (1, 2, 3)] + [(0, a, b, c, 0) for a in (1, 2, 3) for b in (1, 2, 3)
                                                   for c in (1, 2, 3)]


def _rows_needed(L, j, o):
    """Which rows k of R_{U_j} at window offset o enter the closed form (module docstring)."""
    return [0, 1, 2] if (L, j, o) == (2, 1, 0) else [2]


def _batch(L, wrap):
    """<Z_i> per (sample, cone) from the RX angles of the data layers and the cone's table."""
    n_strings = len(_strings(L))

    def fn(angles, table):
        E, stages = table[:n_strings], list(table[n_strings:])

        def rows(angle, k_count):
            cos, sin = jnp.cos(angle), jnp.sin(angle)
            return [_heisenberg((stages.pop(0), stages.pop(0), stages.pop(0)), 0, cos, sin) for _ in range(k_count)]

        if L == 1:
            (r,) = rows(angles[0], 1)
            return (sum(r[b] * E[b] for b in range(3)),)
        (u,), (vx, vy, vz), (w,) = rows(angles[0], 1), rows(angles[1], 3), rows(angles[2], 1)
        (nv,) = rows(angles[3], 1)
        g = [nv[0] * vx[b] + nv[1] * vy[b] for b in range(3)]
        out = nv[2] * sum(vz[b] * E[b] for b in range(3))
        for a in range(3):
            inner = sum(g[b] * sum(w[c] * E[3 + 9 * a + 3 * b + c] for c in range(3)) for b in range(3))
            out = out + u[a] * inner
        return (out,)

    return wrap(fn)


def _cone_inputs(L):
    """The table's inputs, in its order, as theta[j, i + o, k] for cone i: (j, o, k) each."""
    return ([(0, b - L, k) for b in range(2 * L + 1) for k in range(3)]
            + [(j, o, k) for j in range(1, L + 1) for o in range(-(L - j), L - j + 1) for k in (2, 1)])


def _angle_inputs(L):
    """The batch map's RX angles, in its order, as alpha_j at qubit i + o for cone i: (j, o) each."""
    return [(1, o) for o in range(-(L - 1), L)] + ([(2, 0)] if L == 2 else [])


# How the two elementwise maps (table, batch) become kernels: "xla" leaves fusion and autodiff to
# XLA (~50 kernels forward+backward at n=17, L=2, B=256 on an H100; fastest on a CPU); "pallas"
# makes each map and each map's VJP one Pallas kernel (9 with XLA's glue; fastest on the H100);
# "pallas_fused" (heisenberg_fused.py) composes both maps and the glue into one kernel each way.
# A dropped variant, a custom VJP returning each cotangent as one stacked array for XLA to fuse,
# was slower than "xla" and "pallas" on both backends and took 78 s to compile on the H100 (BENCHMARKS.md).
IMPLS = ("xla", "pallas", "pallas_fused")
_WRAPS = {"xla": _xla, "pallas": elementwise_kernel.stacked_map}


def expvals(x, theta, lam, *, entangler="cz", impl="xla", lanes=None):
    """<Z_i> [B, n] for x [B, n]; same contract as lightcone.expvals, for supports(n, L); impl:
    one of IMPLS; lanes: samples per kernel program of impl="pallas_fused" (a tuning knob)."""
    if entangler != "cz":
        raise ValueError(f"the Heisenberg closed form needs the diagonal CZ ring (got entangler={entangler!r})")
    n, L = x.shape[-1], lam.shape[0]
    if not supports(n, L):
        raise ValueError(f"the Heisenberg closed form needs 1 <= L <= {MAX_LAYERS} and 2L+1 <= n (got L={L}, n={n}); "
                         "use method='lightcone'")
    if impl not in IMPLS:
        raise ValueError(f"impl must be one of {IMPLS}, got {impl!r}")
    if lanes is not None and impl != "pallas_fused":
        raise ValueError(f"lanes applies to impl='pallas_fused' only (got impl={impl!r})")
    dt = jnp.promote_types(jnp.result_type(x, theta, lam), jnp.float32)
    x, theta, lam = x.astype(dt), theta.astype(dt), lam.astype(dt)
    if impl == "pallas_fused":
        from . import heisenberg_fused  # imported here: it builds on this module

        return heisenberg_fused.expvals(x, theta, lam, lanes)
    wrap = _WRAPS[impl]
    table = _table(L, wrap)(jnp.stack([_shifted(theta[j, :, k], o) for j, o, k in _cone_inputs(L)]))
    alpha = theta[1:, :, 0][:, None, :] + lam[:, None, :] * x[None]  # [L, B, n]: RX angle of each data layer
    angles = jnp.stack([_shifted(alpha[j - 1], o) for j, o in _angle_inputs(L)])
    return _batch(L, wrap)(angles, table)[0]
