"""Depolarizing gate noise on the re-uploading circuit, simulated exactly on each light cone.

Noise model
-----------
The gates are those of qdrl_jax.quantum (and circuit_diagram.gates, in that order): for
l = 0..L-1, RX RY RZ(theta[l, q]) on every qubit q, the CZ ring of layer l, RX(lam[l, q] x_q);
then the final RX RY(theta[L, q]) -- the final RZ is not a gate of the circuit (it commutes with
the readout; networks.Circuit holds no angle for it), so it carries no channel. With probability p:

* after every single-qubit gate (each variational rotation and each encoding RX) the
  single-qubit depolarizing channel, PennyLane's qml.DepolarizingChannel(p):
      rho -> (1 - p) rho + p/3 (X rho X + Y rho Y + Z rho Z) = f rho + (1 - f) Tr_q(rho) (x) I/2,
      f = 1 - 4p/3;
* after the whole CZ ring of a layer, on each of its pairs (a, b) (the ring's edges,
  gates.ring_edges), the two-qubit depolarizing channel
      rho -> (1 - p) rho + p/15 sum_{P != II} P rho P = g rho + (1 - g) Tr_ab(rho) (x) I/4,
      g = 1 - 16p/15.

The pair channels follow the ring, not each CZ its own: the two models differ (a pair's channel
does not commute with its neighbours' CZs: after CZ(1, 2), X_2 has become Z_1 X_2, which the
channel on (0, 1) scales and X_2 is not), and only after the ring is every cone's program the
same whatever its position: with "each CZ, then its channel", the ring's order 0, 1, .., n-1
would put the channels of a cone that wraps past qubit 0 in another order than the others'.

Pauli picture
-------------
A state of m qubits is rho = 2^-m sum_P c_P P over the Pauli strings P, c_P = Tr(rho P) real
and c_I = 1: 4^m reals, with no complex arithmetic anywhere below. In it

* a single-qubit unitary rotates the (X, Y, Z) components of its qubit by a matrix of SO(3)
  (RX(a) = exp(-i a X / 2) is the rotation by a about x, and so on);
* a depolarizing channel is diagonal: it scales c_P by f where P acts on its qubit, by g where P
  acts on either qubit of its pair. So all of them commute, and each commutes with any unitary
  on exactly its own qubits (which maps the traceless part it scales onto itself);
* CZ maps each Pauli string of its pair to one string, up to sign (CZ X_a CZ = X_a Z_b);
* tracing out a qubit keeps the components with I on it; <Z_i> = c_{Z_i}, <Z_a Z_b> = c_{Z_a Z_b}.

Hence the single-qubit gates between two rings, with their k channels, are one rotation and one
channel of factor f^k: k = 3 for V_0 (before ring 0), 4 between two rings (the encoding RX, then
RX RY RZ), 3 after the last ring (the encoding RX, then the final RX RY), and 2 when L = 0. Also
RX(t) RX(lam x) = RX(t + lam x), so each block is RZ RY RX of two angles and one sum. Without a
ring each qubit is alone: <Z_i> = f^(4L+2) times its noiseless value.

The light cone (derivation)
---------------------------
lightcone.py's argument carries over: pulling Z_i back through the circuit (Heisenberg picture),
a channel's adjoint is the channel itself, which maps I to I and never widens an operator's
support. So after the gates of layers > l the operator O lives on S_{L-l-1} (the interval of
radius L-l-1 around i), and ring l's channels act on it as follows: a pair that misses the support
drops out (unital on I (x) I); a pair inside it acts as it is; a pair straddling its edge (a inside,
b outside) acts on O (x) I_b as the single-qubit depolarizing of factor g on a. Every channel that
matters thus sits on an edge whose CZ the noiseless cone keeps, and the window of 2L+s qubits
(s = 1 for <Z_i>, 2 for <Z_i Z_i+1>) is exact, a path again up to n = 2L+s.

Forward on the window (bits 0..w-1, w = 2L+s, readout on bits L..L+s-1; R_r = the bits within
distance r of the readout): after ring j (j = 0..L-1) the bits of R_{L-j} outside R_{L-j-1} get
no further gates, so they are traced out right there, their straddling channels applied as the
factor-g depolarizing of their inner neighbours (Tr_b of the pair channel is exactly that). At
ring 0 the state is still the product of the Bloch vectors v_q of V_0|0>, and tracing out the
edge bit b of CZ(a, b) leaves on a the phase channel of factor z_b = <Z_b> (X_a, Y_a scaled by
z_b), so the first state held is R_{L-1}, 2L+s-2 qubits, and sample independent (x enters after
ring 0). At L = 2 that is 3 qubits (4 with the pairs): 64 (256) reals per cone, where the
noiseless cone holds 32 (64) complex amplitudes.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .gates import real_and_complex_dtypes, ring_edges, with_pair_products

# The largest state held, in qubits (4^m reals per cone and sample): the cone's 2L+s-2, or the
# whole ring where the cone covers it.
MAX_STATE_QUBITS = 10

# CZ on a pair in the Pauli picture: c'[k] = sign[k] c[perm[k]] for the pair index k = 4 P_a + P_b
# (P = I, X, Y, Z = 0..3; CZ P CZ = +-P' is an involution, so this reads off the map directly).
_PAULI = np.array([[[1, 0], [0, 1]], [[0, 1], [1, 0]], [[0, -1j], [1j, 0]], [[1, 0], [0, -1]]])


def _cz_table():
    cz = np.diag([1, 1, 1, -1]).astype(complex)
    pair = [np.kron(a, b) for a in _PAULI for b in _PAULI]
    perm, sign = np.zeros(16, int), np.zeros(16)
    for k, p in enumerate(pair):
        img = cz @ p @ cz
        hits = [(j, np.real(np.trace(q.conj().T @ img)) / 4) for j, q in enumerate(pair)]
        j, s = max(hits, key=lambda h: abs(h[1]))
        perm[j], sign[j] = k, s  # CZ maps string k to s * string j
    return perm, sign


_CZ_PERM, _CZ_SIGN = _cz_table()
_CZ_PERM = _CZ_PERM.astype(np.int32)  # int32 whether or not jax x64 is on


def factors(p):
    """(f, g): how much of each qubit's, and each pair's, traceless part survives a channel."""
    return 1.0 - 4.0 * p / 3.0, 1.0 - 16.0 * p / 15.0


def channel_counts(L):
    """Single-qubit channels on each qubit in block 0 (V_0) .. block L (see the module docstring)."""
    return [2] if L == 0 else [3] + [4] * (L - 1) + [3]


def state_qubits(n, L, readout="z", entangler="cz"):
    """The most qubits a state of expvals holds: one without a ring, else the cone's R_{L-1} or,
    where a cone covers the ring, all n."""
    s = 2 if readout == "zz" else 1
    if L == 0 or entangler == "none":
        return 1
    return n if 2 * L + s > n else 2 * L + s - 2


def _rotation(alpha, beta, gamma):
    """SO(3) matrix [3, 3, ...] of RZ(gamma) RY(beta) RX(alpha) on the Bloch vector (x, y, z)."""
    ca, sa, cb, sb, cg, sg = jnp.broadcast_arrays(*(f(a) for a in (alpha, beta, gamma) for f in (jnp.cos, jnp.sin)))
    rows = [[cg * cb, cg * sb * sa - sg * ca, cg * sb * ca + sg * sa],
            [sg * cb, sg * sb * sa + cg * ca, sg * sb * ca - cg * sa],
            [-sb, cb * sa, cb * ca]]
    return jnp.stack([jnp.stack(r) for r in rows])


def _blocks(x, theta, lam, f):
    """Bloch vectors v0 [3, n] of V_0|0> and rotations [3, 3, B, n] of blocks 1..L, each with its
    channels' factor f^k folded in."""
    k = channel_counts(lam.shape[0])
    v0 = _rotation(theta[0, :, 0], theta[0, :, 1], theta[0, :, 2])[:, 2] * f ** k[0]
    R = [_rotation(theta[j, :, 0] + lam[j - 1] * x, theta[j, :, 1], theta[j, :, 2]) * f ** k[j]
         for j in range(1, lam.shape[0] + 1)]
    return v0, R


