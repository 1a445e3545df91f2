"""The parameter-shift rule: the circuit's gradient as a quantum processor measures it.

Why exact
---------
Each angle a of the circuit enters one gate exp(-i a P / 2), P a Pauli (so P^2 = I). With
U(a) = cos(a/2) I - i sin(a/2) P, the conjugation U(a) rho U(a)^+ is rho_0 + cos(a) rho_1 +
sin(a) rho_2 for some a-independent operators, and every other gate, every noise channel and the
readout error are linear maps that do not depend on a. So each expectation is
f(a) = A + B cos a + C sin a, and

    f'(a) = (f(a + pi/2) - f(a - pi/2)) / 2

holds exactly, for the noiseless circuit and under depolarizing noise (depolarizing.py) or
readout error (noise.py) alike: no finite-difference step, no bias.

Which angles
------------
The real parameters: theta [L+1, n, 3] but the final RZ angles theta[L, :, 2], which commute
with the Z readout (networks.Circuit holds none; their derivative is exactly 0, and 0 is what the
rule returns for them). Each encoding gate RX(phi), phi_{l,q} = lam_{l,q} x_q, is followed on its
qubit by RX(t), t = theta[l + 1, q, 0] (the next layer's first rotation, or the final RX), with nothing in
between but, under depolarizing noise, a channel that commutes with every unitary on its qubit.
The two are one rotation RX(t + phi) -- what the simulators compute, and what a compiler that
merges adjacent rotations sends to the hardware -- so per sample d/dphi_{l,q} = d/dt, and the
pair of circuits shifted in t serves both:

    d/dlam_{l,q} = sum_b x_{b,q} df_b/dt_{l+1,q,0},    d/dx_{b,q} = sum_l lam_{l,q} df_b/dt_{l+1,q,0}.

That is K = (3L + 2) n shifted angles, 2K circuit evaluations per sample on top of the forward.
(The gradient in x matters: with an encoder, x is its output and the encoder trains through it.)

Shots
-----
With N shots every shifted circuit is itself measured with N shots (noise.estimate, each value
drawn independently with the shift key), so each half-difference, and with it the gradient, is
an unbiased estimate whose noise is the hardware's. The forward is sampled with its own key
exactly as noise.sampled does, so it is the same sample as under the straight-through gradient.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qdrl_jax import quantum

from . import noise

# --shots-gradient: "exact" differentiates the exact expectation (noise.sampled's straight-through
# estimator); "parameter-shift" is this module.
GRADIENTS = ("exact", "parameter-shift")


class Spec(NamedTuple):
    """Everything static about the circuit's evaluation (hashable: custom_vjp's nondiff argument)."""

    shots: int
    readout_error: float
    method: str
    entangler: str
    readout: str
    depolarizing: float


def shifted_angles(n, L):
    """Flat indices [K] into theta [L+1, n, 3] of the angles the rule shifts: all but the final RZ."""
    mask = np.ones((L + 1, n, 3), bool)
    mask[L, :, 2] = False
    return np.flatnonzero(mask)


def evaluations_per_sample(n, L):
    """Circuits the rule runs per sample for one gradient: two per shifted angle."""
    return 2 * len(shifted_angles(n, L))


def expvals(x, theta, lam, forward_key=None, shift_key=None, *, shots=0, readout_error=0.0, method="auto",
            entangler="cz", readout="z", depolarizing=0.0):
    """quantum.expvals(x, theta, lam, ...) with noise.with_readout_error -- exact, or with shots
    N-shot estimates -- whose gradient in (x, theta, lam) is the parameter-shift rule's.

    shots > 0 needs both keys: forward_key samples the output (as noise.sampled does), shift_key
    the shifted circuits of the backward pass."""
    if shots and (forward_key is None or shift_key is None):
        raise ValueError("shots need a forward_key and a shift_key")
    spec = Spec(int(shots), float(readout_error), method, entangler, readout, float(depolarizing))
    flat = x.reshape((-1, x.shape[-1]))
    out = _expvals(flat, theta, lam, forward_key, shift_key, spec)
    return out.reshape(x.shape[:-1] + out.shape[-1:])


def _exact(x, theta, lam, spec):
    """Exact expectations [B, m] of the circuit, readout error included (a linear scaling)."""
    z = quantum.expvals(x, theta, lam, method=spec.method, entangler=spec.entangler, readout=spec.readout,
                        depolarizing=spec.depolarizing)
    return noise.with_readout_error(z, spec.readout_error, singles=x.shape[-1])


@functools.partial(jax.custom_vjp, nondiff_argnums=(5,))
def _expvals(x, theta, lam, forward_key, shift_key, spec):
    z = _exact(x, theta, lam, spec)
    return noise.estimate(forward_key, z, spec.shots) if spec.shots else z


def _fwd(x, theta, lam, forward_key, shift_key, spec):
    return _expvals(x, theta, lam, forward_key, shift_key, spec), (x, theta, lam, shift_key)


def _bwd(spec, residuals, g):
    x, theta, lam, shift_key = residuals
    L, n = lam.shape
    idx = shifted_angles(n, L)
    onehot = np.zeros((len(idx), theta.size))
    onehot[np.arange(len(idx)), idx] = np.pi / 2
    shifts = jnp.asarray(np.concatenate([onehot, -onehot]).reshape((-1,) + theta.shape), theta.dtype)
    # All 2K shifted circuits at once, with the forward's method and noise: [2K, B, m].
    z = jax.vmap(lambda s: _exact(x, theta + s, lam, spec))(shifts)
    if spec.shots:
        z = noise.estimate(shift_key, z, spec.shots)
    plus, minus = jnp.split(z, 2)
    # Elementwise products and sums rather than einsums: a GPU's default matmul precision is not
    # float32's. d [K, B]: each sample's d(g_b . f_b)/d angle_k.
    d = jnp.sum((plus - minus) * g.astype(z.dtype), -1) / 2
    per_sample = jnp.zeros((x.shape[0], theta.size), d.dtype).at[:, idx].set(d.T).reshape((-1,) + theta.shape)
    # The encoding angle phi_{l,q} merges with theta[l + 1, q, 0] (module docstring).
    d_phi = per_sample[:, 1:, :, 0]  # [B, L, n]
    d_lam = jnp.sum(x[:, None, :] * d_phi, 0)
    d_x = jnp.sum(lam[None] * d_phi, 1)
    return d_x.astype(x.dtype), per_sample.sum(0).astype(theta.dtype), d_lam.astype(lam.dtype), None, None


_expvals.defvjp(_fwd, _bwd)
