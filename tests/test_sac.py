"""The SAC update against a direct transcription of its equations.

``sac.update_many`` restructures the update for GPU speed (one actor pass over obs and
next_obs, pulled back with a vjp; noise and normalisation hoisted out of the loop). This
checks that the restructuring changes no number beyond float32 rounding: a plain
value_and_grad SAC step, written here from the equations, must give the same params.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from qdrl_jax import networks, normalization, replay
from qdrl_jax.config import Config
from qdrl_jax.sac import make_sac
from qdrl_jax.train import with_env_defaults

OBS, ACT, B = 5, 2, 16


def reference_update(sac, state, batch, eps_next, eps_actor):
    """SAC step: critic on the min target, then actor on the updated critics (CleanRL, SB3), then alpha."""
    hp = state.hparams

    def dist(params, obs):
        mean, raw = sac.actor.apply(params, obs)
        return mean, networks.clamp_log_std(raw, networks.LOG_STD_MIN, networks.LOG_STD_MAX)

    obs, next_obs = (normalization.normalize(state.obs_stats, o) for o in (batch.obs, batch.next_obs))
    alpha = jnp.exp(state.log_alpha)
    next_a, next_logp = networks.tanh_gaussian(*dist(state.actor_params, next_obs), eps_next)
    next_q = jnp.min(sac.critic.apply(state.target_critic_params, next_obs, next_a), axis=0)
    target = hp["reward_scale"] * batch.reward + hp["gamma"] * (1 - batch.terminated) * (next_q - alpha * next_logp)

    def critic_loss(p):
        return 0.5 * jnp.mean(jnp.sum((sac.critic.apply(p, obs, batch.action) - target) ** 2, axis=0))

    c_grad = jax.grad(critic_loss)(state.critic_params)
    c_upd, _ = optax.adam(hp["critic_lr"]).update(c_grad, state.critic_opt, state.critic_params)
    critic_params = optax.apply_updates(state.critic_params, c_upd)

    def actor_loss(p):
        a, logp = networks.tanh_gaussian(*dist(p, obs), eps_actor)
        return jnp.mean(alpha * logp - jnp.min(sac.critic.apply(critic_params, obs, a), axis=0)), logp

    a_grad, logp = jax.grad(actor_loss, has_aux=True)(state.actor_params)
    a_upd, actor_opt = optax.adam(hp["actor_lr"]).update(a_grad, state.actor_opt, state.actor_params)
    actor_params = optax.apply_updates(state.actor_params, a_upd)
    al_grad = -jnp.mean(logp - ACT)  # d/d(log alpha) of -mean(log_alpha * (logp + target_entropy))
    al_upd, _ = optax.adam(hp["alpha_lr"]).update(al_grad, state.alpha_opt)
    return actor_params, actor_opt, critic_params, state.log_alpha + al_upd


def test_update_matches_direct_equations():
    config = dataclasses.replace(with_env_defaults(Config(), {"env": "point"}), hidden=(32, 32))
    sac = make_sac(config, OBS, ACT)
    state = sac.init(jax.random.PRNGKey(0))
    # Observation statistics of some earlier data, so that the normalisation is not the identity.
    stats = normalization.update(state.obs_stats, 3.0 + 2.0 * jax.random.normal(jax.random.PRNGKey(9), (64, OBS)),
                                 jnp.ones(64))
    state = state.replace(obs_stats=stats)
    keys = jax.random.split(jax.random.PRNGKey(1), 6)
    batch = replay.Transition(
        obs=jax.random.normal(keys[0], (1, B, OBS)), action=jax.random.uniform(keys[1], (1, B, ACT), minval=-1),
        reward=jax.random.normal(keys[2], (1, B)), next_obs=jax.random.normal(keys[3], (1, B, OBS)),
        terminated=(jax.random.uniform(keys[4], (1, B)) < 0.3).astype(jnp.float32), valid=jnp.ones((1, B)))
    new_state, _ = sac.update_many(state, batch, keys[5])
    # update_many draws its noise as normal(key, (2, G, B, A)): [0] for the target, [1] for the actor.
    noise = jax.random.normal(keys[5], (2, 1, B, ACT))
    one = jax.tree_util.tree_map(lambda x: x[0], batch)
    actor_ref, actor_opt_ref, critic_ref, log_alpha_ref = reference_update(sac, state, one, noise[0, 0], noise[1, 0])
    # Adam's first moments hold the gradients themselves (a first step moves params by about
    # lr * sign(gradient), which would hide most of a wrong gradient).
    for got, want in ((new_state.actor_params, actor_ref), (new_state.critic_params, critic_ref),
                      (new_state.actor_opt, actor_opt_ref)):
        for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
            np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(new_state.log_alpha, log_alpha_ref, rtol=1e-6, atol=1e-7)
    moved = sum(float(jnp.abs(a - b).sum()) for a, b in zip(jax.tree_util.tree_leaves(new_state.actor_params),
                                                           jax.tree_util.tree_leaves(state.actor_params)))
    assert moved > 1e-4  # the comparison is not vacuous


def test_averaged_actor_leaves_training_alone_and_is_what_evaluation_runs():
    """--actor-ema r: after each env step's updates the average moves by r towards the latest
    actor; the updates themselves are those of a run without it, and r = 1 is that run exactly."""
    base = dataclasses.replace(with_env_defaults(Config(), {"env": "point"}), hidden=(32, 32))
    keys = jax.random.split(jax.random.PRNGKey(3), 6)
    batch = replay.Transition(
        obs=jax.random.normal(keys[0], (3, B, OBS)), action=jax.random.uniform(keys[1], (3, B, ACT), minval=-1),
        reward=jax.random.normal(keys[2], (3, B)), next_obs=jax.random.normal(keys[3], (3, B, OBS)),
        terminated=jnp.zeros((3, B)), valid=jnp.ones((3, B)))
    obs = jax.random.normal(keys[4], (7, OBS))

    def two_steps(rate):
        sac = make_sac(dataclasses.replace(base, actor_ema=rate), OBS, ACT)
        states = [sac.init(jax.random.PRNGKey(0))]
        for k in jax.random.split(keys[5]):
            states.append(sac.update_many(states[-1], batch, k)[0])
        return sac, states

    leaves = jax.tree_util.tree_leaves
    _, plain = two_steps(0.0)
    assert plain[-1].ema_actor_params is None and "actor_ema" not in plain[-1].hparams
    for rate in (0.25, 1.0):
        sac, states = two_steps(rate)
        for got, want in zip(leaves((states[-1].actor_params, states[-1].critic_params)),
                             leaves((plain[-1].actor_params, plain[-1].critic_params))):
            np.testing.assert_array_equal(got, want)
        ema = states[0].actor_params
        for s in states[1:]:
            ema = jax.tree_util.tree_map(lambda a, e: rate * a + (1 - rate) * e, s.actor_params, ema)
        for got, want in zip(leaves(states[-1].ema_actor_params), leaves(ema)):
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
        evaluated = sac.deterministic_policy(states[-1], obs)
        latest = sac.deterministic_policy(states[-1].replace(ema_actor_params=None), obs)
        if rate == 1.0:
            for got, want in zip(leaves(states[-1].ema_actor_params), leaves(states[-1].actor_params)):
                np.testing.assert_array_equal(got, want)
        else:
            assert float(jnp.max(jnp.abs(evaluated - latest))) > 1e-4  # evaluation runs the average
            np.testing.assert_array_equal(evaluated, sac.deterministic_policy(
                states[-1].replace(actor_params=states[-1].ema_actor_params, ema_actor_params=None), obs))


@pytest.mark.parametrize("obs_dim,n_qubits,n_layers,encoder,readout", [
    (6, 6, 2, False, "z"), (9, 5, 1, True, "z"), (7, 7, 3, False, "z"), (6, 6, 2, False, "zz")],
    ids=["qubit-per-obs", "encoder", "three-layers", "pair-readout"])
def test_every_counted_quantum_actor_parameter_can_change_the_output(obs_dim, n_qubits, n_layers, encoder, readout):
    """The count (params.json) holds only parameters with a nonzero gradient for some input: the
    final layer's RZ angles, which commute with the Z readout, are not in the circuit."""
    from qdrl_jax import quantum

    actor = networks.QuantumActor(2, n_qubits, n_layers, encoder, readout=readout)
    obs = jax.random.normal(jax.random.PRNGKey(1), (16, obs_dim))
    params = actor.init(jax.random.PRNGKey(0), obs[:1])
    c = jax.random.normal(jax.random.PRNGKey(2), (2, 2))

    def out(p, o):
        mean, log_std = actor.apply(p, o)
        return jnp.sum(mean * c[0] + log_std * c[1])

    grads = jax.vmap(jax.grad(out), in_axes=(None, 0))(params, obs)  # one gradient per input
    for path, g in jax.tree_util.tree_leaves_with_path(grads):
        assert np.all(np.max(np.abs(np.asarray(g)), axis=0) > 1e-7), jax.tree_util.keystr(path)
    L, n = n_layers, n_qubits
    counts = networks.count_params(params)
    assert counts["circuit"] == L * n * 3 + n * 2 + L * n
    head_inputs = quantum.readout_size(n, readout)
    assert counts["total"] == counts["circuit"] + head_inputs * 4 + 4 + (obs_dim * n + n if encoder else 0)
    # What was dropped: in the simulators' circuit the final RZ angles get no gradient at all.
    p = quantum.init_params(jax.random.PRNGKey(3), n, L)
    x = jax.random.uniform(jax.random.PRNGKey(4), (16, n), minval=-1.0, maxval=1.0)
    g = jax.grad(lambda t: jnp.sum(quantum.expvals(x, t, p["lam"]) * c[0, 0]))(p["theta"])
    assert np.max(np.abs(np.asarray(g[L, :, 2]))) < 1e-5  # float32 rounding, where the others are O(1)
    assert np.all(np.abs(np.asarray(g[L, :, :2])) > 1e-3)


def test_params_saved_with_the_final_rz_angles_load_as_the_same_actor():
    """Policy files written before the final RZ angles were dropped (theta [L+1, n, 3]) load
    through upgrade_circuit_params as the same function, whatever those angles held."""
    actor = networks.QuantumActor(2, 5, 2, False)
    obs = jax.random.normal(jax.random.PRNGKey(1), (8, 5))
    params = actor.init(jax.random.PRNGKey(0), obs[:1])
    circuit = params["params"]["circuit"]
    old_theta = np.asarray(networks.full_theta(circuit["theta"], circuit["theta_final"])).copy()
    old_theta[-1, :, 2] = np.random.default_rng(0).uniform(0, 2 * np.pi, 5)  # any final RZ angles
    old = {"params": {**params["params"], "circuit": {"theta": old_theta, "lam": np.asarray(circuit["lam"])}}}
    upgraded = networks.upgrade_circuit_params(old)
    assert jax.tree_util.tree_structure(upgraded) == jax.tree_util.tree_structure(params)
    for got, want in zip(actor.apply(upgraded, obs), actor.apply(params, obs)):
        np.testing.assert_allclose(got, want, atol=1e-6)
