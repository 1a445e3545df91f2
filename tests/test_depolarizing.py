"""--depolarizing: gate noise on the actor's circuit (quantum.depolarizing) against PennyLane's
default.mixed with the same channels (pennylane_reference.pl_noisy_circuit), float64.

default.mixed applies every channel as numpy einsums on the whole density matrix, so the
circuits stay at 7 qubits or fewer with one or two samples: n = 7, L = 2 is the smallest ring
where the pair cones (2L+2 = 6 qubits), and so the single cones too, are strict sub-windows.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qdrl_jax import networks, sac
from qdrl_jax import quantum as Q
from qdrl_jax.config import Config
from qdrl_jax.quantum import depolarizing as dp
from qdrl_jax.validate import circuit_method

from pennylane_reference import pl_noisy_grads, pl_noisy_values, pl_values, random_inputs, x64

P = 0.05


def inputs(n, L, batch, seed=0):
    return random_inputs(np.random.default_rng(9000 + 100 * n + L + seed), n, L, batch)


def ours(theta, lam, x, p, **kw):
    with x64():
        return np.asarray(Q.expvals(jnp.asarray(x), jnp.asarray(theta), jnp.asarray(lam), depolarizing=p, **kw))


@pytest.mark.parametrize("n,L,entangler,readout", [
    (7, 2, "cz", "zz"),  # single and pair cones strictly inside the ring, wrapping past qubit 0
    (5, 1, "cz", "zz"),  # the same at L = 1
    (6, 2, "cz", "zz"),  # n = 2L+2: the pair window is every qubit, a path all the same
    (3, 1, "cz", "zz"),  # a cone is the whole ring, with its wrap edge (0, 2)
    (2, 1, "cz", "zz"),  # n = 2: one CZ, one pair
    (5, 2, "none", "zz"),  # no ring: each qubit alone
    (3, 0, "cz", "zz"),  # no layer: the final RX RY only
])
def test_values_match_pennylane_default_mixed(n, L, entangler, readout):
    theta, lam, x, _ = inputs(n, L, batch=1 if n > 5 else 2)
    want = pl_noisy_values(theta, lam, x, P, entangler, readout)
    np.testing.assert_allclose(ours(theta, lam, x, P, entangler=entangler, readout=readout), want, atol=1e-6)
    assert np.abs(want - pl_values(theta, lam, x, entangler, readout)).max() > 1e-3  # the channels act


@pytest.mark.parametrize("n,L", [(5, 1), (4, 2)])  # cones inside the ring; a cone that is the whole ring
def test_gradients_match_pennylane(n, L):
    theta, lam, x, _ = inputs(n, L, batch=1)
    c = np.random.default_rng(n).normal(size=Q.readout_size(n, "zz"))
    want = pl_noisy_grads(theta, lam, x[0], c, P, "cz", "zz")
    with x64():
        f = lambda t, l, xx: jnp.sum(Q.expvals(xx, t, l, readout="zz", depolarizing=P) * c)  # noqa: E731
        got = jax.jit(jax.grad(f, argnums=(0, 1, 2)))(jnp.asarray(theta), jnp.asarray(lam), jnp.asarray(x[0]))
    for g, r in zip(got, want):
        np.testing.assert_allclose(np.asarray(g), r, atol=1e-6)


@pytest.mark.parametrize("n,L,readout", [(9, 2, "zz"), (8, 3, "z"), (4, 2, "zz")])
def test_zero_noise_is_the_noiseless_circuit(n, L, readout):
    """p = 0 through the density-matrix code equals the noiseless light cone (its own algebra, so a
    check of the Pauli-basis simulation itself); through expvals it is the noiseless program."""
    theta, lam, x, _ = inputs(n, L, batch=2)
    with x64():
        args = [jnp.asarray(a) for a in (x, theta, lam)]
        noiseless = np.asarray(Q.expvals(*args, method="lightcone", readout=readout))
        dm = np.asarray(jax.jit(lambda *a: dp.expvals(*a, 0.0, readout=readout))(*args))
        np.testing.assert_allclose(dm, noiseless, atol=1e-12)
        if n == 9:
            np.testing.assert_array_equal(
                np.asarray(Q.expvals(*args, method="lightcone", readout=readout, depolarizing=0.0)), noiseless)


def _noisy(theta, lam, x):
    return Q.expvals(x, theta, lam, readout="zz", depolarizing=P)  # auto: the noisy light cone


@jax.jit
def values_and_grads(theta, lam, x, c):
    """Noisy expectations [B, n + pairs] and the gradients of sum_{b,k} c_k <O_k> w.r.t. (theta, lam, x)."""
    return _noisy(theta, lam, x), jax.grad(lambda *a: jnp.sum(_noisy(*a) * c), argnums=(0, 1, 2))(theta, lam, x)


@pytest.mark.parametrize("n", [9, 4])  # cones inside the ring; a cone that is the whole ring
def test_float32_gradients_and_vmap(n):
    """float32 values and gradients against float64, whose gradients are checked by central
    differences (n = 9: beyond what default.mixed does quickly); vmap over samples. XLA:CPU has
    miscompiled a float32 form of the Pauli-basis rotation under jit that float64 did not show."""
    L = 2
    theta, lam, x, _ = inputs(n, L, batch=3)
    rng = np.random.default_rng(3)
    c = rng.normal(size=Q.readout_size(n, "zz"))
    with x64():
        args = [theta, lam, x, c]
        want, want_grads = values_and_grads(*args)
        want, want_grads = np.asarray(want), [np.asarray(g) for g in want_grads]
        if n > 5:
            eps = 1e-5
            for k in range(3):
                d = rng.normal(size=args[k].shape)  # a random direction
                plus, minus = list(args), list(args)
                plus[k], minus[k] = args[k] + eps * d, args[k] - eps * d
                fd = np.sum((np.asarray(values_and_grads(*plus)[0]) - np.asarray(values_and_grads(*minus)[0])) * c)
                np.testing.assert_allclose(np.sum(want_grads[k] * d), fd / (2 * eps), rtol=1e-6, atol=1e-8)
    t32, l32, x32, c32 = (jnp.asarray(a, jnp.float32) for a in (theta, lam, x, c))
    out, grads = values_and_grads(t32, l32, x32, c32)
    assert out.dtype == jnp.float32 and out.shape == (3, Q.readout_size(n, "zz"))
    np.testing.assert_allclose(out, want, atol=1e-5)
    for g, r in zip(grads, want_grads):
        np.testing.assert_allclose(g, r, atol=1e-4)
    if n > 5:
        vm = jax.jit(jax.vmap(lambda xx: Q.expvals(xx, t32, l32, readout="zz", depolarizing=P)))(x32[:, None])
        np.testing.assert_allclose(vm[:, 0], out, atol=1e-6)
    assert Q.select_method(n, L, "cz", "cpu", depolarizing=P) == "lightcone"
    assert circuit_method(Config(env="walker2d", quantum=True, depolarizing=P), n) == "lightcone"
    with pytest.raises(ValueError, match="density-matrix light cone"):
        Q.expvals(x32, t32, l32, method="heisenberg", depolarizing=P)


def test_actor_circuit_composes_gate_noise_with_readout_error():
    """networks.Circuit: depolarizing inside the circuit, then the readout's bit flips; sac builds
    the actor with the config's noise, and its parameters are those of the noiseless actor."""
    n, L = 4, 2
    x = jnp.asarray(np.random.default_rng(2).normal(size=(3, n)), jnp.float32)
    layer = networks.Circuit(n, L, readout_error=0.1, depolarizing=P)
    params = layer.init(jax.random.PRNGKey(0), x)
    c = params["params"]
    want = 0.8 * Q.expvals(jnp.tanh(x), networks.full_theta(c["theta"], c["theta_final"]), c["lam"], depolarizing=P)
    np.testing.assert_allclose(layer.apply(params, x), want, atol=1e-6)
    shapes = lambda tree: jax.tree_util.tree_map(lambda a: a.shape, tree)  # noqa: E731
    assert shapes(params) == shapes(jax.eval_shape(networks.Circuit(n, L).init, jax.random.PRNGKey(0), x))
    actor, _ = sac.build_networks(Config(env="point", quantum=True, depolarizing=P), 4, 2)
    assert actor.depolarizing == P
