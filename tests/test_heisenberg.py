"""The Heisenberg closed form == PennyLane default.qubit == full state vector (float64), its
Pallas kernels (two maps, or fused into one kernel each way) == XLA's autodiff of the same
formula, and == the light cone at 244 qubits."""

import collections
import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qdrl_jax import quantum as Q
from qdrl_jax.quantum import heisenberg as H
from qdrl_jax.quantum import heisenberg_fused

from pennylane_reference import our_grads, ours, pl_grads, pl_values, x64
from pennylane_reference import random_inputs as _random_inputs


def random_inputs(n, L, batch=3, seed=0):
    return _random_inputs(np.random.default_rng(9000 + 100 * n + L + seed), n, L, batch)


@pytest.mark.parametrize("L", [1, 2])
@pytest.mark.parametrize("n", [5, 7, 9, 12, 17])
def test_values_match_reference(n, L):
    theta, lam, x, _ = random_inputs(n, L)
    ref = ours(theta, lam, x, method="statevector") if n > 12 else pl_values(theta, lam, x)
    np.testing.assert_allclose(ours(theta, lam, x, method="heisenberg"), ref, atol=1e-5)


@pytest.mark.parametrize("n,L", [(5, 2), (7, 1), (12, 2), (17, 2)])
def test_grads_match_reference(n, L):
    theta, lam, x, c = random_inputs(n, L, batch=1 if n > 12 else 2)
    refs = our_grads(theta, lam, x, c, method="statevector") if n > 12 else pl_grads(theta, lam, x, c)
    for g, r in zip(our_grads(theta, lam, x, c, method="heisenberg"), refs):
        np.testing.assert_allclose(g, r, atol=1e-4)


@pytest.mark.parametrize("impl,n,L", [("pallas", 6, 1), ("pallas", 9, 2)]
                         + [("pallas_fused", n, L) for n, L in [(5, 1), (6, 1), (7, 2), (9, 2), (17, 2)]])
def test_pallas_kernels_equal_xla_autodiff(impl, n, L, monkeypatch):
    # the kernels' hand-placed VJP against XLA's autodiff of the same formula, float64; the fused
    # kernel with 4 samples a program, so 6 samples take two programs per cone, half the second padding
    monkeypatch.setattr(heisenberg_fused, "MAX_LANES", 4)
    theta, lam, x, c = random_inputs(n, L, batch=6 if impl == "pallas_fused" else 4)

    def f(impl, *a):
        return jnp.sum(H.expvals(a[2], a[0], a[1], impl=impl) * c)

    with x64():
        for g, r in zip(jax.jit(jax.grad(functools.partial(f, impl), argnums=(0, 1, 2)))(theta, lam, x),
                        jax.jit(jax.grad(functools.partial(f, "xla"), argnums=(0, 1, 2)))(theta, lam, x)):
            np.testing.assert_allclose(g, r, atol=1e-12)
        np.testing.assert_allclose(H.expvals(x, theta, lam, impl=impl), H.expvals(x, theta, lam, impl="xla"),
                                   atol=1e-12)


def test_244_qubits_match_light_cone():
    n, L = 244, 2
    theta, lam, x, c = random_inputs(n, L, batch=2)
    np.testing.assert_allclose(ours(theta, lam, x, method="heisenberg"), ours(theta, lam, x, method="lightcone"),
                               atol=1e-10)
    for g, r in zip(our_grads(theta, lam, x, c, method="heisenberg"), our_grads(theta, lam, x, c, method="lightcone")):
        np.testing.assert_allclose(g, r, atol=1e-10)


@pytest.mark.parametrize("method", ["heisenberg", "heisenberg_fused"])
def test_float32_jit_and_vmap(method):
    n, L = 17, 2
    theta, lam, x, _ = random_inputs(n, L, batch=4)
    ref = ours(theta, lam, x, method="statevector")
    t32, l32, x32 = (jnp.asarray(np.float32(a)) for a in (theta, lam, x))
    f = functools.partial(Q.expvals, method=method)
    out = jax.jit(f)(x32, t32, l32)
    assert out.dtype == jnp.float32
    np.testing.assert_allclose(out, ref, atol=1e-5)
    vm = jax.jit(jax.vmap(f, in_axes=(0, None, None)))(x32, t32, l32)
    np.testing.assert_allclose(vm, out, atol=1e-6)
    g = jax.jit(jax.vmap(jax.grad(lambda xx: f(xx, t32, l32).sum())))(x32[:, None])
    assert g.shape == (4, 1, n) and np.all(np.isfinite(g))


def test_cz_conjugation_table():
    # CZ path on 3 bits: X in the middle picks up Z on both neighbours; Z commutes; an edge
    # X (bit 0) gets Z only on bit 1; X X on a lone CZ edge becomes Y Y (XZ.ZX = (-iY)(iY))
    assert H._conjugated((0, 1, 0)) == (1.0, (3, 1, 3))
    assert H._conjugated((0, 3, 0)) == (1.0, (0, 3, 0))
    assert H._conjugated((1, 0, 0)) == (1.0, (1, 3, 0))
    assert H._conjugated((1, 1)) == (1.0, (2, 2))


