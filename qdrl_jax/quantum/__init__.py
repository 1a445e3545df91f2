"""Data re-uploading PQC (Jerbi et al. 2021, Skolik et al. 2022) simulated in pure JAX.

Circuit on n qubits, L layers, input x in R^n: for l = 0..L-1: RX, RY, RZ(theta[l, i]) on
every qubit; CZ(i, i+1 mod n) ring (n=2: one CZ, n=1: none); RX(lam[l, i] * x_i). Then a
final RX, RY, RZ(theta[L]) layer and readout <Z_i> for all i. theta: [L+1, n, 3], lam: [L, n].

    expvals(x, theta, lam, *, method="auto", entangler="cz", readout="z") -> [..., n] (or [..., n + pairs])

x may have any leading batch shape (or none). float32 in -> float32 out (complex64 inside);
with jax x64 enabled, float64 inputs compute in complex128. jit/vmap/grad-able in all args.
method: "statevector" (fused full state, n <= MAX_STATEVECTOR_QUBITS; the reference),
"lightcone" (exact per-qubit backward light cone, CZ only, any L, n <= MAX_QUBITS), "heisenberg"
(the same light cone in closed form: Z_i pulled back as Pauli strings, real elementwise arithmetic
fused by XLA; CZ only, 1 <= L <= 2, 2L+1 <= n), "heisenberg_fused" (the same closed form as one
Pallas kernel forward and one backward, for GPUs) or "auto" (select_method).
entangler: "cz", "cnot" (CNOT(i, i+1 mod n) ring in order i = 0..n-1; n=2: one CNOT(0, 1)) or
"none" (no ring: n independent qubits, the no-entanglement control; statevector and lightcone).
readout: "z" (<Z_i>) or "zz" (<Z_i>, then <Z_a Z_b> for the ring's pairs (a, b) = (i, i+1 mod n):
readout_size(n, "zz") values; statevector and lightcone).
depolarizing: p > 0 puts depolarizing noise of probability p on every gate (depolarizing.py
defines the model); it runs as the light cone of the density matrix, in the Pauli basis ("lightcone"
or "auto"; entangler "cz" or "none").
"""

import functools
import math

import jax
import jax.numpy as jnp

from . import depolarizing as depolarizing_noise
from . import heisenberg, heisenberg_fused, lightcone, statevector
from .statevector import MAX_STATEVECTOR_QUBITS, statevector_bytes

# The light cone's cost is n * 2^(2L+1) per sample, linear in n: 1024 qubits at L=2 is ~33k
# amplitudes per sample; the bound only guards against absurd configs.
MAX_QUBITS = 1024
METHODS = ("auto", "statevector", "lightcone", "heisenberg", "heisenberg_fused")
ENTANGLERS = ("cz", "cnot", "none")
READOUTS = ("z", "zz")
# Methods that run as Pallas kernels: opaque custom calls on a GPU, which XLA cannot partition.
PALLAS_METHODS = frozenset({"heisenberg_fused"})
_IMPLS = {"statevector": statevector.expvals, "lightcone": lightcone.expvals, "heisenberg": heisenberg.expvals,
          "heisenberg_fused": heisenberg_fused.expvals}

__all__ = ["expvals", "select_method", "readout_size", "METHODS", "READOUTS", "AUTO_CLOSED_FORM", "PALLAS_METHODS", "param_shapes",
           "init_params", "statevector_bytes", "MAX_STATEVECTOR_QUBITS", "MAX_QUBITS"]


# What "auto" runs for a closed-form-sized circuit, per backend: the fastest forward+backward
# measured there (BENCHMARKS.md; "gpu" is jax's name for CUDA). Other backends get the light cone.
AUTO_CLOSED_FORM = {"cpu": "heisenberg", "gpu": "heisenberg_fused"}


def readout_size(n, readout="z"):
    """How many values expvals returns per sample: n, plus the ring's pairs for "zz"."""
    from .gates import ring_edges

    return n + (len(ring_edges(n)) if readout == "zz" else 0)