# -- the Pauli vector c [4^m, *batch], qubit 0 most significant -------------------------------
def _view(c, m, q):
    return c.reshape((4**q, 4, 4 ** (m - q - 1)) + c.shape[1:])


def _rotate(c, m, q, R):
    """R [3, 3, *batch] on qubit q's X, Y, Z components (I is left as it is).

    One dot_general, at HIGHEST precision (a GPU's default matmuls are not float32-exact). Not a
    broadcast-multiply-sum: XLA:CPU miscompiles that form in float32 under jit when the leading
    axis has size 1 (a test guards the float32 gradients).
    """
    v = _view(c, m, q)
    out = jnp.einsum("ik...,akc...->aic...", R, v[:, 1:], precision=jax.lax.Precision.HIGHEST)
    return jnp.concatenate([jnp.broadcast_to(v[:, :1], out[:, :1].shape), out], 1).reshape((4**m,) + out.shape[3:])


def _scale(c, m, q, fac):
    """Qubit q's X, Y, Z components times fac [3, *batch]: depolarizing and phase channels."""
    v = _view(c, m, q)
    fac = jnp.concatenate([jnp.ones_like(fac[:1]), fac])
    return (v * fac[None, :, None]).reshape(c.shape)


def _product(vs):
    """Pauli vector [4^m, *batch] of the product of Bloch vectors vs (each [3, *batch])."""
    c = None
    for v in vs:
        u = jnp.concatenate([jnp.ones_like(v[:1]), v])
        c = u if c is None else (c[:, None] * u[None]).reshape((-1,) + u.shape[1:])
    return c


