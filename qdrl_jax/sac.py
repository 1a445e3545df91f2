"""Functional Soft Actor-Critic: twin Q with min target, entropy-regularised targets, auto-tuned alpha.

All vmappable hyper-parameters (the averaged actor's rate where it is kept) live in
``SACState.hparams`` so that a sweep can vmap one compiled program over seeds and
configurations (learning rates enter optax as arrays).
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import optax

from qdrl_jax import cuda_graphs, networks, normalization
from qdrl_jax.config import VMAPPABLE, Config
from qdrl_jax.replay import Transition


@flax.struct.dataclass
class SACState:
    actor_params: Any
    critic_params: Any
    target_critic_params: Any
    log_alpha: jax.Array
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any
    obs_stats: normalization.RunningStats
    hparams: dict[str, jax.Array]
    ema_actor_params: Any = None  # with config.actor_ema: the averaged actor that evaluation uses


def evaluated_actor_params(state: SACState):
    """The actor that evaluation runs and the policy files hold: the averaged one where kept."""
    return state.actor_params if state.ema_actor_params is None else state.ema_actor_params


class SAC(NamedTuple):
    init: Callable  # (key, hparams) -> SACState
    policy: Callable  # (state, obs, key) -> stochastic action, for acting in the envs
    deterministic_policy: Callable  # (state, obs, shot_key=None) -> tanh(mean), for evaluation
    update_many: Callable  # (state, batches [G, B, ...], key) -> (state, mean metrics)
    actor: Any
    critic: Any


METRICS = ("critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean")


def weighted_mean(weight, x):
    return jnp.sum(weight * x) / jnp.maximum(jnp.sum(weight), 1.0)


def default_hparams(config: Config) -> dict[str, jax.Array]:
    # Without an averaged actor its rate is no array at all: hparams stay those of earlier versions.
    return {name: jnp.float32(getattr(config, name)) for name in VMAPPABLE
            if name != "actor_ema" or config.actor_ema}


def resolve_qubits(config: Config, obs_dim: int) -> tuple[int, bool]:
    """Number of qubits of the actor's circuit and whether a linear encoder feeds it."""
    if config.qubits_per_obs:
        return obs_dim, False
    if config.n_qubits:
        return config.n_qubits, config.n_qubits != obs_dim
    return (obs_dim, False) if obs_dim <= 32 else (17, True)


def critic_qubits(config: Config, obs_dim: int, act_dim: int) -> int:
    """Qubits of a quantum critic: one per [obs, action] input up to 32, else an encoder to 32."""
    return config.n_qubits or min(obs_dim + act_dim, 32)


def build_networks(config: Config, obs_dim: int, act_dim: int):
    if config.quantum:
        n_qubits, use_encoder = resolve_qubits(config, obs_dim)
        actor = networks.QuantumActor(act_dim, n_qubits, config.n_layers, use_encoder, config.circuit_method,
                                      config.entangler, config.readout, config.readout_error, config.shots,
                                      config.depolarizing, config.shots_gradient)
    else:
        actor = networks.ClassicalActor(act_dim, tuple(config.hidden))
    if config.quantum_critic:
        critic = networks.twin(networks.QuantumQ, n_qubits=critic_qubits(config, obs_dim, act_dim), n_layers=config.n_layers,
                               method=config.circuit_method, entangler=config.entangler, readout=config.readout)
    else:
        critic = networks.twin(networks.ClassicalQ, hidden=tuple(config.hidden))
    return actor, critic


