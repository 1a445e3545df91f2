"""The readout as a QPU gives it: bit flips against PennyLane's default.mixed, shots against
their exact distribution and PennyLane's shots (statistical tests with fixed seeds)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pennylane as qml
import pytest

from qdrl_jax import circuit_diagram, networks
from qdrl_jax import quantum as Q
from qdrl_jax.quantum import noise

from pennylane_reference import x64

N, L = 4, 2


def circuit_inputs(seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(0, 2 * np.pi, (L + 1, N, 3)), rng.uniform(-1.5, 1.5, (L, N)), rng.uniform(-1, 1, N)


def pennylane(theta, lam, x, flip=None, pairs=False, **device):
    """<Z_i> of the circuit on PennyLane's default.qubit, or with `flip` on default.mixed with a
    bit-flip channel of that probability on every qubit before the readout: a readout error
    (default.mixed's own readout_prob fails in PennyLane 0.45's measure)."""
    apply = circuit_diagram._gate_applier(N, L, "cz")
    gates = circuit_diagram.gates(N, L, "cz")

    def circuit():
        if flip is None:
            return apply(theta, lam, x)
        for g in gates:  # apply's gates, then the channel, then the readout
            if g.param:
                angle = theta[g.index] if len(g.index) == 3 else lam[g.index] * x[g.index[1]]
                getattr(qml, g.name)(angle, wires=g.wires[0])
            else:
                getattr(qml, g.name)(wires=list(g.wires))
        for q in range(N):
            qml.BitFlip(flip, wires=q)
        singles = [qml.expval(qml.PauliZ(q)) for q in range(N)]
        return tuple(singles + ([qml.expval(qml.PauliZ(q) @ qml.PauliZ((q + 1) % N)) for q in range(N)] if pairs else []))

    name = "default.qubit" if flip is None else "default.mixed"
    return np.array(qml.qnode(qml.device(name, wires=N, **device), interface="autograd")(circuit)(), np.float64)


@pytest.mark.parametrize("p", [0.0, 0.03, 0.2])
@pytest.mark.parametrize("readout", ["z", "zz"])
def test_readout_error_matches_pennylane_default_mixed(p, readout):
    """<Z_i> scale by 1 - 2p, the pairs <Z_i Z_i+1> by (1 - 2p)^2."""
    theta, lam, x = circuit_inputs()
    with x64():
        z = Q.expvals(jnp.asarray(x), jnp.asarray(theta), jnp.asarray(lam), readout=readout)
        ours = np.asarray(noise.with_readout_error(z, p, singles=N))
    np.testing.assert_allclose(ours, pennylane(theta, lam, x, flip=p, pairs=readout == "zz"), atol=1e-6)


def test_shots_are_unbiased_with_the_binomial_variance_and_agree_with_pennylane():
    theta, lam, x = circuit_inputs(1)
    z = pennylane(theta, lam, x)
    shots, draws = 100, 20_000
    est = np.asarray(jax.vmap(lambda k: noise.sampled(k, jnp.asarray(z, jnp.float32), shots))(
        jax.random.split(jax.random.PRNGKey(0), draws)), np.float64)
    var = (1 - z**2) / shots  # of one estimate: the mean of N outcomes +-1
    assert np.all(np.abs(est.mean(0) - z) < 5 * np.sqrt(var / draws)), (est.mean(0), z)
    np.testing.assert_allclose(est.var(0), var, rtol=0.05)
    assert np.all(np.abs(est * shots - np.round(est * shots)) < 1e-3)  # 2k - N: whole numbers of shots
    # PennyLane's own shot estimates of the same circuit: the two means agree within 5 sigma.
    runs = 100
    pl = np.stack([pennylane(theta, lam, x, shots=shots, seed=s) for s in range(runs)])
    assert np.all(np.abs(pl.mean(0) - est.mean(0)) < 5 * np.sqrt(var / runs + var / draws)), (pl.mean(0), z)


def test_the_sampled_readout_carries_the_exact_gradient():
    theta, lam, x = circuit_inputs(2)
    c = jnp.asarray(np.random.default_rng(3).normal(size=N), jnp.float32)

    def loss(t, sample):
        z = noise.with_readout_error(Q.expvals(jnp.asarray(x, jnp.float32), t, jnp.asarray(lam, jnp.float32)), 0.05)
        return jnp.sum(c * (noise.sampled(jax.random.PRNGKey(4), z, 50) if sample else z))

    t = jnp.asarray(theta, jnp.float32)
    np.testing.assert_allclose(jax.grad(loss)(t, True), jax.grad(loss)(t, False), atol=1e-6)


def test_circuit_samples_only_where_the_caller_gives_a_shots_rng():
    """Training and evaluation pass a "shots" rng; rendering and export, which pass none, read the
    exact (readout-scaled) expectations."""
    layer = networks.Circuit(N, L, readout_error=0.1, shots=10)
    x = jnp.asarray(np.random.default_rng(5).normal(size=(3, N)), jnp.float32)
    params = layer.init(jax.random.PRNGKey(0), x)
    exact = networks.Circuit(N, L).apply(params, x)
    np.testing.assert_allclose(layer.apply(params, x), 0.8 * exact, atol=1e-6)
    sampled = layer.apply(params, x, rngs={"shots": jax.random.PRNGKey(1)})
    assert not np.allclose(sampled, 0.8 * exact)
    np.testing.assert_allclose(np.asarray(sampled) * 10, np.round(np.asarray(sampled) * 10), atol=1e-4)  # 2k - N