def select_method(n, L, entangler="cz", backend=None, readout="z", depolarizing=0.0):
    """What method "auto" resolves to on `backend` (default: jax's): with a CZ ring and 2L+1 < n
    (every cone a strict sub-window of the ring) the backend's closed form where it has one and
    L <= 2, else "lightcone"; without a ring "lightcone" (each cone one qubit); otherwise
    "statevector". The closed forms read <Z_i> only: readout "zz" gets the light cone where they
    would run. With depolarizing noise, "lightcone": the noisy circuit's only simulator. It does
    not check size limits (MAX_QUBITS, MAX_STATEVECTOR_QUBITS); expvals raises on those."""
    if entangler not in ENTANGLERS:
        raise ValueError(f"entangler must be one of {ENTANGLERS}, got {entangler!r}")
    if entangler == "none" or depolarizing:
        return "lightcone"
    if entangler != "cz" or 2 * L + 1 >= n:
        return "statevector"
    if readout == "zz":
        return "lightcone"
    closed_form = AUTO_CLOSED_FORM.get(backend or jax.default_backend())
    return closed_form if closed_form and heisenberg.supports(n, L) else "lightcone"


def param_shapes(n, L):
    return dict(theta=(L + 1, n, 3), lam=(L, n))


def init_params(rng, n, L):
    """theta ~ U(0, 2pi): no preferred rotation axis, and with local <Z_i> readout on shallow
    circuits random angles do not cause barren plateaus; lam = 1 so inputs enter at unit scale
    (the re-uploading papers' choice; lam is trainable)."""
    theta = jax.random.uniform(rng, param_shapes(n, L)["theta"], jnp.float32, 0.0, 2 * math.pi)
    return dict(theta=theta, lam=jnp.ones(param_shapes(n, L)["lam"], jnp.float32))


# jitted so that direct (eager) calls run as one compiled program instead of ~100 dispatches;
# under an outer jit/vmap/grad it is simply inlined.
@functools.partial(jax.jit, static_argnames=("method", "entangler", "readout", "depolarizing"))
def expvals(x, theta, lam, *, method="auto", entangler="cz", readout="z", depolarizing=0.0):
    """<Z_i> [..., n] of the re-uploading circuit; see the module docstring."""
    x, theta, lam = jnp.asarray(x), jnp.asarray(theta), jnp.asarray(lam)
    if theta.ndim != 3 or theta.shape[-1] != 3 or lam.ndim != 2:
        raise ValueError(f"expected theta [L+1, n, 3] and lam [L, n], got {theta.shape} and {lam.shape}")
    L, n = lam.shape
    if theta.shape[:2] != (L + 1, n) or x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"shape mismatch: x {x.shape}, theta {theta.shape}, lam {lam.shape} "
                         f"(want x [..., {n}], theta [{L + 1}, {n}, 3])")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if n > MAX_QUBITS:
        raise ValueError(f"n={n} exceeds MAX_QUBITS={MAX_QUBITS}")
    if readout not in READOUTS:
        raise ValueError(f"readout must be one of {READOUTS}, got {readout!r}")
    if method == "auto":
        method = select_method(n, L, entangler, readout=readout, depolarizing=depolarizing)
    elif entangler not in ENTANGLERS:
        raise ValueError(f"entangler must be one of {ENTANGLERS}, got {entangler!r}")
    if not 0 <= depolarizing < 1:
        raise ValueError(f"depolarizing is a probability in [0, 1), got {depolarizing}")
    if depolarizing:
        if method != "lightcone":
            raise ValueError(f"depolarizing noise runs on the density-matrix light cone (method 'lightcone' or "
                             f"'auto'), not {method!r}")
        out = depolarizing_noise.expvals(x.reshape(-1, n), theta, lam, depolarizing, entangler=entangler,
                                         readout=readout)
    elif readout == "z":
        out = _IMPLS[method](x.reshape(-1, n), theta, lam, entangler=entangler)
    elif method in ("statevector", "lightcone"):
        out = _IMPLS[method](x.reshape(-1, n), theta, lam, entangler=entangler, readout=readout)
    else:
        raise ValueError(f"method {method!r} reads <Z_i> only; readout {readout!r} needs statevector or lightcone")
    return out.reshape(x.shape[:-1] + (out.shape[-1],))
