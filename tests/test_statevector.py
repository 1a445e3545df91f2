"""Fused state-vector simulator vs PennyLane default.qubit (float64, autograd interface).

float64 runs use the jax.enable_x64 context manager only around the computation, so other
test modules in the same process keep float32 defaults.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qdrl_jax import quantum as Q
from qdrl_jax.quantum import statevector as sv

from gate_by_gate import expvals_gate_by_gate
from pennylane_reference import our_grads, ours, pl_grads, pl_values, x64
from pennylane_reference import random_inputs as _random_inputs


def random_inputs(n, L, batch=3, seed=0):
    return _random_inputs(np.random.default_rng(1000 * n + 10 * L + seed), n, L, batch)


@pytest.mark.parametrize("L", [1, 2, 3])
@pytest.mark.parametrize("n", [1, 2, 3, 5, 8, 12])
def test_values_match_pennylane(n, L):
    theta, lam, x, _ = random_inputs(n, L)
    np.testing.assert_allclose(ours(theta, lam, x, method="statevector"), pl_values(theta, lam, x), atol=1e-5)


@pytest.mark.parametrize("n,L", [(2, 1), (3, 3), (8, 2)])
def test_grads_match_pennylane(n, L):
    theta, lam, x, c = random_inputs(n, L, batch=2)
    for g, r in zip(our_grads(theta, lam, x, c, method="statevector"), pl_grads(theta, lam, x, c)):
        np.testing.assert_allclose(g, r, atol=1e-4)


@pytest.mark.parametrize("n", [3, 5])
def test_cnot_ring_matches_pennylane(n):
    theta, lam, x, c = random_inputs(n, 2)
    np.testing.assert_allclose(ours(theta, lam, x, method="statevector", entangler="cnot"),
                               pl_values(theta, lam, x, "cnot"), atol=1e-5)
    if n == 5:
        for g, r in zip(our_grads(theta, lam, x, c, method="statevector", entangler="cnot"),
                        pl_grads(theta, lam, x, c, "cnot")):
            np.testing.assert_allclose(g, r, atol=1e-4)


@pytest.mark.parametrize("n,L", [(5, 2), (8, 3), (12, 2)])
def test_float32_path(n, L):
    theta, lam, x, _ = random_inputs(n, L)
    out = jax.jit(Q.expvals)(jnp.asarray(x, jnp.float32), jnp.asarray(theta, jnp.float32), jnp.asarray(lam, jnp.float32))
    assert out.dtype == jnp.float32
    # the reference sees the same float32-rounded inputs
    r = pl_values(*(np.asarray(np.float32(a), np.float64) for a in (theta, lam, x)))
    np.testing.assert_allclose(np.asarray(out), r, atol=1e-5)


def test_float64_in_gives_float64_out():
    theta, lam, x, _ = random_inputs(3, 1)
    with x64():
        assert jax.jit(Q.expvals)(jnp.asarray(x), jnp.asarray(theta), jnp.asarray(lam)).dtype == jnp.float64


def test_batch_shapes_jit_vmap_eager():
    n, L = 3, 1
    theta, lam, x, _ = (jnp.asarray(a, jnp.float32) for a in random_inputs(n, L, batch=6))
    flat = jax.jit(Q.expvals)(x, theta, lam)
    assert flat.shape == (6, n)
    np.testing.assert_allclose(jax.jit(Q.expvals)(x.reshape(2, 3, n), theta, lam), flat.reshape(2, 3, n), atol=1e-6)
    single = jax.jit(Q.expvals)(x[4], theta, lam)
    assert single.shape == (n,)
    np.testing.assert_allclose(single, flat[4], atol=1e-6)
    vm = jax.jit(jax.vmap(Q.expvals, in_axes=(0, None, None)))(x, theta, lam)
    np.testing.assert_allclose(vm, flat, atol=1e-6)
    np.testing.assert_allclose(Q.expvals(x[:2], theta, lam), flat[:2], atol=1e-6)  # eager
    # vmap over parameters too (e.g. an ensemble of critics)
    vp = jax.jit(jax.vmap(Q.expvals, in_axes=(None, 0, 0)))(x, jnp.stack([theta, theta]), jnp.stack([lam, lam]))
    np.testing.assert_allclose(vp[1], flat, atol=1e-6)


@pytest.mark.parametrize("entangler", ["cz", "cnot"])
def test_fused_variants_match_gate_by_gate(entangler):
    # chunk sizes 1, 2 exercise the fallback diagonal pass, 3 mixed-layer chunks; PennyLane
    # tests cover the default plan
    n, L = 4, 2
    theta, lam, x, _ = random_inputs(n, L)
    with x64():
        ref = jax.jit(functools.partial(expvals_gate_by_gate, entangler=entangler))(x, theta, lam)
        for chunk in (1, 2, 3):
            got = jax.jit(functools.partial(sv.expvals, entangler=entangler, chunk=chunk))(x, theta, lam)
            np.testing.assert_allclose(got, ref, atol=1e-12)


def test_remat_gives_same_gradients():
    n, L = 4, 2  # chunk=2: 4 chunks in 2 checkpointed segments
    theta, lam, x, c = random_inputs(n, L)
    with x64():
        grads = []
        for remat in (False, True):
            f = lambda t, l, xx: jnp.sum(sv.expvals(xx, t, l, chunk=2, remat=remat) * c)
            grads.append(jax.jit(jax.grad(f, argnums=(0, 1, 2)))(theta, lam, x))
    for a, b in zip(*grads):
        np.testing.assert_allclose(a, b, atol=1e-12)


def test_every_cz_edge_folds_into_chunks():
    # the performance claim: with the default chunk size no ring costs a separate pass
    for n in range(4, sv.MAX_STATEVECTOR_QUBITS + 1):
        for L in range(1, 9):
            assert all(op[0] == "chunk" for op in sv._plan(n, L, sv.DEFAULT_CHUNK, "cz")), (n, L)


def test_api_helpers_and_errors():
    assert Q.param_shapes(7, 2) == dict(theta=(3, 7, 3), lam=(2, 7))
    p = Q.init_params(jax.random.PRNGKey(0), 7, 2)
    assert p["theta"].shape == (3, 7, 3) and p["theta"].dtype == jnp.float32
    assert float(p["theta"].min()) >= 0 and float(p["theta"].max()) <= 2 * np.pi
    np.testing.assert_array_equal(p["lam"], np.ones((2, 7)))
    assert Q.MAX_QUBITS >= 256 and Q.MAX_STATEVECTOR_QUBITS >= 17
    assert Q.statevector_bytes(256, 17) > Q.statevector_bytes(256, 17, with_backward=False) >= 256 * 2**17 * 8
    x, t, l = jnp.zeros((2, 3)), jnp.zeros((3, 3, 3)), jnp.zeros((2, 3))
    with pytest.raises(ValueError, match="shape"):
        Q.expvals(jnp.zeros((2, 4)), t, l)
    with pytest.raises(ValueError, match="method"):
        Q.expvals(x, t, l, method="mps")
    with pytest.raises(ValueError, match="entangler"):
        Q.expvals(x, t, l, entangler="iswap")
    n = Q.MAX_STATEVECTOR_QUBITS + 1
    with pytest.raises(ValueError, match="qubits"):
        Q.expvals(jnp.zeros((1, n)), jnp.zeros((2, n, 3)), jnp.zeros((1, n)), method="statevector")
