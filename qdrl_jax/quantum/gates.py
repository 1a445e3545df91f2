"""Gate matrices and the fused per-layer single-qubit blocks shared by both simulators.

Conventions follow PennyLane: RX(a) = exp(-i a X / 2) etc., wire 0 is the most significant
bit of a basis-state index. 2x2 products are written out elementwise rather than as
dot_general, so they are exact whatever the backend's default matmul precision is.
"""

import jax
import jax.numpy as jnp
import numpy as np


def real_and_complex_dtypes(*arrays):
    """float32 -> complex64; float64 (only reachable with jax x64 enabled) -> complex128."""
    rdt = jnp.promote_types(jnp.result_type(*arrays), jnp.float32)
    return rdt, (jnp.complex128 if rdt == jnp.float64 else jnp.complex64)


def _mat(m00, m01, m10, m11):
    return jnp.stack([jnp.stack([m00, m01], -1), jnp.stack([m10, m11], -1)], -2)


def _c(re, im, cdt):
    return jax.lax.complex(re, im).astype(cdt)


def rx(a, cdt):
    c, s = jnp.cos(a / 2), jnp.sin(a / 2)
    c, ms = _c(c, jnp.zeros_like(c), cdt), _c(jnp.zeros_like(s), -s, cdt)
    return _mat(c, ms, ms, c)


def ry(a, cdt):
    c, s = jnp.cos(a / 2).astype(cdt), jnp.sin(a / 2).astype(cdt)
    return _mat(c, -s, s, c)


def rz(a, cdt):
    e = jnp.exp(_c(jnp.zeros_like(a), -a / 2, cdt))
    z = jnp.zeros_like(e)
    return _mat(e, z, z, jnp.conj(e))


def variational(theta, cdt):
    """theta [..., 3] -> RZ(t2) RY(t1) RX(t0) as [..., 2, 2] (RX acts first), in closed form."""
    ca, sa = jnp.cos(theta[..., 0] / 2), jnp.sin(theta[..., 0] / 2)
    cb, sb = jnp.cos(theta[..., 1] / 2), jnp.sin(theta[..., 1] / 2)
    ez = jnp.exp(_c(jnp.zeros_like(ca), -theta[..., 2] / 2, cdt))  # RZ phase on row 0
    ry_rx = _mat(_c(cb * ca, sb * sa, cdt), _c(-sb * ca, -cb * sa, cdt),
                 _c(sb * ca, -cb * sa, cdt), _c(cb * ca, -sb * sa, cdt))
    return ry_rx * jnp.stack([ez, jnp.conj(ez)], -1)[..., :, None]


def fused_layers(x, theta, lam, cdt):
    """Split the circuit into its product-state start and L fused single-qubit layers.

    Returns v0 [n, 2] = V_0 |0> per qubit (sample independent) and F [B, L, n, 2, 2] with
    F[:, l-1] = V_l . RX(lam[l-1] * x) -- the only single-qubit gates between CZ rings l-1 and l.
    """
    V = variational(theta, cdt)
    a = lam[None] * x[:, None, :] / 2
    c, ms = _c(jnp.cos(a), jnp.zeros_like(a), cdt), _c(jnp.zeros_like(a), -jnp.sin(a), cdt)
    # V . RX(a) = cos(a/2) V - i sin(a/2) V X, and V X swaps V's columns
    F = c[..., None, None] * V[None, 1:] + ms[..., None, None] * V[None, 1:, ..., ::-1]
    return V[0, :, :, 0], F


def ring_edges(n):
    """CZ/CNOT ring (i, i+1 mod n); n=2 has a single gate, n=1 none."""
    if n < 2:
        return []
    if n == 2:
        return [(0, 1)]
    return [(i, (i + 1) % n) for i in range(n)]


def with_pair_products(z):
    """z [..., n] of independent qubits, then z_a z_b for the ring's pairs (a, b): <Z_a Z_b> of a
    product state."""
    pairs = np.array(ring_edges(z.shape[-1]), int).reshape(-1, 2)
    return jnp.concatenate([z, z[..., pairs[:, 0]] * z[..., pairs[:, 1]]], -1)


def bits(nbits):
    """[2^nbits, nbits] 0/1 table, column j = bit of position j (MSB first)."""
    idx = np.arange(2 ** nbits)
    return (idx[:, None] >> (nbits - 1 - np.arange(nbits))[None, :]) & 1


def z_table(nbits, dtype=np.float32):
    """[2^nbits, nbits] table of Z eigenvalues (+1 for bit 0, -1 for bit 1)."""
    return (1 - 2 * bits(nbits)).astype(dtype)
