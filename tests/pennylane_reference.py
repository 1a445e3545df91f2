"""The circuit in PennyLane default.qubit (float64, autograd interface) as the reference for
the simulator tests, and float64 runs of ours to compare with it.

float64 runs use the jax.enable_x64 context manager only around the computation, so other
test modules in the same process keep float32 defaults.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pennylane as qml
from pennylane import numpy as pnp

from qdrl_jax import quantum as Q
from qdrl_jax.quantum.gates import ring_edges

_enable_x64 = getattr(jax, "enable_x64", None)  # older jax: jax.experimental.enable_x64
x64 = functools.partial(jax.experimental.enable_x64 if _enable_x64 is None else _enable_x64, True)


@functools.lru_cache(maxsize=None)
def pl_circuit(n, L, entangler="cz", readout="z"):
    gate = {"cz": qml.CZ, "cnot": qml.CNOT, "none": None}[entangler]

    @qml.qnode(qml.device("default.qubit", wires=n), interface="autograd")
    def circuit(theta, lam, x):  # one sample: default.qubit's broadcasting breaks at 12 wires
        def variational(t):
            for q in range(n):
                qml.RX(t[q, 0], wires=q), qml.RY(t[q, 1], wires=q), qml.RZ(t[q, 2], wires=q)

        for layer in range(L):
            variational(theta[layer])
            for a, b in ring_edges(n) if gate else []:
                gate(wires=[a, b])
            for q in range(n):
                qml.RX(lam[layer, q] * x[q], wires=q)
        variational(theta[L])
        singles = [qml.expval(qml.PauliZ(q)) for q in range(n)]
        return singles + ([qml.expval(qml.PauliZ(a) @ qml.PauliZ(b)) for a, b in ring_edges(n)] if readout == "zz" else [])

    return circuit


def pl_values(theta, lam, x, entangler="cz", readout="z"):
    circ = pl_circuit(x.shape[-1], lam.shape[0], entangler, readout)
    return np.array([np.stack(circ(pnp.array(theta), pnp.array(lam), pnp.array(xb))) for xb in x])


def pl_grads(theta, lam, x, c, entangler="cz", readout="z"):
    """Gradients of sum_{b,i} c_i <O_i>(x_b) w.r.t. (theta, lam, x), O the readout's observables."""
    circ = pl_circuit(x.shape[-1], lam.shape[0], entangler, readout)
    cost = lambda t, l, xx: sum(pnp.sum(pnp.stack(circ(t, l, xx[b])) * c) for b in range(len(x)))
    args = [pnp.array(a, requires_grad=True) for a in (theta, lam, x)]
    return [np.asarray(g) for g in qml.grad(cost, argnums=[0, 1, 2])(*args)]


def random_inputs(rng, n, L, batch):
    """theta, lam, x and readout weights c for a cost sum_i c_i <Z_i>."""
    return (rng.uniform(0, 2 * np.pi, (L + 1, n, 3)), rng.uniform(-1.5, 1.5, (L, n)),
            rng.uniform(-2, 2, (batch, n)), rng.normal(size=n))


def ours(theta, lam, x, **kw):
    with x64():
        return np.asarray(jax.jit(lambda t, l, xx: Q.expvals(xx, t, l, **kw))(theta, lam, x))


def our_grads(theta, lam, x, c, **kw):
    with x64():
        f = lambda t, l, xx: jnp.sum(Q.expvals(xx, t, l, **kw) * c)
        return [np.asarray(g) for g in jax.jit(jax.grad(f, argnums=(0, 1, 2)))(theta, lam, x)]


def _pair_depolarizing(p, wires):
    """The two-qubit depolarizing channel rho -> (1-p) rho + p/15 sum_{P != II} P rho P as Kraus operators."""
    paulis = [np.eye(2), qml.matrix(qml.PauliX(0)), qml.matrix(qml.PauliY(0)), qml.matrix(qml.PauliZ(0))]
    kraus = [np.sqrt(1 - p) * np.eye(4)] + [np.sqrt(p / 15) * np.kron(a, b) for k, (a, b) in
                                             enumerate((a, b) for a in paulis for b in paulis) if k]
    qml.QubitChannel(kraus, wires=wires)


@functools.lru_cache(maxsize=None)
def pl_noisy_circuit(n, L, p, entangler="cz", readout="z"):
    """The actor's circuit (circuit_diagram.gates: the final layer is RX RY) on default.mixed with
    depolarizing noise (quantum.depolarizing): qml.DepolarizingChannel(p) after every single-qubit
    gate, and after each layer's whole ring the two-qubit depolarizing channel on each of its pairs."""
    from qdrl_jax import circuit_diagram

    ops = {"RX": qml.RX, "RY": qml.RY, "RZ": qml.RZ}
    gates = circuit_diagram.gates(n, L, entangler)

    @qml.qnode(qml.device("default.mixed", wires=n), interface="autograd")
    def circuit(theta, lam, x):
        for k, g in enumerate(gates):
            if g.param:
                angle = theta[g.index] if len(g.index) == 3 else lam[g.index] * x[g.index[1]]
                ops[g.name](angle, wires=g.wires[0])
                qml.DepolarizingChannel(p, wires=g.wires[0])
                continue
            qml.CZ(wires=list(g.wires))
            if k + 1 == len(gates) or gates[k + 1].block != g.block:  # the ring's last CZ
                for a, b in ring_edges(n):
                    _pair_depolarizing(p, [a, b])
        singles = [qml.expval(qml.PauliZ(q)) for q in range(n)]
        pairs = [qml.expval(qml.PauliZ(a) @ qml.PauliZ(b)) for a, b in ring_edges(n)] if readout == "zz" else []
        return singles + pairs

    return circuit


def pl_noisy_values(theta, lam, x, p, entangler="cz", readout="z"):
    circ = pl_noisy_circuit(x.shape[-1], lam.shape[0], p, entangler, readout)
    return np.array([np.stack(circ(pnp.array(theta), pnp.array(lam), pnp.array(xb))) for xb in x])


def pl_noisy_grads(theta, lam, x, c, p, entangler="cz", readout="z"):
    """Gradients of sum_i c_i <O_i>(x) for one sample x [n] w.r.t. (theta, lam, x)."""
    circ = pl_noisy_circuit(x.shape[-1], lam.shape[0], p, entangler, readout)
    cost = lambda t, l, xx: pnp.sum(pnp.stack(circ(t, l, xx)) * c)
    args = [pnp.array(a, requires_grad=True) for a in (theta, lam, x)]
    return [np.asarray(g) for g in qml.grad(cost, argnums=[0, 1, 2])(*args)]
