"""Actors and critics: classical MLPs and the paper's hybrid quantum actor (flax)."""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from qdrl_jax import quantum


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
    """

    n_qubits: int
    n_layers: int
    method: str = "auto"

    @nn.compact
    def __call__(self, x):
        init = lambda key: quantum.init_params(key, self.n_qubits, self.n_layers)  # noqa: E731
        theta = self.param("theta", lambda key: init(key)["theta"])
        lam = self.param("lam", lambda key: init(key)["lam"])
        return quantum.expvals(jnp.tanh(x), theta, lam, method=self.method)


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

    @nn.compact
    def __call__(self, obs):
        x = nn.Dense(self.n_qubits, name="encoder")(obs) if self.use_encoder else obs
        z = Circuit(self.n_qubits, self.n_layers, self.method, name="circuit")(x)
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

    @nn.compact
    def __call__(self, obs, action):
        x = nn.Dense(self.n_qubits, name="encoder")(jnp.concatenate([obs, action], -1))
        z = Circuit(self.n_qubits, self.n_layers, self.method, name="circuit")(x)
        return nn.Dense(1, name="head")(z)[..., 0]


class MergedTwinMLP(nn.Module):
    """Two MLPs on one input, their first layers stored as one [in, 2, width] weight.

    Under nn.vmap the twins' first-layer weight is [2, in, width]; XLA merges the two first layers
    into one gemm by transposing that weight at every use, on the GPU a kernel in each update's
    chain (BENCHMARKS.md). Stored merged, the gemm reads it as it lies. Same function and the
    same initial distribution (lecun-normal over each layer's fan-in, zero biases) as twin(MLP).
    """

    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x):
        lead = x.shape[:-1]
        widths = (*self.hidden, self.out)
        w = self.param("kernel_0", nn.initializers.lecun_normal(in_axis=0, out_axis=-1, batch_axis=(1,)),
                       (x.shape[-1], 2, widths[0]))
        b = self.param("bias_0", nn.initializers.zeros, (2, widths[0]))
        h = jnp.einsum("...i,ito->t...o", x, w) + b.reshape((2,) + (1,) * len(lead) + (widths[0],))
        for layer, (width_in, width) in enumerate(zip(widths, widths[1:]), start=1):
            h = nn.relu(h)
            w = self.param(f"kernel_{layer}", nn.initializers.lecun_normal(batch_axis=(0,)), (2, width_in, width))
            b = self.param(f"bias_{layer}", nn.initializers.zeros, (2, width))
            h = jnp.einsum("t...i,tio->t...o", h, w) + b.reshape((2,) + (1,) * len(lead) + (width,))
        return h


class MergedTwinQ(nn.Module):
    """Twin classical critics as one module, Q of shape [2, ...] as twin(ClassicalQ) gives."""

    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, obs, action):
        return MergedTwinMLP(self.hidden, 1, name="mlp")(jnp.concatenate([obs, action], -1))[..., 0]


def merged_from_twin(params):
    """twin(ClassicalQ)'s params in MergedTwinQ's layout, to compare the two (tests/test_sac.py)."""
    mlp = params["params"]["mlp"]
    merged = {}
    for layer in range(len(mlp)):
        dense = mlp[f"Dense_{layer}"]
        kernel = jnp.transpose(dense["kernel"], (1, 0, 2)) if layer == 0 else dense["kernel"]
        merged[f"kernel_{layer}"], merged[f"bias_{layer}"] = kernel, dense["bias"]
    return {"params": {"mlp": merged}}


def twin_from_merged(params):
    """MergedTwinQ's params in twin(ClassicalQ)'s layout: merged_from_twin's inverse."""
    mlp = params["params"]["mlp"]
    dense = {}
    for layer in range(len(mlp) // 2):
        kernel = mlp[f"kernel_{layer}"]
        dense[f"Dense_{layer}"] = {"kernel": jnp.transpose(kernel, (1, 0, 2)) if layer == 0 else kernel,
                                   "bias": mlp[f"bias_{layer}"]}
    return {"params": {"mlp": dense}}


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


def clamp_log_std(raw, log_std_min: float, log_std_max: float):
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
    counts = {name: int(sum(np.size(x) for x in jax.tree_util.tree_leaves(sub))) for name, sub in tree.items()}
    counts["total"] = sum(counts.values())
    return counts


def quantum_param_labels(params):
    """Optimiser group of each quantum-actor leaf: circuit angles, input scales or head."""

    def label(path, _):
        names = [getattr(k, "key", str(k)) for k in path]
        if "theta" in names:
            return "circuit"
        if "lam" in names:
            return "input_scale"
        return "head"

    return jax.tree_util.tree_map_with_path(label, params)