def make_sac(config: Config, obs_dim: int, act_dim: int) -> SAC:
    actor, critic = build_networks(config, obs_dim, act_dim)
    target_entropy = -float(act_dim)

    def actor_tx(hp, params):
        if not config.quantum:
            return optax.adam(hp["actor_lr"])
        groups = {
            "circuit": optax.adam(hp["circuit_lr"]),
            "input_scale": optax.adam(hp["input_scale_lr"]),
            "head": optax.adam(hp["head_lr"]),
        }
        return optax.multi_transform(groups, networks.quantum_param_labels(params))

    critic_tx = lambda hp: optax.adam(hp["critic_lr"])  # noqa: E731
    alpha_tx = lambda hp: optax.adam(hp["alpha_lr"])  # noqa: E731

    def distribution(actor_params, obs, shot_key=None):
        """With config.shots, a shot_key samples the circuit's readout (networks.Circuit)."""
        mean, raw_log_std = actor.apply(actor_params, obs, rngs={} if shot_key is None else {"shots": shot_key})
        return mean, networks.clamp_log_std(raw_log_std)

    def shot_keys(key, num=None):
        """(key, keys for the readout's shots) -- (key, None) without shots, leaving the stream as it is."""
        if not config.shots:
            return key, None
        key, k_shots = jax.random.split(key)
        return key, (k_shots if num is None else jax.random.split(k_shots, num))

    def init(key, hparams=None):
        hp = default_hparams(config) if hparams is None else hparams
        k_actor, k_critic = jax.random.split(key)
        obs = jnp.zeros((1, obs_dim))
        actor_params = actor.init(k_actor, obs)
        critic_params = critic.init(k_critic, obs, jnp.zeros((1, act_dim)))
        log_alpha = jnp.log(hp["init_alpha"]).astype(jnp.float32)
        return SACState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=critic_params,
            log_alpha=log_alpha,
            actor_opt=actor_tx(hp, actor_params).init(actor_params),
            critic_opt=critic_tx(hp).init(critic_params),
            alpha_opt=alpha_tx(hp).init(log_alpha),
            obs_stats=normalization.init(obs_dim),
            hparams=hp,
            ema_actor_params=actor_params if config.actor_ema else None,
        )

    def normalize(state, obs):
        return normalization.normalize(state.obs_stats, obs)

    def policy(state, obs, key):
        key, k_shots = shot_keys(key)
        mean, log_std = distribution(state.actor_params, normalize(state, obs), k_shots)
        return networks.tanh_gaussian_sample(mean, log_std, key)[0]

    def deterministic_policy(state, obs, shot_key=None):
        return jnp.tanh(distribution(evaluated_actor_params(state), normalize(state, obs), shot_key)[0])

    def normalize_batch(state, batch: Transition) -> Transition:
        return batch.replace(obs=normalize(state, batch.obs), next_obs=normalize(state, batch.next_obs))

    def policy_pass(actor_params, obs, next_obs, eps_next, eps_actor, shot_key=None):
        """Actions and log-probs for obs and next_obs, with the vjp that pulls the obs half back.

        One actor pass over [obs; next_obs] serves both the target (next half, no gradient) and
        the actor loss (obs half): actor params do not change between the two, and at these batch
        sizes a pass costs its kernel launches, not its rows. The parameter-shift gradient's
        backward pass costs 2K circuits per row (quantum.parameter_shift), rows of zero cotangent
        included, so there the next half runs as a pass of its own, outside the vjp.
        """
        b = obs.shape[0]
        if config.quantum and config.shots_gradient == "parameter-shift":
            k_obs, k_next = (None, None) if shot_key is None else jax.random.split(shot_key)
            next_out = networks.tanh_gaussian(*distribution(actor_params, next_obs, k_next), eps_next)
            out, obs_vjp = jax.vjp(lambda p: networks.tanh_gaussian(*distribution(p, obs, k_obs), eps_actor),
                                   actor_params)
            return out, next_out, lambda cotangents: obs_vjp(tuple(c[:b] for c in cotangents))
        (both_action, both_logp), policy_vjp = jax.vjp(
            lambda p: networks.tanh_gaussian(*distribution(p, jnp.concatenate([obs, next_obs]), shot_key),
                                             jnp.concatenate([eps_actor, eps_next])),
            actor_params)
        return (both_action[:b], both_logp[:b]), (both_action[b:], both_logp[b:]), policy_vjp

    def actor_step(state: SACState, critic_params, obs, weight, pass_out):
        """The actor's gradient step against the given critics, from a policy_pass."""
        (action, logp), (next_action, next_logp), policy_vjp = pass_out
        alpha = jnp.exp(state.log_alpha)

        def actor_loss(action, logp):
            return weighted_mean(weight, alpha * logp - jnp.min(critic.apply(critic_params, obs, action), axis=0))

        a_loss, (d_action, d_logp) = jax.value_and_grad(actor_loss, argnums=(0, 1))(action, logp)
        (a_grad,) = policy_vjp((jnp.concatenate([d_action, jnp.zeros_like(next_action)]),
                                jnp.concatenate([d_logp, jnp.zeros_like(next_logp)])))
        a_updates, actor_opt = actor_tx(state.hparams, state.actor_params).update(
            a_grad, state.actor_opt, state.actor_params)
        return optax.apply_updates(state.actor_params, a_updates), actor_opt, a_loss

    def update_normalized(state: SACState, batch: Transition, eps_next, eps_actor, shot_key=None):
        """One SAC update on an already normalised batch, with the policy noise given."""
        hp = state.hparams
        obs, next_obs = batch.obs, batch.next_obs
        weight = batch.valid
        alpha = jnp.exp(state.log_alpha)

        pass_out = policy_pass(state.actor_params, obs, next_obs, eps_next, eps_actor, shot_key)
        (_, logp), (next_action, next_logp), _ = pass_out
        next_q = jnp.min(critic.apply(state.target_critic_params, next_obs, next_action), axis=0)
        bootstrap = hp["gamma"] * (1.0 - batch.terminated) * (next_q - alpha * next_logp)
        target = jax.lax.stop_gradient(hp["reward_scale"] * batch.reward + bootstrap)

        def critic_loss(params):
            q = critic.apply(params, obs, batch.action)
            return 0.5 * weighted_mean(weight, jnp.sum((q - target) ** 2, axis=0)), jnp.mean(q)

        (c_loss, q_mean), c_grad = jax.value_and_grad(critic_loss, has_aux=True)(state.critic_params)
        c_updates, critic_opt = critic_tx(hp).update(c_grad, state.critic_opt, state.critic_params)
        critic_params = optax.apply_updates(state.critic_params, c_updates)

        # Against the critics after this update's step, as CleanRL and SB3 (brax: those before it).
        actor_params, actor_opt, a_loss = actor_step(state, critic_params, obs, weight, pass_out)

        entropy_gap = jax.lax.stop_gradient(logp + target_entropy)
        alpha_loss_fn = lambda la: -weighted_mean(weight, la * entropy_gap)  # noqa: E731
        al_loss, al_grad = jax.value_and_grad(alpha_loss_fn)(state.log_alpha)
        al_updates, alpha_opt = alpha_tx(hp).update(al_grad, state.alpha_opt)
        log_alpha = state.log_alpha + al_updates

        target_critic_params = optax.incremental_update(critic_params, state.target_critic_params, hp["tau"])
        new_state = state.replace(
            actor_params=actor_params, critic_params=critic_params,
            target_critic_params=target_critic_params, log_alpha=log_alpha,
            actor_opt=actor_opt, critic_opt=critic_opt, alpha_opt=alpha_opt,
        )
        metrics = {
            "critic_loss": c_loss, "actor_loss": a_loss, "alpha_loss": al_loss,
            "alpha": jnp.exp(log_alpha), "entropy": -weighted_mean(weight, logp), "q_mean": q_mean,
        }
        return new_state, metrics

    # A shot's binomial draw is a while loop of unknown length, which XLA:GPU cannot record inside
    # the updates' loop once it unrolls that loop into a CUDA graph (cuda_graphs.py): with shots,
    # on a GPU, the updates run as a loop of hidden length instead.
    hide_updates = bool(config.shots) and bool(cuda_graphs.compiler_options())

    def update_many(state: SACState, batches: Transition, key):
        """len(batches) sequential updates (leaves [G, B, ...]); metrics are their means.

        The observation statistics do not change between these updates, so every batch is
        normalised, and all the policy noise drawn, once up front rather than in each update:
        these small updates are bound by the number of kernels they launch, not by arithmetic.
        """
        batches = normalize_batch(state, batches)
        num = jax.tree_util.tree_leaves(batches)[0].shape[0]
        key, k_shots = shot_keys(key, num)
        noise = jax.random.normal(key, (2,) + batches.action.shape, batches.action.dtype)

        def body(carry, xs):
            sac_state, total = carry
            sac_state, metrics = update_normalized(sac_state, *xs)
            return (sac_state, jax.tree_util.tree_map(jnp.add, total, metrics)), None

        zeros = {name: jnp.float32(0) for name in METRICS}
        xs = (batches, noise[0], noise[1]) + (() if k_shots is None else (k_shots,))
        (state, total), _ = cuda_graphs.scan(body, (state, zeros), num, hide_updates, xs)
        if config.actor_ema:  # once per env step, not per update: the average spans many env steps
            state = state.replace(ema_actor_params=optax.incremental_update(
                state.actor_params, state.ema_actor_params, state.hparams["actor_ema"]))
        return state, jax.tree_util.tree_map(lambda x: x / num, total)

    return SAC(init=init, policy=policy, deterministic_policy=deterministic_policy,
               update_many=update_many, actor=actor, critic=critic)