def _digits(m):
    """[4^m, m]: the Pauli (0..3 = I, X, Y, Z) on each qubit of each flat index."""
    return (np.arange(4**m)[:, None] // 4 ** (m - 1 - np.arange(m))[None, :]) % 4


@functools.lru_cache(maxsize=None)
def ring_map(m, edges, g, traced=()):
    """A ring on m qubits as one static map c' = coef * c[src]: the CZs on `edges` (pairs of qubit
    positions), then the pair channel of factor g on each of them, then tracing out the qubits
    `traced` (keeping the strings with I there). Composing the ring in numpy, once, leaves one
    gather and one multiply per ring in the program."""
    src, coef = np.arange(4**m), np.ones(4**m)
    for a, b in edges:  # c' = sign * c[perm] on the pair index 4 P_a + P_b, moved to the front
        order = [a, b] + [q for q in range(m) if q not in (a, b)]
        s2 = np.transpose(src.reshape((4,) * m), order).reshape(16, -1)
        c2 = np.transpose(coef.reshape((4,) * m), order).reshape(16, -1)
        s2, c2 = s2[_CZ_PERM], c2[_CZ_PERM] * _CZ_SIGN[:, None]
        back = np.argsort(order)
        src = np.transpose(s2.reshape((4,) * m), back).reshape(-1)
        coef = np.transpose(c2.reshape((4,) * m), back).reshape(-1)
    d = _digits(m)
    for a, b in edges:
        coef = coef * np.where((d[:, a] > 0) | (d[:, b] > 0), g, 1.0)
    keep = np.all(d[:, list(traced)] == 0, axis=1) if traced else np.ones(4**m, bool)
    return src[keep].astype(np.int32), coef[keep]


def _apply_map(c, mapping):
    src, coef = mapping
    return coef.astype(c.dtype).reshape((-1,) + (1,) * (c.ndim - 1)) * c[src]


def _z_index(m, qubits):
    """Flat index of the string with Z on `qubits` and I elsewhere."""
    return sum(3 * 4 ** (m - 1 - q) for q in qubits)


# -- the circuit -----------------------------------------------------------------------------
def expvals(x, theta, lam, p, *, entangler="cz", readout="z"):
    """<Z_i> [B, n] (readout "zz": then <Z_i Z_i+1> for gates.ring_edges) for x [B, n] under the
    module's depolarizing noise of probability p; p = 0 computes the noiseless circuit."""
    if entangler not in ("cz", "none"):
        raise ValueError(f"the depolarizing light cone needs the CZ ring or no entangler, got entangler={entangler!r}")
    if readout not in ("z", "zz"):
        raise ValueError(f"readout must be z or zz, got {readout!r}")
    n, L = x.shape[-1], lam.shape[0]
    m = state_qubits(n, L, readout, entangler)
    if m > MAX_STATE_QUBITS:
        raise ValueError(f"depolarizing noise holds a density matrix of {m} qubits here (at most {MAX_STATE_QUBITS}); "
                         "use fewer layers")
    rdt = real_and_complex_dtypes(x, theta, lam)[0]
    x, theta, lam = x.astype(rdt), theta.astype(rdt), lam.astype(rdt)
    f, g = factors(p)
    v0, R = _blocks(x, theta, lam, f)
    if entangler == "none" or L == 0:  # no ring: independent qubits
        z = jnp.broadcast_to(_independent(v0, R), x.shape)
        return (with_pair_products(z) if readout == "zz" else z).astype(rdt)
    spans = (1, 2) if readout == "zz" else (1,)
    if 2 * L + max(spans) > n:  # a cone is the whole ring
        return _whole_ring(v0, R, n, g, readout).astype(rdt)
    return jnp.concatenate([_cone(v0, R, n, L, s, g) for s in spans], -1).astype(rdt)


def _independent(v0, R):
    """<Z_i> [B, n] of qubits without a ring: v0 through the blocks' rotations."""
    v = [v0[a] for a in range(3)]
    for r in R:
        v = [sum(r[a, b] * v[b] for b in range(3)) for a in range(3)]
    return v[2]


def _cone(v0, R, n, L, s, g):
    """[B, n]: cone i's <Z_i> (s = 1) or <Z_i Z_i+1> (s = 2) on its window (module docstring)."""
    w = 2 * L + s
    idx = ((np.arange(n)[:, None] + np.arange(w)[None, :] - L) % n).astype(np.int32)  # cone i, bit b -> qubit
    vw = v0[:, idx]  # [3, n, w]
    # Ring 0 on the product state of R_{L-1} (bits 1..w-2); tracing out the edge bits 0 and w-1
    # leaves phase channels on bits 1 and w-2, and their pair channels act there with factor g.
    m = w - 2
    c = _product([vw[..., b] for b in range(1, w - 1)])  # [4^m, n]
    c = _apply_map(c, ring_map(m, tuple((q, q + 1) for q in range(m - 1)), g))
    for q, edge in ((0, 0), (m - 1, w - 1)):
        z = vw[2, :, edge]
        c = _scale(c, m, q, jnp.stack([g * z, g * z, jnp.full_like(z, g)]))
    c = c[:, None]  # [4^m, 1, n]: the batch enters with block 1
    for j in range(1, L + 1):
        Rw = jnp.take(R[j - 1], idx[:, j: w - j], axis=-1)  # [3, 3, B, n, m]: this block's bits j..w-1-j
        for q in range(m):
            c = _rotate(c, m, q, Rw[..., q])
        if j < L:  # ring j, its channels, and R_{L-j}'s edge bits traced out (Tr_b of a pair channel: g on a)
            c = _apply_map(c, ring_map(m, tuple((q, q + 1) for q in range(m - 1)), g, (0, m - 1)))
            m -= 2
    return c[_z_index(m, range(m))]


def _whole_ring(v0, R, n, g, readout):
    """Where a cone is the whole ring (n <= 2L+s-1): all n qubits' state, [B, readout size]."""
    edges = tuple((min(a, b), max(a, b)) for a, b in ring_edges(n))
    c = _product([v0[:, q] for q in range(n)])[:, None]  # [4^n, 1]
    for r in R:
        c = _apply_map(c, ring_map(n, edges, g))
        for q in range(n):
            c = _rotate(c, n, q, r[..., q])
    reads = [(q,) for q in range(n)] + (list(ring_edges(n)) if readout == "zz" else [])
    return jnp.stack([c[_z_index(n, qs)] for qs in reads], -1)
