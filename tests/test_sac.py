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

from qdrl_jax import networks, replay
from qdrl_jax.config import Config
from qdrl_jax.sac import make_sac
from qdrl_jax.train import with_env_defaults

OBS, ACT, B = 5, 2, 16


def reference_update(sac, config, state, batch, eps_next, eps_actor):
    """SAC step: critic on the min target, then actor (on the updated critics, as CleanRL, or on
    those before the step, as brax), then alpha."""
    hp = state.hparams
    lo, hi = config.log_std_min, config.log_std_max

    def dist(params, obs):
        mean, raw = sac.actor.apply(params, obs)
        return mean, networks.clamp_log_std(raw, lo, hi)

    obs, next_obs = batch.obs, batch.next_obs  # normalize_observations is off below
    alpha = jnp.exp(state.log_alpha)
    next_a, next_logp = networks.tanh_gaussian(*dist(state.actor_params, next_obs), eps_next)
    next_q = jnp.min(sac.critic.apply(state.target_critic_params, next_obs, next_a), axis=0)
    target = hp["reward_scale"] * batch.reward + hp["gamma"] * (1 - batch.terminated) * (next_q - alpha * next_logp)

    def critic_loss(p):
        return 0.5 * jnp.mean(jnp.sum((sac.critic.apply(p, obs, batch.action) - target) ** 2, axis=0))

    c_grad = jax.grad(critic_loss)(state.critic_params)
    c_upd, _ = optax.adam(hp["critic_lr"]).update(c_grad, state.critic_opt, state.critic_params)
    critic_params = optax.apply_updates(state.critic_params, c_upd)
    actor_critics = critic_params if config.actor_uses_updated_critics else state.critic_params

    def actor_loss(p):
        a, logp = networks.tanh_gaussian(*dist(p, obs), eps_actor)
        return jnp.mean(alpha * logp - jnp.min(sac.critic.apply(actor_critics, obs, a), axis=0)), logp

    a_grad, logp = jax.grad(actor_loss, has_aux=True)(state.actor_params)
    a_upd, actor_opt = optax.adam(hp["actor_lr"]).update(a_grad, state.actor_opt, state.actor_params)
    actor_params = optax.apply_updates(state.actor_params, a_upd)
    al_grad = -jnp.mean(logp - ACT)  # d/d(log alpha) of -mean(log_alpha * (logp + target_entropy))
    al_upd, _ = optax.adam(hp["alpha_lr"]).update(al_grad, state.alpha_opt)
    return actor_params, actor_opt, critic_params, state.log_alpha + al_upd


@pytest.mark.parametrize("updated_critics", [True, False])
def test_update_matches_direct_equations(updated_critics):
    config = dataclasses.replace(with_env_defaults(Config(), {"env": "point"}), normalize_observations=False,
                                 hidden=(32, 32), actor_uses_updated_critics=updated_critics)
    sac = make_sac(config, OBS, ACT)
    state = sac.init(jax.random.PRNGKey(0))
    keys = jax.random.split(jax.random.PRNGKey(1), 6)
    batch = replay.Transition(
        obs=jax.random.normal(keys[0], (1, B, OBS)), action=jax.random.uniform(keys[1], (1, B, ACT), minval=-1),
        reward=jax.random.normal(keys[2], (1, B)), next_obs=jax.random.normal(keys[3], (1, B, OBS)),
        terminated=(jax.random.uniform(keys[4], (1, B)) < 0.3).astype(jnp.float32), valid=jnp.ones((1, B)))
    new_state, _ = sac.update_many(state, batch, keys[5])
    # update_many draws its noise as normal(key, (2, G, B, A)): [0] for the target, [1] for the actor.
    noise = jax.random.normal(keys[5], (2, 1, B, ACT))
    one = jax.tree_util.tree_map(lambda x: x[0], batch)
    actor_ref, actor_opt_ref, critic_ref, log_alpha_ref = reference_update(sac, config, state, one, noise[0, 0],
                                                                          noise[1, 0])
    # Adam's first moments hold the gradients themselves (a first step moves params by about
    # lr * sign(gradient), which would hide most of a wrong gradient).
    for got, want in ((new_state.actor_params, actor_ref), (new_state.critic_params, critic_ref),
                      (new_state.actor_opt, actor_opt_ref)):
        for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
            np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(new_state.log_alpha, log_alpha_ref, rtol=1e-6, atol=1e-7)
    # The actor's share alone (what bench_sac.py profile times), against the critics it sees:
    seen = critic_ref if updated_critics else state.critic_params
    actor_alone, _, _ = sac.actor_update(state.replace(critic_params=seen), one, noise[0, 0], noise[1, 0])
    for g, w in zip(jax.tree_util.tree_leaves(actor_alone), jax.tree_util.tree_leaves(actor_ref)):
        np.testing.assert_allclose(g, w, rtol=1e-5, atol=1e-6)
    moved = sum(float(jnp.abs(a - b).sum()) for a, b in zip(jax.tree_util.tree_leaves(new_state.actor_params),
                                                           jax.tree_util.tree_leaves(state.actor_params)))
    assert moved > 1e-4  # the comparison is not vacuous


