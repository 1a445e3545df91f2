"""The Heisenberg closed form == PennyLane default.qubit == full state vector (float64) and == the
light cone at 244 qubits; heisenberg_fused's Pallas kernels (Pallas' interpreter on a CPU) ==
XLA's autodiff of the same formula, in float64 and, vmapped as a sweep runs them, in float32."""

import collections
import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qdrl_jax import quantum as Q
from qdrl_jax.quantum import heisenberg as H
from qdrl_jax.quantum import heisenberg_fused as F

from pennylane_reference import our_grads, ours, pl_grads, pl_values, x64
from pennylane_reference import random_inputs as _random_inputs


def random_inputs(n, L, batch=3, seed=0):
    return _random_inputs(np.random.default_rng(9000 + 100 * n + L + seed), n, L, batch)


@functools.lru_cache(maxsize=None)
def value_and_vjp(method, **kw):
    """Jitted (x, theta, lam, ct) -> <Z_i> [B, n] and its VJP (dx, dtheta, dlam) at ct [B, n]: one
    program per method, shared by the tests below wherever their shapes agree. kw (lanes) goes to
    heisenberg_fused.expvals directly."""
    f = functools.partial(F.expvals, **kw) if kw else functools.partial(Q.expvals, method=method)

    def run(x, theta, lam, ct):
        out, vjp = jax.vjp(f, x, theta, lam)
        return out, vjp(ct)

    return jax.jit(run)


def closed_form_grads(theta, lam, x, c):
    """our_grads(..., method="heisenberg"), as value_and_vjp's program: gradients of sum_{b,i}
    c_i <Z_i>(x_b) w.r.t. (theta, lam, x)."""
    with x64():
        _, (dx, dtheta, dlam) = value_and_vjp("heisenberg")(x, theta, lam, np.broadcast_to(c, x.shape))
    return dtheta, dlam, dx


@pytest.mark.parametrize("L", [1, 2])
@pytest.mark.parametrize("n", [5, 7, 9, 12, 17])
def test_values_match_reference(n, L):
    theta, lam, x, _ = random_inputs(n, L)
    ref = ours(theta, lam, x, method="statevector") if n > 12 else pl_values(theta, lam, x)
    np.testing.assert_allclose(ours(theta, lam, x, method="heisenberg"), ref, atol=1e-5)


# batch 3 at n < 12: the shapes of test_fused_kernels_equal_xla_autodiff, which reuses the program
@pytest.mark.parametrize("n,L", [(5, 2), (7, 1), (12, 2), (17, 2)])
def test_grads_match_reference(n, L):
    theta, lam, x, c = random_inputs(n, L, batch=3 if n < 12 else 2 if n == 12 else 1)
    refs = our_grads(theta, lam, x, c, method="statevector") if n > 12 else pl_grads(theta, lam, x, c)
    for g, r in zip(closed_form_grads(theta, lam, x, c), refs):
        np.testing.assert_allclose(g, r, atol=1e-4)


@pytest.mark.parametrize("n,L", [(5, 2), (7, 1)])
def test_fused_kernels_equal_xla_autodiff(n, L):
    # float64: the kernels' values and hand-placed VJP against XLA's autodiff of the same formula,
    # at a random cotangent per (sample, qubit). 2 samples a program, so 3 samples take two programs
    # per cone, half the second padding. (5, 2): n = 2L+1, every window the whole ring; (7, 1):
    # cones inside the ring and across its wrap (at L=2: the float32 test's n=17).
    theta, lam, x, _ = random_inputs(n, L)
    ct = np.random.default_rng(n + L).normal(size=x.shape)
    with x64():
        got = value_and_vjp("heisenberg_fused", lanes=2)(x, theta, lam, ct)
        ref = value_and_vjp("heisenberg")(x, theta, lam, ct)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
        np.testing.assert_allclose(a, b, atol=1e-12)


