"""An elementwise map over stacked rows as one Pallas kernel per pass, forward and backward.

Why: heisenberg.py's closed form is a few hundred scalar operations per (sample, qubit). XLA
fuses such a graph into however many kernels its heuristics choose, and at SAC's batch sizes
every kernel costs microseconds of launch latency. Here the whole map is one kernel, and its
VJP another (jax.vjp of the same function, traced inside the kernel body), whatever its size.

    f = stacked_map(fn)   # fn(tuple of rows, ...) -> tuple of rows, elementwise with broadcasting
    out = f(stack_a, stack_b, ...)   # each stack [rows, ...]; out [outputs, *broadcast shape]

Each lane of a kernel program is one element of the broadcast shape. Stacks broadcast only along
missing leading axes (e.g. a per-qubit table [K, n] against a batch [A, B, n]); such a stack gets
its cotangent summed over those axes in XLA. On a CPU backend the kernels run in Pallas' interpreter (tests); on a GPU through Triton.
"""

import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plt

LANES = 128  # elements per kernel program


def _interpret():
    return jax.default_backend() == "cpu"


def _pow2(k):
    return 1 << max(0, (k - 1).bit_length())


def _lanes_layout(stacks):
    shape = jnp.broadcast_shapes(*(s.shape[1:] for s in stacks))
    if any(s.shape[1:] != shape[len(shape) + 1 - s.ndim:] for s in stacks):
        raise ValueError(f"stacks may broadcast only along missing leading axes, got {[s.shape for s in stacks]}")
    size = math.prod(shape)
    return shape, size, size + (-size) % LANES


def _flatten(s, shape, size, padded):
    """[rows, ...] -> [rows padded to a power of two, lanes]: Triton wants power-of-two blocks."""
    s = s.reshape(s.shape[:1] + (1,) * (len(shape) + 1 - s.ndim) + s.shape[1:])  # rows align right
    flat = jnp.broadcast_to(s, s.shape[:1] + shape).reshape(s.shape[0], size)
    return jnp.pad(flat, ((0, _pow2(s.shape[0]) - s.shape[0]), (0, padded - size)))


def _rows(ref, count):
    return tuple(ref[k, :] for k in range(count))


def _store(ref, values):
    for k, v in enumerate(values):
        ref[k, :] = v
    for k in range(len(values), ref.shape[0]):  # padding rows
        ref[k, :] = jnp.zeros_like(values[0])


def _call(kernel, inputs, out_rows, padded, dtype):
    spec = lambda r: pl.BlockSpec((r, LANES), lambda i: (0, i))  # noqa: E731
    out_shape = [jax.ShapeDtypeStruct((r, padded), dtype) for r in out_rows]
    return pl.pallas_call(kernel, grid=(padded // LANES,), out_shape=out_shape,
                          in_specs=[spec(x.shape[0]) for x in inputs], out_specs=[spec(r) for r in out_rows],
                          compiler_params=plt.CompilerParams(num_warps=LANES // 32),
                          interpret=_interpret())(*inputs)


def stacked_map(fn):
    """fn lifted to stacked arrays, run as a Pallas kernel with a Pallas-kernel VJP."""

    def n_outputs(counts, dtype):
        rows = [tuple(jax.ShapeDtypeStruct((LANES,), dtype) for _ in range(c)) for c in counts]
        return len(jax.eval_shape(lambda *r: fn(*r), *rows))

    @jax.custom_vjp
    def f(*stacks):
        return _forward(stacks)[0]

    def _forward(stacks):
        shape, size, padded = _lanes_layout(stacks)
        counts = [s.shape[0] for s in stacks]
        dtype = jnp.result_type(*stacks)
        n_out = n_outputs(counts, dtype)

        def kernel(*refs):
            _store(refs[-1], fn(*(_rows(r, c) for r, c in zip(refs, counts))))

        flat = [_flatten(s.astype(dtype), shape, size, padded) for s in stacks]
        (out,) = _call(kernel, flat, [_pow2(n_out)], padded, dtype)
        return out[:n_out, :size].reshape((n_out,) + shape), flat

    def fwd(*stacks):
        out, flat = _forward(stacks)
        return out, (stacks, flat)

    def bwd(res, ct):
        stacks, flat = res
        shape, size, padded = _lanes_layout(stacks)
        counts = [s.shape[0] for s in stacks]
        n_out = ct.shape[0]

        def kernel(*refs):
            ins, ct_ref, outs = refs[:len(counts)], refs[len(counts)], refs[len(counts) + 1:]
            rows = [_rows(r, c) for r, c in zip(ins, counts)]
            grads = jax.vjp(lambda *r: fn(*r), *rows)[1](_rows(ct_ref, n_out))
            for ref, g in zip(outs, grads):
                _store(ref, g)

        ct_flat = _flatten(ct.astype(flat[0].dtype), shape, size, padded)
        grads = _call(kernel, flat + [ct_flat], [f.shape[0] for f in flat], padded, flat[0].dtype)
        out = []
        for g, s in zip(grads, stacks):
            g = g[:s.shape[0], :size].reshape((s.shape[0],) + shape)
            lead = len(shape) + 1 - s.ndim  # the leading axes a row was broadcast along
            out.append((g.sum(axis=tuple(range(1, 1 + lead))) if lead else g).astype(s.dtype))
        return tuple(out)

    f.defvjp(fwd, bwd)
    return f
