"""Actors and critics: classical MLPs and the paper's hybrid quantum actor (flax)."""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from qdrl_jax import quantum
from qdrl_jax.quantum import noise, parameter_shift


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.out)(x)


class Circuit(nn.Module):
    """Re-uploading circuit as a layer: angles in, <Z_i> out.

    The angle map is ``lam * tanh(x)``: tanh keeps every encoding angle bounded (no aliasing
    of large observations onto small ones through the rotation's 2*pi period) while staying
    monotone, hence informative, over the few standard deviations that running observation
    normalisation leaves; the trainable input scales ``lam`` then choose each qubit's range.

    The simulators' circuit ends in RX RY RZ on every qubit; an RZ there commutes with the Z
    readout, so its angle cannot change the output. The layer holds only angles that can:
    ``theta`` [L, n, 3] of the re-uploading layers and ``theta_final`` [n, 2], the last RX and RY.
    """

    n_qubits: int
    n_layers: int
    method: str = "auto"
    entangler: str = "cz"
    readout: str = "z"  # "zz": <Z_i Z_i+1> around the ring after the n <Z_i>
    readout_error: float = 0.0  # each measured bit flipped with this probability (quantum.noise)
    shots: int = 0  # 0: exact expectations; N: N-shot estimates, where the caller gives a "shots" rng
    depolarizing: float = 0.0  # depolarizing gate noise of this probability (quantum.depolarizing)
    # "exact": autodiff of the exact expectations (under shots, noise.sampled's straight-through
    # gradient); "parameter-shift": the shift rule, its shifted circuits sampled with the same shots.
    shots_gradient: str = "exact"

    @nn.compact
    def __call__(self, x):
        init = lambda key: quantum.init_params(key, self.n_qubits, self.n_layers)  # noqa: E731
        theta = self.param("theta", lambda key: init(key)["theta"][:-1])
        theta_final = self.param("theta_final", lambda key: init(key)["theta"][-1, :, :2])
        lam = self.param("lam", lambda key: init(key)["lam"])
        x, theta = jnp.tanh(x), full_theta(theta, theta_final)
        circuit = dict(method=self.method, entangler=self.entangler, readout=self.readout,
                       depolarizing=self.depolarizing)
        sample = bool(self.shots) and self.has_rng("shots")
        if self.shots_gradient == "parameter-shift":
            # Its forward key is the one the exact gradient's forward draws (the first make_rng),
            # so both sample the same readout; the shifted circuits get a key of their own.
            keys = (self.make_rng("shots"), self.make_rng("shots")) if sample else (None, None)
            return parameter_shift.expvals(x, theta, lam, *keys, shots=self.shots if sample else 0,
                                           readout_error=self.readout_error, **circuit)
        if self.shots_gradient != "exact":
            raise ValueError(f"shots_gradient must be one of {parameter_shift.GRADIENTS}, got {self.shots_gradient!r}")
        # Gate noise acts inside the circuit; readout error and shots then act on its expectations.
        z = quantum.expvals(x, theta, lam, **circuit)
        z = noise.with_readout_error(z, self.readout_error, singles=self.n_qubits)
        if sample:
            z = noise.sampled(self.make_rng("shots"), z, self.shots)
        return z


def full_theta(theta, theta_final):
    """The simulators' theta [L+1, n, 3]: the layers', then the final RX, RY with RZ(0) = 1."""
    final = jnp.concatenate([theta_final, jnp.zeros_like(theta_final[:, :1])], axis=-1)
    return jnp.concatenate([theta, final[None]], axis=0)


def upgrade_circuit_params(tree):
    """Params saved before the final RZ angles were dropped (theta [L+1, n, 3], no theta_final)
    in today's layout: the same function, since those angles never changed the output."""
    if not hasattr(tree, "items"):
        return tree
    tree = {k: upgrade_circuit_params(v) for k, v in tree.items()}
    theta, lam = tree.get("theta"), tree.get("lam")
    if "theta_final" not in tree and theta is not None and lam is not None and \
            np.ndim(theta) == 3 and np.shape(theta)[0] == np.shape(lam)[0] + 1:
        tree["theta"], tree["theta_final"] = theta[:-1], theta[-1, :, :2]
    return tree