def test_rejections():
    t, l, x = jnp.zeros((4, 9, 3)), jnp.zeros((3, 9)), jnp.zeros((1, 9))
    with pytest.raises(ValueError, match="L <= 2"):
        Q.expvals(x, t, l, method="heisenberg")
    t, l, x = jnp.zeros((3, 4, 3)), jnp.zeros((2, 4)), jnp.zeros((1, 4))
    with pytest.raises(ValueError, match="2L\\+1 <= n"):
        Q.expvals(x, t, l, method="heisenberg")
    t, l, x = jnp.zeros((3, 9, 3)), jnp.zeros((2, 9)), jnp.zeros((1, 9))
    with pytest.raises(ValueError, match="CZ"):
        Q.expvals(x, t, l, method="heisenberg", entangler="cnot")


@pytest.mark.parametrize("impl,kernels", [("pallas", (2, 4)), ("pallas_fused", (1, 2))])
def test_pallas_kernels_lower_to_triton(impl, kernels, monkeypatch):
    """Without a GPU, CI can still check that every op of the closed form and of its VJP has a
    Triton lowering rule: "pallas" is two kernels forward (table, batch) and two more backward,
    "pallas_fused" one and one."""
    from qdrl_jax.quantum import elementwise_kernel

    monkeypatch.setattr(elementwise_kernel, "_interpret", lambda: False)
    theta, lam, x, _ = (jnp.asarray(a, jnp.float32) for a in random_inputs(17, 2, batch=16))
    f = lambda *a: H.expvals(*a, impl=impl)  # noqa: E731
    for fn, k in zip((f, jax.grad(lambda *a: (f(*a) ** 2).sum(), argnums=(0, 1, 2))), kernels):
        hlo = jax.jit(fn).trace(x, theta, lam).lower(lowering_platforms=("cuda",)).as_text()
        assert hlo.count("__gpu$xla.gpu.triton") == k


def test_fused_kernel_leaves_xla_one_op(monkeypatch):
    """The point of "pallas_fused": in the program XLA gets for a GPU, the forward is the kernel
    and free reshapes; the backward adds one reduction (the sum over the kernel's 2L+1 rows) and
    slices of it, which fuse into their consumers. ("pallas": dozens of slices, pads, concats.)"""
    from qdrl_jax.quantum import elementwise_kernel

    monkeypatch.setattr(elementwise_kernel, "_interpret", lambda: False)
    theta, lam, x, c = (jnp.asarray(a, jnp.float32) for a in random_inputs(9, 2, batch=4))
    f = lambda t, l, xx: H.expvals(xx, t, l, impl="pallas_fused")  # noqa: E731
    g = jax.grad(lambda t, l, xx: jnp.sum(f(t, l, xx) * c), argnums=(0, 1, 2))

    def ops(fn):
        text = jax.jit(fn).trace(theta, lam, x).lower(lowering_platforms=("cuda",)).as_text()
        return collections.Counter(re.findall(r"= stablehlo\.(\w+)", text))

    assert set(ops(f)) == {"reshape", "custom_call"}
    bwd = ops(g)  # c's broadcast and multiply make the cotangent
    assert bwd["reduce"] == 1 and set(bwd) <= {"reshape", "custom_call", "reduce", "slice", "constant",
                                               "broadcast_in_dim", "multiply"}


@pytest.mark.parametrize("impl", ["pallas", "pallas_fused"])
def test_pallas_float32_matches_xla(impl):
    # the dtype the GPU runs (Triton there, the interpreter on a CPU)
    theta, lam, x, c = (jnp.asarray(a, jnp.float32) for a in random_inputs(17, 2, batch=8))
    outs = {}
    for i in ("xla", impl):
        f = lambda t, l, xx, i=i: jnp.sum(H.expvals(xx, t, l, impl=i) * c)  # noqa: E731
        outs[i] = (jax.jit(lambda t, l, xx, i=i: H.expvals(xx, t, l, impl=i))(theta, lam, x),
                   *jax.jit(jax.grad(f, argnums=(0, 1, 2)))(theta, lam, x))
    for a, b in zip(outs[impl], outs["xla"]):
        np.testing.assert_allclose(a, b, atol=2e-5)


def test_fused_lanes_is_checked():
    theta, lam, x, _ = (jnp.asarray(a, jnp.float32) for a in random_inputs(9, 2, batch=4))
    with pytest.raises(ValueError, match="power of two"):
        H.expvals(x, theta, lam, impl="pallas_fused", lanes=3)
    with pytest.raises(ValueError, match="pallas_fused"):
        H.expvals(x, theta, lam, impl="xla", lanes=4)
    np.testing.assert_allclose(H.expvals(x, theta, lam, impl="pallas_fused", lanes=2),
                               H.expvals(x, theta, lam, impl="xla"), atol=2e-6)


@pytest.mark.parametrize("impl", ["pallas", "pallas_fused"])
def test_kernels_vmap_over_sweep_members(impl):
    # a sweep vmaps the whole SAC over members, so theta and lam carry a member axis too
    members = [random_inputs(9, 2, batch=5, seed=s) for s in range(3)]
    theta, lam, x, c = (jnp.asarray(np.stack([m[k] for m in members]), jnp.float32) for k in range(4))

    def grads(impl):
        loss = lambda xx, t, l, cc: jnp.sum(H.expvals(xx, t, l, impl=impl) * cc)  # noqa: E731
        return jax.jit(jax.vmap(jax.value_and_grad(loss, argnums=(0, 1, 2))))(x, theta, lam, c)

    (v, g), (v_ref, g_ref) = grads(impl), grads("xla")
    np.testing.assert_allclose(v, v_ref, atol=2e-5)
    for a, b in zip(g, g_ref):
        np.testing.assert_allclose(a, b, atol=2e-5)