def test_update_orders_differ():
    """The two orders are different updates: their actor gradients (Adam's first moments) differ."""
    base = dataclasses.replace(with_env_defaults(Config(), {"env": "point"}), hidden=(32, 32))
    keys = jax.random.split(jax.random.PRNGKey(2), 2)
    batch = replay.Transition(
        obs=jax.random.normal(keys[0], (1, B, OBS)), action=jnp.zeros((1, B, ACT)), reward=jnp.ones((1, B)),
        next_obs=jax.random.normal(keys[1], (1, B, OBS)), terminated=jnp.zeros((1, B)), valid=jnp.ones((1, B)))
    actors = []
    for updated in (True, False):
        sac = make_sac(dataclasses.replace(base, actor_uses_updated_critics=updated), OBS, ACT)
        actors.append(sac.update_many(sac.init(jax.random.PRNGKey(0)), batch, keys[1])[0].actor_opt[0].mu)
    gaps = [float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(a))) for a, b in zip(*map(jax.tree_util.tree_leaves, actors))]
    assert min(gaps) > 1e-3  # every leaf's gradient moves, far beyond float32 rounding


def test_merged_twin_critics_are_the_same_update():
    """merged_twin_critics stores the twins' first layer [in, 2, width] instead of [2, in, width]:
    from the same state (converted), three updates give the same params and Adam moments."""
    base = dataclasses.replace(with_env_defaults(Config(), {"env": "point"}), hidden=(32, 32))
    twin_sac, merged_sac = (make_sac(dataclasses.replace(base, merged_twin_critics=m), OBS, ACT) for m in (False, True))
    state = twin_sac.init(jax.random.PRNGKey(0))

    merged = networks.merged_from_twin  # also for optax's Adam moments: trees of the params' structure

    def convert(opt):
        adam, rest = opt
        return (adam._replace(mu=merged(adam.mu), nu=merged(adam.nu)), rest)

    merged_state = state.replace(critic_params=merged(state.critic_params),
                                 target_critic_params=merged(state.target_critic_params),
                                 critic_opt=convert(state.critic_opt))
    back = networks.twin_from_merged(merged_state.critic_params)  # the benchmark's way back
    assert jax.tree_util.tree_structure(back) == jax.tree_util.tree_structure(state.critic_params)
    for x, y in zip(jax.tree_util.tree_leaves(back), jax.tree_util.tree_leaves(state.critic_params)):
        np.testing.assert_array_equal(x, y)
    fresh = merged_sac.init(jax.random.PRNGKey(0))
    assert jax.tree_util.tree_structure(fresh) == jax.tree_util.tree_structure(merged_state)
    keys = jax.random.split(jax.random.PRNGKey(3), 6)
    g = 3
    batch = replay.Transition(
        obs=jax.random.normal(keys[0], (g, B, OBS)), action=jax.random.uniform(keys[1], (g, B, ACT), minval=-1),
        reward=jax.random.normal(keys[2], (g, B)), next_obs=jax.random.normal(keys[3], (g, B, OBS)),
        terminated=(jax.random.uniform(keys[4], (g, B)) < 0.3).astype(jnp.float32), valid=jnp.ones((g, B)))
    want, _ = twin_sac.update_many(state, batch, keys[5])
    got, _ = merged_sac.update_many(merged_state, batch, keys[5])
    want = want.replace(critic_params=merged(want.critic_params), target_critic_params=merged(want.target_critic_params),
                        critic_opt=convert(want.critic_opt))
    for g_leaf, w_leaf in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(g_leaf, w_leaf, rtol=1e-5, atol=1e-6)
    moved = float(jnp.max(jnp.abs(got.critic_params["params"]["mlp"]["kernel_0"]
                                  - merged_state.critic_params["params"]["mlp"]["kernel_0"])))
    assert moved > 1e-4  # the comparison is not vacuous
