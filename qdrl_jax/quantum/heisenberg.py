"""Exact closed-form <Z_i> for the CZ-ring circuit at L = 1 or 2, in the Heisenberg picture.

Why: the light cone (lightcone.py) still simulates a 2^(2L+1)-amplitude state per cone, and at
the batches SAC uses its time is kernel launches, not arithmetic. Pulling Z_i back through the
circuit as a sum of Pauli strings instead turns the whole computation into real elementwise
arithmetic: a per-cone table of sample-independent numbers (cone_table) and a per-sample formula
(cone_formula). expvals here leaves their fusion and autodiff to XLA; heisenberg_fused.py runs the
same two maps, glue included, as one Pallas kernel forward and one backward.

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


def _shifted(a, o):
    """a [..., n] at qubit i + o, for cone i."""
    return jnp.roll(a, -o, axis=-1)


def _strings(L):
    """Pauli strings (window bits, 0=I 1=X 2=Y 3=Z) whose E the closed form needs, in table order."""
    if L == 1:
        return [(0, b, 0) for b in (1, 2, 3)]
    return [(0, 0, b, 0, 0) for b in (1, 2, 3)] + [(0, a, b, c, 0) for a in (1, 2, 3) for b in (1, 2, 3)
                                                   for c in (1, 2, 3)]


def _rows_needed(L, j, o):
    """Which rows k of R_{U_j} at window offset o enter the closed form (module docstring)."""
    return [0, 1, 2] if (L, j, o) == (2, 1, 0) else [2]


def cone_inputs(L):
    """cone_table's inputs, in its order, as theta[j, i + o, k] for cone i: (j, o, k) each."""
    return ([(0, b - L, k) for b in range(2 * L + 1) for k in range(3)]
            + [(j, o, k) for j in range(1, L + 1) for o in range(-(L - j), L - j + 1) for k in (2, 1)])


def angle_inputs(L):
    """cone_formula's RX angles, in its order, as alpha_j at qubit i + o for cone i: (j, o) each."""
    return [(1, o) for o in range(-(L - 1), L)] + ([(2, 0)] if L == 2 else [])


def cone_table(L):
    """The sample-independent part of cone i, elementwise: the angles of cone_inputs(L) (arrays of
    one shape) -> a tuple of K numbers each: E of every Pauli string the data-dependent layers can
    leave, then the RZ RY stages of the rows the data layers need."""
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

    return fn


def cone_formula(L):
    """<Z_i>, elementwise, from the RX angles of angle_inputs(L) and cone i's cone_table."""
    n_strings = len(_strings(L))

    def fn(angles, table):
        E, stages = table[:n_strings], list(table[n_strings:])

        def rows(angle, k_count):
            cos, sin = jnp.cos(angle), jnp.sin(angle)
            return [_heisenberg((stages.pop(0), stages.pop(0), stages.pop(0)), 0, cos, sin) for _ in range(k_count)]

        if L == 1:
            (r,) = rows(angles[0], 1)
            return sum(r[b] * E[b] for b in range(3))
        (u,), (vx, vy, vz), (w,) = rows(angles[0], 1), rows(angles[1], 3), rows(angles[2], 1)
        (nv,) = rows(angles[3], 1)
        g = [nv[0] * vx[b] + nv[1] * vy[b] for b in range(3)]
        out = nv[2] * sum(vz[b] * E[b] for b in range(3))
        for a in range(3):
            inner = sum(g[b] * sum(w[c] * E[3 + 9 * a + 3 * b + c] for c in range(3)) for b in range(3))
            out = out + u[a] * inner
        return out

    return fn


def checked_inputs(x, theta, lam, entangler):
    """x, theta, lam in their common float dtype (at least float32), after checking that the closed
    form applies: CZ ring and supports(n, L)."""
    if entangler != "cz":
        raise ValueError(f"the Heisenberg closed form needs the diagonal CZ ring (got entangler={entangler!r})")
    n, L = x.shape[-1], lam.shape[0]
    if not supports(n, L):
        raise ValueError(f"the Heisenberg closed form needs 1 <= L <= {MAX_LAYERS} and 2L+1 <= n (got L={L}, n={n}); "
                         "use method='lightcone'")
    dt = jnp.promote_types(jnp.result_type(x, theta, lam), jnp.float32)
    return x.astype(dt), theta.astype(dt), lam.astype(dt)


def expvals(x, theta, lam, *, entangler="cz"):
    """<Z_i> [B, n] for x [B, n]; same contract as lightcone.expvals, for supports(n, L). XLA fuses
    the [B, n]-wide elementwise maps and differentiates them."""
    x, theta, lam = checked_inputs(x, theta, lam, entangler)
    L = lam.shape[0]
    # the maps' inputs and the table as one stacked array each, sliced inside the maps: fewer,
    # larger buffers for XLA than one array per row
    table = jnp.stack(cone_table(L)(tuple(jnp.stack([_shifted(theta[j, :, k], o) for j, o, k in cone_inputs(L)]))))
    alpha = theta[1:, :, 0][:, None, :] + lam[:, None, :] * x[None]  # [L, B, n]: RX angle of each data layer
    angles = jnp.stack([_shifted(alpha[j - 1], o) for j, o in angle_inputs(L)])
    return cone_formula(L)(tuple(angles), tuple(table))