class ClassicalActor(nn.Module):
    act_dim: int
    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs):
        out = MLP(self.hidden, 2 * self.act_dim, name="mlp")(obs)
        return jnp.split(out, 2, axis=-1)


class QuantumActor(nn.Module):
    """obs -> [encoder] -> circuit -> <Z> -> linear head -> (mean, log_std)."""

    act_dim: int
    n_qubits: int
    n_layers: int
    use_encoder: bool
    method: str = "auto"
    entangler: str = "cz"
    readout: str = "z"
    readout_error: float = 0.0
    shots: int = 0
    depolarizing: float = 0.0
    shots_gradient: str = "exact"

    @nn.compact
    def __call__(self, obs):
        x = nn.Dense(self.n_qubits, name="encoder")(obs) if self.use_encoder else obs
        z = Circuit(self.n_qubits, self.n_layers, self.method, self.entangler, self.readout, self.readout_error,
                    self.shots, self.depolarizing, self.shots_gradient, name="circuit")(x)
        out = nn.Dense(2 * self.act_dim, name="head")(z)
        return jnp.split(out, 2, axis=-1)


class ClassicalQ(nn.Module):
    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs, action):
        return MLP(self.hidden, 1, name="mlp")(jnp.concatenate([obs, action], -1))[..., 0]


class QuantumQ(nn.Module):
    """[obs, action] -> linear encoder -> circuit -> <Z> -> linear head -> Q."""

    n_qubits: int
    n_layers: int
    method: str = "auto"
    entangler: str = "cz"
    readout: str = "z"

    @nn.compact
    def __call__(self, obs, action):
        x = nn.Dense(self.n_qubits, name="encoder")(jnp.concatenate([obs, action], -1))
        z = Circuit(self.n_qubits, self.n_layers, self.method, self.entangler, self.readout, name="circuit")(x)
        return nn.Dense(1, name="head")(z)[..., 0]


def twin(module_cls, **kwargs):
    """Two independently initialised critics evaluated as one batched module: Q of shape [2, ...]."""
    return nn.vmap(
        module_cls,
        variable_axes={"params": 0},
        split_rngs={"params": True},
        in_axes=None,
        out_axes=0,
        axis_size=2,
    )(**kwargs)


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # CleanRL's bounds of the tanh-Gaussian's log-std


def clamp_log_std(raw, log_std_min: float = LOG_STD_MIN, log_std_max: float = LOG_STD_MAX):
    # Smooth clamp (CleanRL): keeps gradients alive at the bounds, unlike jnp.clip.
    return log_std_min + 0.5 * (log_std_max - log_std_min) * (jnp.tanh(raw) + 1.0)


def tanh_gaussian_sample(mean, log_std, key):
    """Reparameterised sample of tanh(N(mean, std)) and its log-density."""
    return tanh_gaussian(mean, log_std, jax.random.normal(key, mean.shape, mean.dtype))


def tanh_gaussian(mean, log_std, eps):
    """tanh(mean + std * eps) and its log-density, for standard-normal noise eps drawn by the caller."""
    u = mean + jnp.exp(log_std) * eps
    gaussian = -0.5 * eps**2 - log_std - 0.5 * np.log(2 * np.pi)
    # log(1 - tanh(u)^2) written stably.
    log_det = 2.0 * (np.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return jnp.tanh(u), jnp.sum(gaussian - log_det, axis=-1)


def count_params(params) -> dict[str, int]:
    """Exact parameter count per top-level module and in total."""
    tree = params.get("params", params)
    counts = {name: int(sum(np.prod(x.shape, dtype=int) for x in jax.tree_util.tree_leaves(sub)))
              for name, sub in tree.items()}
    counts["total"] = sum(counts.values())
    return counts


def quantum_param_labels(params):
    """Optimiser group of each quantum-actor leaf: circuit angles, input scales or head."""

    def label(path, _):
        names = [getattr(k, "key", str(k)) for k in path]
        if "theta" in names or "theta_final" in names:
            return "circuit"
        if "lam" in names:
            return "input_scale"
        return "head"

    return jax.tree_util.tree_map_with_path(label, params)
