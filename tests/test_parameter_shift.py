"""--shots-gradient parameter-shift (quantum.parameter_shift): the shift rule against autodiff of
the same simulator (float64), its shot estimate's bias, the SAC actor's update, and the options
it composes with (its bad input: test_reliability.py)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qdrl_jax import networks, replay
from qdrl_jax import quantum as Q
from qdrl_jax.config import Config
from qdrl_jax.quantum import parameter_shift as ps
from qdrl_jax.sac import make_sac
from qdrl_jax.train import with_env_defaults
from qdrl_jax.validate import circuit_method, validate

from pennylane_reference import x64


def circuit_and_inputs(n, L, batch=3, seed=0, **kw):
    """A Circuit layer's float64 params, inputs x and readout weights c."""
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.normal(size=(batch, n)))
    shapes = jax.eval_shape(networks.Circuit(n, L, **kw).init, jax.random.PRNGKey(seed), x)
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(rng.uniform(-3, 3, a.shape)), shapes)  # lam too
    return params, x, jnp.asarray(rng.normal(size=(batch, Q.readout_size(n, kw.get("readout", "z")))))


def circuit_grads(n, L, params, x, c, key=None, **kw):
    """d sum(c * Circuit(x)) / d(params, x), with the shots rng `key` where given."""
    layer = networks.Circuit(n, L, **kw)
    rngs = {} if key is None else {"shots": key}
    return jax.grad(lambda p, xx: jnp.sum(c * layer.apply(p, xx, rngs=rngs)), argnums=(0, 1))(params, x)


@pytest.mark.parametrize("n,L,kw", [
    (5, 2, {}),  # the cone is the whole ring: the statevector
    (5, 1, {}),  # cones inside the ring: the closed form
    (5, 2, {"entangler": "none", "readout": "zz"}),  # the light cone, pairs read too
    (5, 1, {"readout": "zz", "readout_error": 0.1, "depolarizing": 0.05}),  # noisy: the rule is still exact
], ids=["statevector", "heisenberg", "no-entangler-zz", "noisy-zz"])
def test_exact_expectations_differentiated_by_the_rule_are_autodiff(n, L, kw):
    """Gradients in theta, theta_final, lam and the circuit's input x, against autodiff of the
    same simulator (the forward's method, which the rule's shifted circuits share)."""
    with x64():
        params, x, c = circuit_and_inputs(n, L, **kw)
        grads = jax.jit(lambda p, xx, **g: circuit_grads(n, L, p, xx, c, **g, **kw), static_argnames="shots_gradient")
        want, got = grads(params, x), grads(params, x, shots_gradient="parameter-shift")
        for (path, g), w in zip(jax.tree_util.tree_leaves_with_path(got), jax.tree_util.tree_leaves(want)):
            assert g.dtype == jnp.float64
            np.testing.assert_allclose(g, w, atol=1e-6, err_msg=jax.tree_util.keystr(path))
            assert np.abs(np.asarray(w)).max() > 1e-2  # every leaf's gradient is checked, not only zeros
    assert ps.evaluations_per_sample(n, L) == 2 * (3 * L + 2) * n