def test_float32_vmapped_like_a_sweep():
    # the dtype the GPU runs, batched as a sweep batches it (vmap over members, each with its own x
    # and theta; lam shared here, so the kernels also see an operand without the member axis):
    # both closed forms against the float64 state vector, the fused kernels' values and VJP
    # against XLA's float32 autodiff
    n, L, members = 17, 2, 3
    inputs = [random_inputs(n, L, batch=5, seed=s) for s in range(members)]
    theta, x = (np.stack([m[k] for m in inputs]) for k in (0, 2))
    lam = inputs[0][1]
    ct = np.random.default_rng(1).normal(size=x.shape)
    with x64():
        exact = jax.jit(jax.vmap(lambda xx, t: Q.expvals(xx, t, lam, method="statevector")))(x, theta)
    args = [jnp.asarray(a, jnp.float32) for a in (x, theta, lam, ct)]
    got, ref = (jax.jit(jax.vmap(value_and_vjp(m), (0, 0, None, 0)))(*args) for m in ("heisenberg_fused", "heisenberg"))
    for out in (got, ref):
        assert out[0].dtype == jnp.float32 and out[1][2].shape == (members,) + lam.shape
        np.testing.assert_allclose(out[0], exact, atol=1e-5)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
        np.testing.assert_allclose(a, b, atol=2e-5)


def test_244_qubits_match_light_cone():
    n, L = 244, 2
    theta, lam, x, _ = random_inputs(n, L, batch=2)
    ct = np.random.default_rng(2).normal(size=x.shape)
    with x64():
        got, ref = (value_and_vjp(m)(x, theta, lam, ct) for m in ("heisenberg", "lightcone"))
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
        np.testing.assert_allclose(a, b, atol=1e-10)


def test_cz_conjugation_table():
    # CZ path on 3 bits: X in the middle picks up Z on both neighbours; Z commutes; an edge
    # X (bit 0) gets Z only on bit 1; X X on a lone CZ edge becomes Y Y (XZ.ZX = (-iY)(iY))
    assert H._conjugated((0, 1, 0)) == (1.0, (3, 1, 3))
    assert H._conjugated((0, 3, 0)) == (1.0, (0, 3, 0))
    assert H._conjugated((1, 0, 0)) == (1.0, (1, 3, 0))
    assert H._conjugated((1, 1)) == (1.0, (2, 2))


@pytest.mark.parametrize("method", ["heisenberg", "heisenberg_fused"])
def test_rejections(method):
    t, l, x = jnp.zeros((4, 9, 3)), jnp.zeros((3, 9)), jnp.zeros((1, 9))
    with pytest.raises(ValueError, match="L <= 2"):
        Q.expvals(x, t, l, method=method)
    t, l, x = jnp.zeros((3, 4, 3)), jnp.zeros((2, 4)), jnp.zeros((1, 4))
    with pytest.raises(ValueError, match="2L\\+1 <= n"):
        Q.expvals(x, t, l, method=method)
    t, l, x = jnp.zeros((3, 9, 3)), jnp.zeros((2, 9)), jnp.zeros((1, 9))
    with pytest.raises(ValueError, match="CZ"):
        Q.expvals(x, t, l, method=method, entangler="cnot")
    if method == "heisenberg_fused":
        with pytest.raises(ValueError, match="power of two"):
            F.expvals(x, t, l, lanes=3)


def test_fused_kernels_lower_to_triton_leaving_xla_one_reduction(monkeypatch):
    """Without a GPU, CI can still check that every op of the closed form and of its VJP has a
    Triton lowering rule, and the point of heisenberg_fused: in the program XLA gets for a GPU, the
    forward is one kernel and free reshapes; forward+backward is two kernels, one reduction (the sum
    over the backward kernel's 2L+1 rows) and slices of it, which fuse into their consumers."""
    monkeypatch.setattr(F, "_interpret", lambda: False)
    theta, lam, x, c = (jnp.asarray(a, jnp.float32) for a in random_inputs(9, 2, batch=4))
    f = lambda t, l, xx: F.expvals(xx, t, l)  # noqa: E731
    g = jax.grad(lambda t, l, xx: jnp.sum(f(t, l, xx) * c), argnums=(0, 1, 2))
    fwd, bwd = (jax.jit(fn).trace(theta, lam, x).lower(lowering_platforms=("cuda",)).as_text() for fn in (f, g))
    assert fwd.count("__gpu$xla.gpu.triton") == 1 and bwd.count("__gpu$xla.gpu.triton") == 2
    ops = [collections.Counter(re.findall(r"= stablehlo\.(\w+)", text)) for text in (fwd, bwd)]
    assert set(ops[0]) == {"reshape", "custom_call"}
    assert ops[1]["reduce"] == 1 and set(ops[1]) <= {"reshape", "custom_call", "reduce", "slice", "constant",
                                                     "broadcast_in_dim", "multiply"}  # c's broadcast and multiply
