"""Exact light-cone simulation of the re-uploading circuit with a CZ ring.

Which gates can be dropped (derivation)
---------------------------------------
Write the circuit as psi = U_L D U_{L-1} D ... D U_1 D U_0 |0>, with D the CZ ring and U_l
layers of single-qubit gates (U_0 = V_0; U_l = V_l RX(lam x) for l >= 1, see gates.py), so
<Z_i> = <0| O_L |0> for the Heisenberg operators

    O_0 = U_L^+ Z_i U_L,        O_r = U_{L-r}^+ D^+ O_{r-1} D U_{L-r}    (r = 1..L).

Let S_r = {i-r, ..., i+r} (mod n) be the ring interval of radius r. Claim: O_r acts on S_r only.
O_0 acts on {i}. If O_{r-1} acts on S_{r-1}, every CZ with no end in S_{r-1} commutes with it
and cancels against its inverse in D^+ ... D (CZs commute with each other). The surviving CZs
have at least one end in S_{r-1}, i.e. they are exactly the edges with both ends in S_r; they
can spread the operator by at most one qubit each side (CZ^+ X_q CZ = X_q Z_p). Conjugating by
U_{L-r} cancels every single-qubit gate outside S_r (V^+ A V = A when V acts elsewhere) and
cannot widen the support. Hence O_r lives on S_r and needs only:

  * layer U_{L-r} on the qubits of S_r,
  * ring edges (between U_{L-r} and U_{L-r+1}) with both ends in S_r; in particular the
    edge joining the cone's edge qubit i+r to the outside qubit i+r+1 is dropped at that
    ring, but it is kept one ring earlier (towards the input), where i+r+1 has entered S_{r+1}.

In forward order, on the window W = S_L of w = 2L+1 consecutive qubits (offsets o = -L..L):
U_0 on all of W, ring-0 edges of the path W, and for j = 1..L: U_j on |o| <= L-j, then
(j < L) ring edges inside |o| <= L-j; read Z at o = 0. Edges leaving W never touch the support
(that would need an end in S_{r-1} with r-1 >= L), so the window is a path, not a ring --
also when n = 2L+1, where W covers every qubit but the wrap edge between its two ends still
cancels. Only when n <= 2L do the intervals overlap themselves; the cone is then the whole
ring and we simply run the full state vector once. The pair readout Z_i Z_i+1 starts from
support {i, i+1}; the same argument, with S_r = {i-r, ..., i+1+r}, gives windows of 2L+2 qubits
(read out on the two centre bits), a path again up to n = 2L+2. Corollary: x_q and lam[l, q] (inside U_{l+1})
reach <Z_i> only from ring distance <= L-l-1, so the input cone is 2L-1 wide, theta's 2L+1.

Formulation
-----------
Each cone is a 2^w-amplitude state (w = 5 at L = 2), batched over samples and over i as one
array [2^w, B, n] (amplitudes leading, so every op below is a wide elementwise/reduce kernel).
All window inputs come from ONE gather of the per-qubit fused 2x2s with the static index
(i + o) mod n. Each layer's gates on the cone are applied in groups of up to `group` adjacent
bits as a per-cone dense 2^g x 2^g Kronecker matrix, contracted by broadcast-multiply-sum (not
dot_general: batched 8x8 gemms over B*n cones are a poor fit for BLAS, while XLA fuses the kron
build into the reduction so the matrices are never stored). L=2 needs one such contraction for
U_1 (3 bits) and one for U_2 (the centre bit) before the Z readout. CZ rings are +-1 constants.
Cost per sample: n cones * sum_j (2(L-j)+1) 2x2 gates on 2^(2L+1) amplitudes, free of 2^n.
"""

import jax.numpy as jnp
import numpy as np

from . import statevector
from .gates import fused_layers, real_and_complex_dtypes, with_pair_products, z_table

MAX_WINDOW = 20
DEFAULT_GROUP = 3


def cone_program(L, span=1):
    """Static gate list of one cone on window bits 0..2L+span-1, read out on its `span` centre
    bits L.. (span 2: the pair Z_i Z_i+1, whose cone is the union of both qubits' cones).

    Returns (init_edges, steps, center) with steps a list of (layer j, gate bits, edges after).
    """
    w, c = 2 * L + span, L
    init = [(b, b + 1) for b in range(w - 1)]
    steps = []
    for j in range(1, L + 1):
        r = L - j
        gbits = list(range(c - r, c + span + r))
        edges = [(b, b + 1) for b in range(c - r, c + span - 1 + r)] if j < L else []
        steps.append((j, gbits, edges))
    return init, steps, c


def _signs(w, edges):
    b = (np.arange(2**w)[:, None] >> (w - 1 - np.arange(w))) & 1
    par = sum(b[:, p] & b[:, q] for p, q in edges) & 1 if edges else np.zeros(2**w, int)
    return (1 - 2 * par).astype(np.float32)[:, None, None]


