"""Light-cone simulator == full state vector == PennyLane default.qubit (float64).

Covers windows strictly inside the ring (cones wrap around qubit 0), n = 2L+1 (the window is
every qubit but the wrap edge cancels), n < 2L+1 (cone = whole ring), and 244 qubits, where
no full state vector exists: there each <Z_i> is checked against a 12-qubit ring that carries
a copy of i's window, and the gradient support is checked to be exactly the window.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qdrl_jax import quantum as Q
from qdrl_jax.quantum import lightcone as lc

from pennylane_reference import our_grads, ours, pl_grads, pl_values, x64
from pennylane_reference import random_inputs as _random_inputs


def random_inputs(n, L, batch=3, seed=0):
    return _random_inputs(np.random.default_rng(7000 + 100 * n + L + seed), n, L, batch)


def values(method, theta, lam, x):
    return pl_values(theta, lam, x) if method == "pennylane" else ours(theta, lam, x, method=method)


def grads(method, theta, lam, x, c):
    """Gradients of sum_{b,i} c_i <Z_i>(x_b) w.r.t. (theta, lam, x)."""
    return pl_grads(theta, lam, x, c) if method == "pennylane" else our_grads(theta, lam, x, c, method=method)


@pytest.mark.parametrize("L", [1, 2, 3, 4])
@pytest.mark.parametrize("n", [5, 7, 9, 12, 17])
def test_values_match_reference(n, L):
    # PennyLane at 17 qubits is slow; the state vector is itself checked against it up to 12
    ref = "statevector" if n > 12 else "pennylane"
    theta, lam, x, _ = random_inputs(n, L)
    np.testing.assert_allclose(values("lightcone", theta, lam, x), values(ref, theta, lam, x), atol=1e-5)


@pytest.mark.parametrize("n,L", [(5, 2), (7, 3), (9, 4), (12, 1), (17, 2)])
def test_grads_match_reference(n, L):
    ref = "statevector" if n > 12 else "pennylane"
    theta, lam, x, c = random_inputs(n, L, batch=1 if n > 12 else 2)
    for g, r in zip(grads("lightcone", theta, lam, x, c), grads(ref, theta, lam, x, c)):
        np.testing.assert_allclose(g, r, atol=1e-4)


def test_float32_and_vmap():
    n, L = 17, 2
    theta, lam, x, _ = random_inputs(n, L, batch=4)
    ref = values("statevector", theta, lam, x)
    t32, l32, x32 = (jnp.asarray(np.float32(a)) for a in (theta, lam, x))
    out = jax.jit(functools.partial(Q.expvals, method="lightcone"))(x32, t32, l32)
    assert out.dtype == jnp.float32
    np.testing.assert_allclose(out, ref, atol=1e-5)
    vm = jax.jit(jax.vmap(functools.partial(Q.expvals, method="lightcone"), in_axes=(0, None, None)))(x32, t32, l32)
    np.testing.assert_allclose(vm, out, atol=1e-6)


def test_group_sizes_agree():
    theta, lam, x, _ = random_inputs(11, 3)
    with x64():
        outs = [jax.jit(functools.partial(lc.expvals, group=g))(x, theta, lam) for g in (1, 2, 3)]
    for o in outs[1:]:
        np.testing.assert_allclose(o, outs[0], atol=1e-12)


@pytest.mark.parametrize("L", [2, 3])
def test_244_qubits_match_window_copy_on_small_ring(L):
    # Z_i of the 244-ring depends only on qubits i-L..i+L; a 12-ring holding the same window
    # around its qubit 5 (other qubits random) must give the same value via the full state.
    n, m, j0 = 244, 12, 5
    theta, lam, x, _ = random_inputs(n, L, batch=2)
    with x64():
        big = np.asarray(jax.jit(functools.partial(Q.expvals, method="lightcone"))(x, theta, lam))
    cones = [0, 1, 2, 120, 242, 243]
    ts, ls, xs = [], [], []
    for i in cones:
        win = (i + np.arange(-L, L + 1)) % n
        t, lm, xx = random_inputs(m, L, batch=2, seed=i + 1)[:3]
        t[:, j0 - L: j0 + L + 1], lm[:, j0 - L: j0 + L + 1] = theta[:, win], lam[:, win]
        xx[:, j0 - L: j0 + L + 1] = x[:, win]
        ts.append(t), ls.append(lm), xs.append(xx)
    with x64():
        small = jax.jit(jax.vmap(functools.partial(Q.expvals, method="statevector")))(
            np.stack(xs), np.stack(ts), np.stack(ls))
    np.testing.assert_allclose(big[:, cones], np.asarray(small)[:, :, j0].T, atol=1e-10)


def test_244_qubits_gradient_support_is_the_window():
    n, L = 244, 2
    theta, lam, x, _ = (jnp.asarray(a, jnp.float32) for a in random_inputs(n, L, batch=1))
    jx, jt = jax.jit(jax.jacrev(lambda xx, t: Q.expvals(xx, t, lam, method="lightcone")[0], argnums=(0, 1)))(x, theta)
    jx, jt = np.asarray(jx)[:, 0, :], np.abs(np.asarray(jt)).sum((1, 3))  # [i, qubit]
    dist = np.abs(np.arange(n)[:, None] - np.arange(n)[None, :])
    dist = np.minimum(dist, n - dist)
    # theta reaches Z_i from distance <= L (U_0 spans the window); x only from distance <= L-1,
    # since its encodings sit in U_j (j >= 1), which the cone drops at distance L
    assert np.all(jt[dist > L] == 0) and np.all(jt[dist <= L] > 0)
    assert np.all(jx[dist >= L] == 0) and np.all(jx[dist < L] != 0)


@pytest.mark.parametrize("n,L", [(2, 1), (5, 2), (6, 3)])
def test_no_entangler_matches_pennylane_and_the_statevector(n, L):
    """entangler "none", the no-entanglement control: n independent qubits, through the light cone
    (each cone one qubit) and the state vector, against PennyLane without the ring."""
    theta, lam, x, c = random_inputs(n, L)
    want = pl_values(theta, lam, x, "none")
    for method in ("lightcone", "statevector", "auto"):
        np.testing.assert_allclose(ours(theta, lam, x, method=method, entangler="none"), want, atol=1e-5)
    for g, r in zip(our_grads(theta, lam, x, c, method="lightcone", entangler="none"), pl_grads(theta, lam, x, c, "none")):
        np.testing.assert_allclose(g, r, atol=1e-4)
    with pytest.raises(ValueError, match="CZ"):
        ours(theta, lam, x, method="heisenberg", entangler="none")


@pytest.mark.parametrize("n,L,entangler", [(7, 2, "cz"), (6, 2, "cz"), (8, 3, "cz"), (5, 2, "cz"), (3, 1, "cz"),
                                         (2, 0, "cz"), (2, 1, "cz"), (5, 2, "none")])
def test_pair_readout_matches_pennylane(n, L, entangler):
    """readout "zz": <Z_i> then <Z_i Z_i+1> around the ring, from pair cones 2L+2 wide (the whole
    ring at n = 2L+2, the state vector beyond), against PennyLane's Z@Z expectations."""
    theta, lam, x, _ = random_inputs(n, L)
    c = np.random.default_rng(n + L).normal(size=Q.readout_size(n, "zz"))
    want = pl_values(theta, lam, x, entangler, "zz")
    assert want.shape == (x.shape[0], Q.readout_size(n, "zz")) == (x.shape[0], n + (1 if n == 2 else n))
    for method in ("lightcone", "statevector", "auto"):
        np.testing.assert_allclose(ours(theta, lam, x, method=method, entangler=entangler, readout="zz"), want,
                                   atol=1e-5)
    for g, r in zip(our_grads(theta, lam, x, c, method="lightcone", entangler=entangler, readout="zz"),
                    pl_grads(theta, lam, x, c, entangler, "zz")):
        np.testing.assert_allclose(g, r, atol=1e-4)
    with pytest.raises(ValueError, match="reads <Z_i> only"):
        ours(theta, lam, x, method="heisenberg", readout="zz")


