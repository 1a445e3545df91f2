"""Batched state-vector simulation of the re-uploading circuit, fused for throughput.

The circuit is |0> -> U_0 -> D -> U_1 -> D -> ... -> D -> U_L -> <Z_i>, where D is the
entangling ring and U_l are per-qubit 2x2s: U_0 = V_0 (no input, so the start is one product
state shared by the whole batch) and U_l = V_l . RX(lam[l-1] x) for l >= 1 (see gates.py).

Throughput comes from touching the 2^n-amplitude state as few times as possible:

* The slots (layer l >= 1, qubit q) are laid out as one stream l-major and cut into chunks of
  k consecutive slots (k trades the 2^k-wide gemm's flops against passes over the state; the
  benchmark sweeps it). A chunk is applied as ONE batched gemm with a per-sample
  2^k x 2^k matrix (Kronecker product of its 2x2s) contracting the k leading bits of the
  state; dot_general puts the result bits last, so the next chunk's qubits are again leading
  and no transposes are ever needed. After the stream the layout is back in qubit order.
* CZ rings are never a separate pass: a ring edge (a, b) between layers r and r+1 is folded
  as a +-1 mask into any chunk holding both a and b at layers r or r+1 (applied between the
  layer-r and layer-(r+1) factors inside the chunk matrix). Chunk sizes are chosen so that
  every edge finds such a chunk (true for all k >= 3, n <= 20, L <= 40; a +-1 diagonal pass
  is the fallback, needed only for k <= 2).
* Ring 0 acts on the product state; the first chunk is evaluated in closed form from the
  product factors (its output has rank <= 4 across the chunk boundary), so no batch of
  product states is ever materialised or read.
* <Z_i> for all i come from a factored +-1 table: probabilities [B, 2^a, 2^b] @ [2^b, b+1]
  gives the low qubits and the row sums at once; the row sums @ [2^a, a] give the rest.
* Every dot uses Precision.HIGHEST: a GPU's default (TF32-like) matmuls are not float32-exact.

Memory: one complex64 state is 2^n * 8 bytes per sample (17 qubits: 1 MiB). Autodiff keeps
every chunk input for the backward pass; when that exceeds REMAT_BYTES the chunks are grouped
into layer-sized jax.checkpoint segments, keeping only segment inputs (about L states) at the
price of one extra forward sweep in the backward pass.

The CNOT ring (non-default) is a basis permutation, so it cannot be folded: chunks are
aligned to layers and each ring is one gather pass.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .gates import bits, fused_layers, real_and_complex_dtypes, ring_edges, with_pair_products, z_table

HIGHEST = jax.lax.Precision.HIGHEST
# 20 qubits = 8 MiB per complex64 sample state; a SAC batch of 256 with ~8 saved chunk states
# plus cotangents is ~20 GiB, which still fits an 80 GB GPU; 22 qubits would not.
MAX_STATEVECTOR_QUBITS = 20
DEFAULT_CHUNK = 5
REMAT_BYTES = 4 << 30


# ----------------------------------------------------------------------------- planning
def _chunk_sizes(n, L, k, entangler):
    if entangler == "cnot":  # layer-aligned, near-equal parts
        parts = -(-n // k)
        return [n // parts + (i < n % parts) for i in range(parts)] * L
    if n <= k:  # whole layers: every ring edge is internal to a chunk
        return [n] * L
    total, starts, p, sizes = L * n, {0}, 0, []

    def splits_both(t):
        # would a chunk start at t leave some ring edge with no chunk holding both ends?
        l, q = divmod(t, n)
        if not 1 <= l <= L - 1 or t == total:
            return False
        if q == 0:  # the wrap edge (n-1, 0) of ring l sits exactly on a layer boundary
            return n >= 3
        return (t - n) in starts  # edge (q-1, q) of ring l is split in both layers

    while p < total:
        s = next((s for s in range(min(k, total - p), 0, -1) if not splits_both(p + s)), min(k, total - p))
        sizes.append(s)
        p += s
        starts.add(p)
    return sizes


def _sign(nbits, pairs):
    b = bits(nbits)
    par = sum(b[:, i] & b[:, j] for i, j in pairs) if pairs else np.zeros(2**nbits, int)
    return (1 - 2 * (par & 1)).astype(np.float32)


@functools.lru_cache(maxsize=None)
def _plan(n, L, k, entangler):
    """Static op list: ("chunk", slots, mask) | ("diag", sign) | ("perm", index)."""
    sizes = _chunk_sizes(n, L, max(1, min(k, n)), entangler)
    bounds = np.cumsum([0] + sizes)
    chunk_of = np.repeat(np.arange(len(sizes)), sizes)  # stream position -> chunk
    pos = lambda layer, q: (layer - 1) * n + q
    folded = [[] for _ in sizes]  # per chunk: (ring r, position a, position b)
    after = [[] for _ in sizes]  # per chunk: ring edges applied as a diagonal after it
    edges = ring_edges(n) if entangler == "cz" else []
    for r in range(1, L):
        for a, b in edges:
            cand = [(pa, pb) for pa in (pos(r, a), pos(r + 1, a)) for pb in (pos(r, b), pos(r + 1, b))
                    if chunk_of[pa] == chunk_of[pb]]
            if cand:
                folded[chunk_of[cand[0][0]]].append((r,) + cand[0])
            else:
                after[max(chunk_of[pos(r, a)], chunk_of[pos(r, b)])].append((a, b))
    ops = []
    for c, s in enumerate(sizes):
        start = bounds[c]
        slots = tuple((t // n + 1, t % n) for t in range(start, start + s))
        ob, ib = bits(s)[:, None, :], bits(s)[None, :, :]
        mask = np.ones((2**s, 2**s), np.float32)
        for r, pa, pb in folded[c]:
            # bit value between the layer-r and layer-(r+1) factors: output bit if the slot
            # is at layer r (already transformed), input bit if at layer r+1 (not yet)
            val = [ob[..., p - start] if slots[p - start][0] == r else ib[..., p - start] for p in (pa, pb)]
            mask *= 1 - 2 * (val[0] & val[1])
        ops.append(("chunk", slots, mask))
        rot = bounds[c + 1] % n  # layout after the chunk: bit m holds qubit (rot + m) % n
        if after[c]:
            where = {(rot + m) % n: m for m in range(n)}
            ops.append(("diag", _sign(n, [(where[a], where[b]) for a, b in after[c]])))
        if entangler == "cnot" and bounds[c + 1] % n == 0 and bounds[c + 1] < L * n:
            ops.append(("perm", _cnot_ring_gather(n)))
    return tuple(ops)


def _cnot_ring_gather(n):
    """Index g with (ring . psi)[t] = psi[g[t]] for CNOT(i, i+1 mod n), i = 0..n-1 in order."""
    b = bits(n).copy()
    for c, t in reversed(ring_edges(n)):  # undo the gates, last first
        b[:, t] ^= b[:, c]
    return (b << (n - 1 - np.arange(n))).sum(1).astype(np.int32)


# ----------------------------------------------------------------------------- kernels
def _kron_vec(vs):
    out = vs[0]
    for v in vs[1:]:
        out = (out[:, None] * v[None, :]).reshape(-1)
    return out


def _chunk_matrices(F, chunks):
    """Per-sample kron of each chunk's 2x2s (MSB first) times its folded CZ mask.

    Chunks of equal size are built together from one gather, which keeps the graph (and its
    gradient, hence compile time) small and the kernel count independent of the chunk count.
    """
    out = [None] * len(chunks)
    for s in sorted({len(slots) for slots, _ in chunks}):
        ids = [i for i, (slots, _) in enumerate(chunks) if len(slots) == s]
        layer = np.array([[l - 1 for l, _ in chunks[i][0]] for i in ids])
        qubit = np.array([[q for _, q in chunks[i][0]] for i in ids])
        f = F[:, layer, qubit]  # [B, C, s, 2, 2]
        K = f[:, :, 0]
        for m in range(1, s):
            B, C, d = K.shape[0], K.shape[1], K.shape[2] * 2
            K = (K[:, :, :, None, :, None] * f[:, :, m, None, :, None, :]).reshape(B, C, d, d)
        K = K * np.stack([chunks[i][1] for i in ids]).astype(K.real.dtype)
        for c, i in enumerate(ids):
            out[i] = K[:, c]
    return out


def _apply_chunk(psi, M):
    B, d = M.shape[0], M.shape[1]
    out = jax.lax.dot_general(psi.reshape(B, d, -1), M, (((1,), (2,)), ((0,), (0,))), precision=HIGHEST)
    return out.reshape(B, -1)  # [B, rest bits, chunk bits]: next chunk's qubits lead


def _first_chunk_cz(v0, M, n, s):
    """Chunk 1 (qubits 0..s-1 of layer 1) applied to CZ-ring . product state, in closed form.

    Ring-0 edges inside the chunk or inside the rest are signs on each side's product vector;
    the <= 2 crossing edges (s-1, s) and (n-1, 0) couple chunk bits to the rest's first bit f
    and last bit l, so out[b, r, :] = w[r] * M_b (vC * sign(f(r), l(r))).
    """
    edges = ring_edges(n)
    C, R = list(range(s)), list(range(s, n))
    inside = lambda S: [(S.index(a), S.index(b)) for a, b in edges if a in S and b in S]
    vC = _kron_vec([v0[q] for q in C]) * _sign(s, inside(C))
    if not R:
        return jnp.einsum("bjk,k->bj", M, vC, precision=HIGHEST)
    kb = bits(s)
    sf = 1 - 2 * np.stack([0 * kb[:, s - 1], kb[:, s - 1]])  # crossing edge (s-1, s)
    wrap = n >= 3  # crossing edge (n-1, 0)
    sl = 1 - 2 * np.stack([0 * kb[:, 0], kb[:, 0] * wrap])
    T = vC[None, None, :] * (sf[:, None, :] * sl[None, :, :]).astype(np.float32)  # [f, l, k]
    u = jnp.einsum("bjk,flk->bflj", M, T, precision=HIGHEST)
    w = _kron_vec([v0[q] for q in R]) * _sign(len(R), inside(R))
    if len(R) == 1:  # the rest's first and last bit coincide
        out = w[None, :, None] * u[:, [0, 1], [0, 1], :]
    else:
        out = w.reshape(2, -1, 2)[None, :, :, :, None] * u[:, :, None, :, :]
    return out.reshape(M.shape[0], -1)


def _readout(psi, n):
    """<Z_i> of a [B, 2^n] state in qubit order via the factored +-1 table."""
    p = jnp.real(psi) ** 2 + jnp.imag(psi) ** 2
    b = n // 2
    if b == 0:
        return p @ z_table(1, p.dtype)
    a = n - b
    tb = np.concatenate([z_table(b), np.ones((2**b, 1), np.float32)], 1).astype(p.dtype)
    h = jnp.einsum("bxy,yj->bxj", p.reshape(-1, 2**a, 2**b), tb, precision=HIGHEST)
    za = jnp.einsum("bx,xj->bj", h[..., b], z_table(a, p.dtype), precision=HIGHEST)
    return jnp.concatenate([za, h[..., :b].sum(1)], -1)


def _readout_pairs(psi, n):
    """<Z_a Z_b> [B, pairs] of a [B, 2^n] state for the ring's pairs (a, b)."""
    p = jnp.real(psi) ** 2 + jnp.imag(psi) ** 2
    z = z_table(n)
    table = np.stack([z[:, a] * z[:, b] for a, b in ring_edges(n)], 1).astype(p.dtype) if n > 1 \
        else np.zeros((2, 0), p.dtype)
    return jnp.einsum("bx,xj->bj", p, table, precision=HIGHEST)


