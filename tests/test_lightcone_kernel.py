"""The Pallas light-cone kernel (run by Pallas' interpreter on the CPU) == the XLA light cone,
which test_lightcone.py checks against PennyLane and the full state vector; and its hand-written
adjoint == jax.vjp of its own forward. Its backward compiles slowly on a CPU (~40 s at L=2), so
the L=2 gradient is checked once, on a small ring."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qdrl_jax import quantum as Q
from qdrl_jax.quantum import lightcone_kernel as lk


def inputs(n, L, batch, seed=0):
    rng = np.random.default_rng(seed + 31 * n + L)
    return (jnp.asarray(rng.uniform(-2, 2, (batch, n)), jnp.float32),
            jnp.asarray(rng.uniform(0, 2 * np.pi, (L + 1, n, 3)), jnp.float32),
            jnp.asarray(rng.uniform(0.5, 1.5, (L, n)), jnp.float32))


def weighted_sum_grads(method, x, theta, lam):
    n = x.shape[-1]
    f = lambda *a: (Q.expvals(*a, method=method) * jnp.arange(1.0, n + 1)).sum()  # noqa: E731
    return jax.jit(jax.grad(f, argnums=(0, 1, 2)))(x, theta, lam)


@pytest.mark.parametrize("n, L, batch", [(4, 1, 3), (7, 1, 5), (17, 2, 9), (6, 2, 2)])
def test_values_match_the_xla_light_cone(n, L, batch):
    # 17 x 9 = 153 cones: more than one 128-lane block, and a padded tail
    x, theta, lam = inputs(n, L, batch)
    np.testing.assert_allclose(Q.expvals(x, theta, lam, method="lightcone_kernel"),
                               Q.expvals(x, theta, lam, method="lightcone"), atol=2e-6)


def test_lanes_per_program_do_not_change_values():
    x, theta, lam = inputs(17, 2, 5)  # 85 cones: 3 programs of 32 with a padded tail, or 1 of 128
    np.testing.assert_array_equal(lk.expvals(x, theta, lam, lanes=32), lk.expvals(x, theta, lam, lanes=128))
    with pytest.raises(ValueError, match="lanes must be one of"):
        lk.expvals(x, theta, lam, lanes=48)


@pytest.mark.parametrize("n, L, batch", [(7, 1, 5), (6, 2, 2)])
def test_grads_match_the_xla_light_cone(n, L, batch):
    x, theta, lam = inputs(n, L, batch, seed=1)
    for ours, ref in zip(weighted_sum_grads("lightcone_kernel", x, theta, lam),
                         weighted_sum_grads("lightcone", x, theta, lam)):
        np.testing.assert_allclose(ours, ref, atol=5e-5 * n)


def test_adjoint_equals_vjp_of_the_forward():
    """At a real (unitary-gate) table, so that uncomputing the state through the gates is valid."""
    n, L, batch = 5, 1, 8
    x, theta, lam = inputs(n, L, batch, seed=2)
    _, _, K = lk._table_rows(L)
    rows = [lk.cone_table(x, theta, lam)[k] for k in range(K)]
    ct = jnp.asarray(np.random.default_rng(3).normal(size=rows[0].shape), jnp.float32)
    _, vjp = jax.vjp(lambda *r: lk._cone_z(list(r), L), *rows)
    np.testing.assert_allclose(jnp.stack(lk._cone_grad(rows, ct, L)), jnp.stack(vjp(ct)), atol=2e-5)


def test_vmap_and_rejections():
    x, theta, lam = inputs(7, 1, 4)
    xs = jnp.stack([x, -x])
    np.testing.assert_allclose(jax.vmap(lambda a: Q.expvals(a, theta, lam, method="lightcone_kernel"))(xs),
                               Q.expvals(xs, theta, lam, method="lightcone"), atol=2e-6)
    with pytest.raises(ValueError, match="2L\\+1 < n"):
        Q.expvals(x[:, :3], theta[:, :3], lam[:, :3], method="lightcone_kernel")
    x3, t3, l3 = inputs(9, 3, 2)
    with pytest.raises(ValueError, match="L <= 2"):
        Q.expvals(x3, t3, l3, method="lightcone_kernel")
    with pytest.raises(ValueError, match="CZ ring"):
        Q.expvals(x, theta, lam, method="lightcone_kernel", entangler="cnot")


def test_forward_and_backward_lower_to_triton(monkeypatch):
    """What CI can check of the GPU path without a GPU: Pallas lowers both kernels for CUDA
    (Triton IR in the HLO), so no op they use lacks a Triton lowering rule. Compiling that IR
    (ptxas) and running it needs the GPU: gpu_session.sh parity_kernel."""
    monkeypatch.setattr(lk, "_interpret", lambda: False)
    x, theta, lam = inputs(17, 2, 16)
    f = lambda *a: lk.expvals(*a, lanes=32)  # noqa: E731
    for fn, kernels in ((f, 1), (jax.grad(lambda *a: (f(*a) ** 2).sum(), argnums=(0, 1, 2)), 2)):
        hlo = jax.jit(fn).trace(x, theta, lam).lower(lowering_platforms=("cuda",)).as_text()
        assert hlo.count("__gpu$xla.gpu.triton") == kernels
