"""The closed form of heisenberg.py as one Pallas kernel forward and one backward, for GPUs.

Program (i, s) of the grid -- cone i, a block of up to `lanes` samples, one per lane -- reads x,
theta and lam as they are, the window's qubit offsets being index arithmetic on its loads, so the
rolls, stacks and broadcasts of heisenberg.expvals never exist as arrays. It recomputes cone i's
table in every lane (a few hundred flops), so in the VJP the transpose of that broadcast sums the
table's cotangent over the block inside the kernel. Cone i's cotangents for qubit i + o cross
programs, so the backward writes them into row o + L of one array [2L+1, B*n + params per block]
that XLA sums over rows: the only op beside the two kernels (two where B > lanes: then the
blocks' parameter sums are summed too). The forward leaves XLA nothing but free reshapes.

On a CPU the kernels run in Pallas' interpreter (tests)."""

import functools

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt

from . import heisenberg as H

MAX_LANES = 256  # default samples per program, one a lane (8 warps)


def _interpret():
    """Pallas' interpreter on a CPU; Triton elsewhere (tests patch this to lower for CUDA)."""
    return jax.default_backend() == "cpu"


def _closed_form(L):
    """<Z_i> per lane from x at each distinct window offset (lanes) and cone i's parameters
    (scalars, broadcast here so that the VJP returns them summed over lanes)."""
    table, formula = H.cone_table(L), H.cone_formula(L)
    x_offsets = sorted({o for _, o in H.angle_inputs(L)})

    def fn(xs, cone, t0, lam):
        tab = table(tuple(jnp.broadcast_to(c, xs[0].shape) for c in cone))
        angles = [t + m * xs[x_offsets.index(o)] for t, m, (_, o) in zip(t0, lam, H.angle_inputs(L))]
        return formula(angles, tab)

    return fn, x_offsets


class _Layout:
    """Where program (i, s) -- cone i, samples s * lanes ... -- finds its inputs in the flat x
    [B*n], theta [(L+1)*n*3], lam [L*n], and puts its outputs."""

    def __init__(self, B, n, L, max_lanes):
        if max_lanes < 1 or max_lanes & (max_lanes - 1):
            raise ValueError(f"lanes must be a power of two (Triton's blocks are), got {max_lanes}")
        self.B, self.n, self.L = B, n, L
        self.lanes = min(pl.next_power_of_2(B), max_lanes)
        self.splits = pl.cdiv(B, self.lanes)
        self.n_theta, self.n_params = (L + 1) * n * 3, (L + 1) * n * 3 + L * n
        self.row = B * n + self.splits * self.n_params  # the backward's: dx, then each split's theta, lam

    def q(self, i, o):
        return jax.lax.rem(i + o % self.n, jnp.int32(self.n))

    def theta(self, i, j, o, k):
        return (j * self.n + self.q(i, o)) * 3 + k

    def lam(self, i, j, o):
        return self.n_theta + (j - 1) * self.n + self.q(i, o)

    def params(self, th_ref, lam_ref, i):
        cone = [th_ref[self.theta(i, j, o, k)] for j, o, k in H.cone_inputs(self.L)]
        t0 = [th_ref[self.theta(i, j, o, 0)] for j, o in H.angle_inputs(self.L)]
        lam = [lam_ref[self.lam(i, j, o) - self.n_theta] for j, o in H.angle_inputs(self.L)]
        return cone, t0, lam

    def samples(self, s):
        b = s * self.lanes + jnp.arange(self.lanes, dtype=jnp.int32)
        return b, b < self.B, jnp.minimum(b, self.B - 1)  # padding lanes read sample B-1