def _run_ops(ops, psi, Ms):
    it = iter(Ms)
    for kind, arg, *_ in ops:
        if kind == "chunk":
            psi = _apply_chunk(psi, next(it))
        elif kind == "diag":
            psi = psi * arg.astype(psi.real.dtype)
        else:
            psi = psi[:, arg]
    return psi


def _residual_bytes(batch, n, nchunks, itemsize=8):
    return batch * 2**n * itemsize * nchunks


def expvals(x, theta, lam, *, entangler="cz", readout="z", chunk=DEFAULT_CHUNK, remat=None):
    """<Z_i> for x [B, n] (flat batch), then with readout "zz" <Z_a Z_b> for the ring's pairs
    (gates.ring_edges); see the package docstring for the contract.

    chunk: slots per gemm (k); remat: None decides by residual size at trace time, which sees
    only the batch inside any vmap -- pass True explicitly when vmapping large batches.
    """
    n, L = x.shape[-1], lam.shape[0]
    if n > MAX_STATEVECTOR_QUBITS:
        raise ValueError(f"state-vector simulation is limited to {MAX_STATEVECTOR_QUBITS} qubits "
                         f"(got {n}); use method='lightcone' (CZ ring, 2L+1 < n)")
    rdt, cdt = real_and_complex_dtypes(x, theta, lam)
    x, theta, lam = x.astype(rdt), theta.astype(rdt), lam.astype(rdt)
    v0, F = fused_layers(x, theta, lam, cdt)
    B = x.shape[0]
    if L == 0:
        z0 = jnp.abs(v0[:, 0]) ** 2 - jnp.abs(v0[:, 1]) ** 2
        if readout == "zz":  # no layer, no ring: a product state
            z0 = with_pair_products(z0)
        return jnp.broadcast_to(z0, (B, z0.shape[0])).astype(rdt)
    ops = _plan(n, L, chunk, entangler)
    Ms = _chunk_matrices(F, [(slots, mask) for kind, slots, mask in (o for o in ops if o[0] == "chunk")])
    if entangler == "cz":
        psi = _first_chunk_cz(v0, Ms[0], n, len(ops[0][1]))
        ops, Ms = ops[1:], Ms[1:]
    else:  # the CNOT ring's first ring is a permutation; no ring ("none") leaves the product state
        psi0 = _kron_vec([v0[q] for q in range(n)])
        psi = jnp.broadcast_to(psi0[_cnot_ring_gather(n)] if entangler == "cnot" else psi0, (B, 2**n))
    if remat is None:
        remat = _residual_bytes(B, n, len(Ms), jnp.dtype(cdt).itemsize) > REMAT_BYTES
    if remat:
        # layer-sized segments: only segment inputs survive to the backward pass
        per, groups, cur = max(1, round(n / max(chunk, 1))), [], []
        for o in ops:
            cur.append(o)
            if sum(c[0] == "chunk" for c in cur) == per:
                groups.append(cur)
                cur = []
        used = 0
        for g in groups + ([cur] if cur else []):
            nm = sum(o[0] == "chunk" for o in g)
            seg = jax.checkpoint(functools.partial(_run_ops, tuple(g)))
            psi = seg(psi, Ms[used: used + nm])
            used += nm
    else:
        psi = _run_ops(ops, psi, Ms)
    z = _readout(psi, n)
    if readout == "zz":
        z = jnp.concatenate([z, _readout_pairs(psi, n)], -1)
    return z.astype(rdt)


def statevector_bytes(batch, n, with_backward=True, layers=2, chunk=DEFAULT_CHUNK, itemsize=8):
    """Estimated peak device bytes of a statevector expvals call (complex64 by default).

    Forward: input + output of a chunk gemm plus the float probabilities (~2.5 states).
    Backward adds the saved chunk inputs (or, under remat, ~one state per segment plus one
    segment's worth) and ~2 cotangent states. XLA temporaries make this good to ~30%.
    """
    state = batch * 2**n * itemsize
    nchunks = sum(o[0] == "chunk" for o in _plan(n, max(layers, 1), chunk, "cz"))
    if not with_backward:
        return int(2.5 * state)
    saved = nchunks
    if _residual_bytes(batch, n, nchunks, itemsize) > REMAT_BYTES:
        per = max(1, round(n / max(chunk, 1)))
        saved = -(-nchunks // per) + per
    return int((saved + 2.5) * state)