def _apply_group(psi, w, lo, mats):
    """Apply kron(mats) (each [2, 2, B, n], MSB first) to window bits lo.. of psi [2^w, B', n]."""
    K = mats[0]
    for m in mats[1:]:
        d = K.shape[0] * 2
        K = (K[:, None, :, None] * m[None, :, None, :]).reshape((d, d) + m.shape[2:])
    g = len(mats)
    s = psi.reshape((2**lo, 1, 2**g, 2 ** (w - lo - g)) + psi.shape[1:])
    out = (K[None, :, :, None] * s).sum(2)  # [2^lo, 2^g (out), 2^rest, B, n]
    return out.reshape((2**w,) + out.shape[3:])


def expvals(x, theta, lam, *, entangler="cz", readout="z", group=DEFAULT_GROUP):
    """<Z_i> for x [B, n] (flat batch) by light-cone simulation; readout "zz" appends
    <Z_i Z_i+1> for the ring's pairs (gates.ring_edges), each from its own cone."""
    if entangler == "none":
        z = _independent_qubits(x, theta, lam)
        return with_pair_products(z) if readout == "zz" else z
    if entangler != "cz":
        raise ValueError(f"light-cone simulation needs the diagonal CZ ring (got entangler={entangler!r}): "
                         "a CNOT ring is not diagonal, so Z_i's cone is not a bounded window; "
                         "use method='statevector'")
    n, L = x.shape[-1], lam.shape[0]
    spans = (1, 2) if readout == "zz" else (1,)
    if 2 * L + max(spans) > n:  # a cone is the whole ring
        return statevector.expvals(x, theta, lam, entangler="cz", readout=readout)
    if 2 * L + max(spans) > MAX_WINDOW:
        raise ValueError(f"light-cone window 2L+{max(spans)}={2 * L + max(spans)} exceeds {MAX_WINDOW} qubits")
    rdt, cdt = real_and_complex_dtypes(x, theta, lam)
    x, theta, lam = x.astype(rdt), theta.astype(rdt), lam.astype(rdt)
    v0, F = fused_layers(x, theta, lam, cdt)  # [n, 2], [B, L, n, 2, 2]
    outs = [_cones(v0, F, n, L, span, group) for span in spans]
    if readout == "zz" and n == 2:
        outs[1] = outs[1][:1]  # n = 2 has a single pair (cones 0 and 1 both read Z_0 Z_1)
    return jnp.broadcast_to(jnp.concatenate(outs, 0).T, (x.shape[0], sum(o.shape[0] for o in outs))).astype(rdt)


def _cones(v0, F, n, L, span, group):
    """[n, B] (B = 1 when L = 0): cone i's readout, Z on window bit L (span 1) or Z Z on bits L, L+1."""
    w = 2 * L + span
    init, steps, c = cone_program(L, span)
    idx = (np.arange(n)[:, None] + np.arange(w)[None, :] - c) % n  # cone i, bit b -> qubit
    vw = jnp.take(v0, idx, axis=0, mode="clip")  # [n, w, 2]
    Fw = jnp.moveaxis(jnp.take(F, idx, axis=2, mode="clip"), (-2, -1), (0, 1))  # [2, 2, B, L, n, w]
    psi = vw[:, 0, :].T[:, None, :]  # [2, 1, n]: product state, shared by the batch
    for b in range(1, w):
        psi = (psi[:, None] * vw[:, b, :].T[None, :, None, :]).reshape(-1, 1, n)
    psi = psi * _signs(w, init)
    for j, gbits, edges in steps:
        for k in range(0, len(gbits), group):
            bs = gbits[k: k + group]
            psi = _apply_group(psi, w, bs[0], [Fw[..., j - 1, :, b] for b in bs])
        if edges:
            psi = psi * _signs(w, edges)
    p = jnp.real(psi) ** 2 + jnp.imag(psi) ** 2
    zz = np.prod(z_table(w)[:, c: c + span], axis=1)[:, None, None]  # the readout's eigenvalues
    return (p * zz).sum(0).T  # [n, B]


def _independent_qubits(x, theta, lam):
    """Without a ring every cone is its own qubit: <Z_i> of V_0|0> then U_1..U_L, one 2-vector each."""
    rdt, cdt = real_and_complex_dtypes(x, theta, lam)
    x, theta, lam = x.astype(rdt), theta.astype(rdt), lam.astype(rdt)
    v0, F = fused_layers(x, theta, lam, cdt)  # [n, 2], [B, L, n, 2, 2]
    psi = jnp.broadcast_to(v0, (x.shape[0],) + v0.shape)  # [B, n, 2]
    for layer in range(lam.shape[0]):
        psi = (F[:, layer] * psi[..., None, :]).sum(-1)  # elementwise: no matmul precision at play
    p = jnp.real(psi) ** 2 + jnp.imag(psi) ** 2
    return (p[..., 0] - p[..., 1]).astype(rdt)
