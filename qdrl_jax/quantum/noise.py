"""What a quantum processor does to the readout: bit flips and a finite number of shots.

Both act on each qubit's Z measurement alone, so they apply to the exact expectations of any
simulator:

* Readout error p (each measured bit flipped with probability p, independently): the outcome
  +-1 keeps its sign with probability 1 - p, so E[outcome] = (1 - p) <Z> - p <Z> = (1 - 2p) <Z>;
  a product of two qubits' outcomes, independently flipped, (1 - 2p)^2 <Z_i Z_j>.
* N shots: the estimate of <Z_i> is the mean of N outcomes +-1, i.e. 2 k / N - 1 with
  k ~ Binomial(N, (1 + <Z_i>) / 2), exactly the distribution of a QPU's estimate from N bit
  strings. Sampling each qubit's marginal is exact for the <Z_i> but not for correlators such
  as <Z_i Z_i+1>, whose estimates from one set of bit strings are correlated with the <Z_i>.

The sampled estimate carries the gradient of the exact (readout-scaled) expectation; a QPU's
gradient, from shifted circuits each measured with N shots, is parameter_shift.py's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def with_readout_error(z, p: float, singles: int | None = None):
    """The expectations of a readout whose bits flip with probability p: (1 - 2p) for the first
    `singles` values (<Z_i>; default all), (1 - 2p)^2 for the rest (the pairs <Z_i Z_i+1>)."""
    if not p:
        return z
    singles = z.shape[-1] if singles is None else singles
    scale = jnp.where(jnp.arange(z.shape[-1]) < singles, 1.0 - 2.0 * p, (1.0 - 2.0 * p) ** 2)
    return scale.astype(z.dtype) * z


def estimate(key, z, shots: int):
    """N-shot estimates of the expectations z [..., n], each 2 Binomial(N, (1 + z) / 2) / N - 1,
    drawn independently; unbiased. No gradient: the draw is not differentiable in z."""
    p = jnp.clip((1.0 + jax.lax.stop_gradient(z)) / 2.0, 0.0, 1.0)
    return 2.0 * jax.random.binomial(key, shots, p).astype(z.dtype) / shots - 1.0


def sampled(key, z, shots: int):
    """estimate(key, z, shots) with the gradient of z itself (the estimate's noise has none):
    the straight-through control of parameter_shift.py's hardware gradient."""
    return z + jax.lax.stop_gradient(estimate(key, z, shots) - z)