def test_cnot_is_rejected_and_auto_selection():
    t, l, x = jnp.zeros((3, 9, 3)), jnp.zeros((2, 9)), jnp.zeros((1, 9))
    with pytest.raises(ValueError, match="CZ"):
        Q.expvals(x, t, l, method="lightcone", entangler="cnot")
    for backend in ("cpu", "gpu", "tpu"):
        closed = Q.AUTO_CLOSED_FORM.get(backend, "lightcone")
        assert Q.select_method(17, 2, "cz", backend) == closed
        assert Q.select_method(6, 2, "cz", backend) == closed
        assert Q.select_method(244, 2, "cz", backend) == closed
        assert Q.select_method(17, 3, "cz", backend) == "lightcone"  # no closed form beyond 2 layers
        assert Q.select_method(5, 2, "cz", backend) == "statevector"  # 2L+1 = n: one full state is cheaper
        assert Q.select_method(17, 2, "cnot", backend) == "statevector"
        assert Q.select_method(17, 2, "none", backend) == "lightcone"  # no ring: each cone one qubit
        assert Q.select_method(17, 2, "cz", backend, readout="zz") == "lightcone"  # closed forms read Z only
        assert Q.select_method(30, 15, "cz", backend) == "statevector"  # too big: expvals raises, not select
    assert Q.select_method(17, 2, "cz", "cpu") == "heisenberg"
    assert Q.select_method(17, 2, "cz", "gpu") == "heisenberg_fused"  # both measured fastest, exact there
    assert Q.select_method(17, 2, "cz", "tpu") == "lightcone"  # no closed form checked on it
    with pytest.raises(ValueError, match="entangler"):
        Q.select_method(9, 2, "iswap")
    n = Q.MAX_STATEVECTOR_QUBITS + 1
    with pytest.raises(ValueError, match="qubits"):
        Q.expvals(jnp.zeros((1, n)), jnp.zeros((12, n, 3)), jnp.zeros((11, n)))