def _call(kernel, lay, args, out_size, dtype):
    return pl.pallas_call(kernel, grid=(lay.n, lay.splits), out_shape=jax.ShapeDtypeStruct((out_size,), dtype),
                          compiler_params=plt.CompilerParams(num_warps=max(1, min(8, lay.lanes // 32))),
                          interpret=_interpret())(*(a.reshape(-1) for a in args))


def _forward(lanes, x, theta, lam):
    (B, n), L = x.shape, lam.shape[0]
    lay, (fn, x_offsets) = _Layout(B, n, L, lanes), _closed_form(L)

    def kernel(x_ref, th_ref, lam_ref, y_ref):
        i = pl.program_id(0)
        b, valid, bc = lay.samples(pl.program_id(1))
        xs = [x_ref[bc * n + lay.q(i, o)] for o in x_offsets]
        plt.store(y_ref.at[b * n + i], fn(xs, *lay.params(th_ref, lam_ref, i)), mask=valid)

    return _call(kernel, lay, (x, theta, lam), B * n, x.dtype).reshape(B, n)


def _backward(lanes, x, theta, lam, ct):
    (B, n), L = x.shape, lam.shape[0]
    lay, (fn, x_offsets) = _Layout(B, n, L, lanes), _closed_form(L)
    cone_in, angle_in = H.cone_inputs(L), H.angle_inputs(L)
    keys = [(o, j, k) for j, o, k in cone_in] + [(o, j, 0) for j, o in angle_in] + [(o, j, "lam") for j, o in angle_in]

    def kernel(x_ref, th_ref, lam_ref, ct_ref, out_ref):
        i, s = pl.program_id(0), pl.program_id(1)
        b, valid, bc = lay.samples(s)
        xs = [x_ref[bc * n + lay.q(i, o)] for o in x_offsets]
        ct_b = jnp.where(valid, ct_ref[bc * n + i], 0)
        dxs, *dparams = jax.vjp(fn, xs, *lay.params(th_ref, lam_ref, i))[1](ct_b)
        slots = {}  # (o, j, k or "lam") -> this program's cotangent for theta[j, i + o, k] or lam[j - 1, i + o]
        for key, d in zip(keys, [d for ds in dparams for d in ds]):
            slots[key] = slots.get(key, 0) + d
        zero = jnp.zeros((), x_ref.dtype)
        for o in range(-L, L + 1):  # every slot of row o + L, zero where cone i reads nothing
            base = (o + L) * lay.row
            dx = dxs[x_offsets.index(o)] if o in x_offsets else jnp.zeros_like(ct_b)
            plt.store(out_ref.at[base + b * n + lay.q(i, o)], dx, mask=valid)
            base += B * n + s * lay.n_params
            for j in range(L + 1):
                for k in range(3):
                    plt.store(out_ref.at[base + lay.theta(i, j, o, k)], slots.get((o, j, k), zero))
            for j in range(1, L + 1):
                plt.store(out_ref.at[base + lay.lam(i, j, o)], slots.get((o, j, "lam"), zero))

    rows = _call(kernel, lay, (x, theta, lam, ct), (2 * L + 1) * lay.row, x.dtype)
    total = rows.reshape(2 * L + 1, lay.row).sum(0)  # cone i's share for qubit i + o, over o
    params = total[B * n:].reshape(lay.splits, lay.n_params)
    params = params[0] if lay.splits == 1 else params.sum(0)  # at B > lanes, one more (small) reduction
    return total[:B * n].reshape(B, n), params[:lay.n_theta].reshape(theta.shape), params[lay.n_theta:].reshape(lam.shape)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _expvals(x, theta, lam, lanes):
    return _forward(lanes, x, theta, lam)


_expvals.defvjp(lambda x, theta, lam, lanes: (_forward(lanes, x, theta, lam), (x, theta, lam)),
                lambda lanes, res, ct: _backward(lanes, *res, ct))


def expvals(x, theta, lam, *, entangler="cz", lanes=None):
    """<Z_i> [B, n] for x [B, n]; the contract of heisenberg.expvals. lanes: samples per program,
    a power of two (default MAX_LANES, read at trace time)."""
    x, theta, lam = H.checked_inputs(x, theta, lam, entangler)
    return _expvals(x, theta, lam, MAX_LANES if lanes is None else lanes)
