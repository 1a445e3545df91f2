"""The circuit simulated one gate at a time on the full state: a reference for the fused
simulators that shares none of their planning (only gates.py's 2x2 matrices and bit tables)."""

import jax
import jax.numpy as jnp
import numpy as np

from qdrl_jax.quantum.gates import bits, real_and_complex_dtypes, ring_edges, rx, ry, rz, z_table

HIGHEST = jax.lax.Precision.HIGHEST


def expvals_gate_by_gate(x, theta, lam, *, entangler="cz"):
    """<Z_i> [B, n] for x [B, n]; the contract of qdrl_jax.quantum.expvals."""
    n, L = x.shape[-1], lam.shape[0]
    rdt, cdt = real_and_complex_dtypes(x, theta, lam)
    x, theta, lam = x.astype(rdt), theta.astype(rdt), lam.astype(rdt)
    B = x.shape[0]
    psi = jnp.zeros((B, 2**n), cdt).at[:, 0].set(1)
    b = bits(n)

    def gate(psi, m, q):  # m: [2, 2] or [B, 2, 2] on qubit q (wire 0 = most significant bit)
        s = psi.reshape(B, 2**q, 2, -1)
        spec = "bij,bajc->baic" if m.ndim == 3 else "ij,bajc->baic"
        return jnp.einsum(spec, m, s, precision=HIGHEST).reshape(B, -1)

    def variational(psi, th):
        for q in range(n):
            for fn, a in ((rx, th[q, 0]), (ry, th[q, 1]), (rz, th[q, 2])):
                psi = gate(psi, fn(a, cdt), q)
        return psi

    for layer in range(L):
        psi = variational(psi, theta[layer])
        for c, t in ring_edges(n):
            if entangler == "cz":
                psi = psi * (1 - 2 * (b[:, c] & b[:, t])).astype(rdt)
            else:  # (CNOT psi)[s] = psi[s with bit t flipped where bit c is set]
                flipped = b.copy()
                flipped[:, t] ^= flipped[:, c]
                psi = psi[:, (flipped << (n - 1 - np.arange(n))).sum(1)]
        for q in range(n):
            psi = gate(psi, rx(lam[layer, q] * x[:, q], cdt), q)
    psi = variational(psi, theta[L])
    p = jnp.real(psi) ** 2 + jnp.imag(psi) ** 2
    return jnp.einsum("bs,sj->bj", p, z_table(n, p.dtype), precision=HIGHEST)