def test_the_shot_estimate_of_the_gradient_is_unbiased():
    """Each shifted circuit measured with N shots: the mean over keys of the sampled gradient is
    the exact one within 5 standard errors (the straight-through control's gradient is the exact
    one at every key: test_noise). The forward is the control's sample from the same key."""
    n, L, shots, draws = 4, 1, 50, 500
    with x64():
        params, x, c = circuit_and_inputs(n, L, batch=2, seed=1, readout_error=0.05)
        kw = dict(readout_error=0.05, shots=shots)
        control, shift = networks.Circuit(n, L, **kw), networks.Circuit(n, L, **kw, shots_gradient="parameter-shift")

        @jax.jit
        def run(keys):
            sampled = jax.vmap(lambda k: circuit_grads(n, L, params, x, c, key=k, **kw,
                                                       shots_gradient="parameter-shift"))(keys)
            readouts = [m.apply(params, x, rngs={"shots": keys[0]}) for m in (control, shift)]
            exact = networks.Circuit(n, L, readout_error=0.05).apply(params, x)
            return circuit_grads(n, L, params, x, c, readout_error=0.05), sampled, readouts, exact, shift.apply(params, x)

        exact, sampled, (forward, shift_forward), expectation, no_rng = run(jax.random.split(jax.random.PRNGKey(7), draws))
    for g, w in zip(jax.tree_util.tree_leaves(sampled), jax.tree_util.tree_leaves(exact)):
        g, w = np.asarray(g), np.asarray(w)
        se = g.std(0) / np.sqrt(draws)
        assert np.all(np.abs(g.mean(0) - w) <= 5 * se + 1e-12), (g.mean(0), w, se)
        assert np.all(se[np.abs(w) > 1e-9] > 0)  # the estimate is noisy wherever the gradient is not 0
    np.testing.assert_allclose(shift_forward, forward, atol=1e-12)
    np.testing.assert_allclose(np.asarray(forward) * shots, np.round(np.asarray(forward) * shots), atol=1e-9)  # 2k - N
    assert not np.allclose(forward, expectation, atol=1e-3)
    np.testing.assert_allclose(no_rng, expectation, atol=1e-12)  # no rng: exact, as for rendering and export


def test_the_sac_actor_trains_on_the_shift_rule_gradient():
    """At shots 0 an update through the rule -- the actor's own pass over obs, the encoder trained
    through x -- is autodiff's. Adam's first moments hold the gradients themselves."""
    config = dataclasses.replace(with_env_defaults(Config(), {"env": "point"}), hidden=(16, 16), quantum=True,
                                 n_qubits=3, n_layers=1)  # 5 observations into 3 qubits: an encoder
    obs_dim, act_dim, b = 5, 2, 8
    sacs = [make_sac(dataclasses.replace(config, shots_gradient=g), obs_dim, act_dim) for g in ps.GRADIENTS]
    state = jax.jit(sacs[0].init)(jax.random.PRNGKey(0))  # the gradient does not change the parameters
    rng = np.random.default_rng(1)
    batch = replay.Transition(
        obs=rng.normal(size=(1, b, obs_dim)), action=rng.uniform(-1, 1, (1, b, act_dim)), reward=rng.normal(size=(1, b)),
        next_obs=rng.normal(size=(1, b, obs_dim)), terminated=np.zeros((1, b)), valid=np.ones((1, b)))
    batch = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), batch)
    exact, shift = jax.jit(lambda s: [sac.update_many(s, batch, jax.random.PRNGKey(2))[0] for sac in sacs])(state)
    assert "encoder" in shift.actor_params["params"]
    for (path, g), w in zip(jax.tree_util.tree_leaves_with_path(shift.actor_opt),
                            jax.tree_util.tree_leaves(exact.actor_opt)):
        np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-6, err_msg=jax.tree_util.keystr(path))
    for g, w in zip(jax.tree_util.tree_leaves(shift), jax.tree_util.tree_leaves(exact)):
        np.testing.assert_allclose(g, w, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("overrides", [
    {"shots": 0}, {"shots": 1000, "readout_error": 0.02}, {"readout": "zz"}, {"depolarizing": 0.01},
    {"circuit_method": "heisenberg", "shots": 100},
])
def test_the_rule_composes_with_every_readout_and_noise(overrides):
    """The rule is accepted with each of them (shots 0: the rule on exact expectations; zz: on
    exact pairs; zz with shots stays refused, as without the rule) and leaves the simulator the
    forward would use without it."""
    config = Config(env="walker2d", quantum=True, shots_gradient="parameter-shift", **overrides)
    validate(config, memory_bytes=2**40)
    assert circuit_method(config, 17) == circuit_method(dataclasses.replace(config, shots_gradient="exact"), 17)
