"""SAC training as one compiled program: act in N envs -> insert -> G updates, scanned into chunks.

``make_train(config)`` returns a ``Trainer`` of pure functions (PureJaxRL style):
``init(rng)`` builds the state and fills the replay with random-action transitions,
``chunk(state)`` runs ``steps_per_chunk`` fused steps, ``evaluate(state, rng)`` runs
deterministic episodes on separate envs and ``train(rng)`` does the whole run, so that
``jax.vmap(train)`` over seeds is one program. The CLI (``main``) drives ``chunk`` from the
host, which is touched only between chunks for logging, progress and checkpoints
(qdrl_jax/cli.py).
"""

from __future__ import annotations

import math
from typing import Any, Callable, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from qdrl_jax import cuda_graphs, envs, normalization, replay
from qdrl_jax.config import ENVS, Config
from qdrl_jax.sac import SACState, make_sac


@flax.struct.dataclass
class TrainState:
    sac: SACState
    env_state: Any  # batched envs.EnvState
    buffer: replay.Buffer
    rng: jax.Array
    env_steps: jax.Array  # int32 transitions collected, summed over envs
    chunk: jax.Array  # int32 chunks completed
    best_return: jax.Array  # best completed training-episode return so far
    episodes: jax.Array  # int32 episodes completed after the random prefill (those in episodes.csv)


class Trainer(NamedTuple):
    config: Config
    init: Callable  # (rng, hparams=None) -> TrainState
    chunk: Callable  # TrainState -> (TrainState, ChunkOutput dict)
    evaluate: Callable  # (TrainState, rng) -> dict of [eval_episodes] arrays
    evaluate_policy: Callable  # (SACState, rng) -> the same; evaluate reads nothing else
    train: Callable  # (rng, hparams=None) -> (TrainState, stacked chunk outputs, final eval)
    num_chunks: int
    prefill_steps: int  # vectorised steps of random actions in init
    env: Any
    sac: Any
    env_loop: Callable  # (body, init, length, xs=None) -> scan's (carry, ys), as the loops of env steps compile
    eval_loop: Callable  # (body, init, length) -> the same, as the evaluation's loop over an episode compiles
    evaluation_options: dict  # jax.jit compiler options of evaluate and evaluate_policy (cuda_graphs.py)


def all_finite(tree) -> jax.Array:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)]))


def make_env(config: Config):
    """The env a Config trains on (the point env included)."""
    if config.env == "point":
        from qdrl_jax.point_env import PointEnv

        return PointEnv(episode_length=config.episode_length)
    return envs.make(config.env, episode_length=config.episode_length, mjx_step=config.mjx_step)


def with_env_defaults(config: Config, overrides: dict[str, Any] | None = None) -> Config:
    """Config defaults, then the env's defaults (config.ENVS), then explicit overrides."""
    overrides = dict(overrides or {})
    spec = ENVS.get(overrides.get("env", config.env))
    values = dict(spec.training if spec else {})
    values.update(overrides)
    return Config(**{**config.__dict__, **values})


def schedule(config: Config) -> tuple[int, int]:
    """(prefill vectorised steps, number of chunks) for the config's env-step budget."""
    prefill = math.ceil(config.learning_starts / config.num_envs)
    per_chunk = config.steps_per_chunk * config.num_envs
    remaining = max(config.total_steps - prefill * config.num_envs, 0)
    return prefill, max(math.ceil(remaining / per_chunk), 1)


def evaluates(config: Config, chunk: int, num_chunks: int) -> bool:
    """Whether an evaluation follows `chunk` (1-based): every eval_every chunks, and the last."""
    return chunk == num_chunks or bool(config.eval_every and chunk % config.eval_every == 0)


def evaluation_count(config: Config, num_chunks: int, after: int = 0) -> int:
    """How many evaluations follow the chunks after `after`, to the run's last."""
    return sum(evaluates(config, c, num_chunks) for c in range(after + 1, num_chunks + 1))


def make_train(config: Config, hide_env_loops: bool | None = None) -> Trainer:
    """The trainer of `config`. ``hide_env_loops`` (default: on a GPU where the env step records
    whole) runs the loops over env steps with their length hidden from XLA; a quantum policy's
    evaluation stays a plain scan, compiled under XLA's defaults (cuda_graphs.py)."""
    env = make_env(config)
    obs_dim, act_dim = env.observation_size, env.action_size
    sac = make_sac(config, obs_dim, act_dim)
    prefill_steps, num_chunks = schedule(config)
    n = config.num_envs
    # Jitted once per env, so init, the chunk and the evaluation trace the env step's Python once
    # (the evaluation only re-batches it for its own envs); XLA inlines the calls.
    env_reset, env_step = jax.jit(env.reset), jax.jit(env.step)
    v_reset, v_step = jax.vmap(env_reset), jax.vmap(env_step)
    if hide_env_loops is None:
        hide_env_loops = bool(cuda_graphs.compiler_options()) and getattr(env, "records_whole", False)

    def env_loop(body, init, length, xs=None):
        return cuda_graphs.scan(body, init, length, hide_env_loops, xs)

    # An MLP policy's evaluation hides its loop where the training's loops do, to record whole; a
    # circuit's runs faster as a plain scan under XLA's defaults (cuda_graphs.py).
    hide_eval_loop = hide_env_loops and not config.quantum

    def eval_loop(body, init, length):
        return cuda_graphs.scan(body, init, length, hide_eval_loop)

    def transition(env_state, action, next_state) -> replay.Transition:
        return replay.Transition(
            obs=env_state.obs, action=action, reward=next_state.reward,
            next_obs=next_state.final_obs, terminated=next_state.terminated, valid=next_state.valid,
        )

    def collect(state: TrainState, action) -> tuple[TrainState, Any]:
        """One vectorised env step, its transitions inserted: (state, finished episodes)."""
        next_env = v_step(state.env_state, action)
        stats = normalization.update(state.sac.obs_stats, next_env.obs, next_env.valid)
        state = state.replace(sac=state.sac.replace(obs_stats=stats), env_state=next_env, env_steps=state.env_steps + n,
                              buffer=replay.insert(state.buffer, transition(state.env_state, action, next_env)))
        m = next_env.metrics
        episodes = {"done": next_env.done * next_env.valid, "return": m.completed_return,
                    "length": m.completed_length, "forward_velocity": m.completed_forward_velocity}
        return state, episodes

    def random_action(state: TrainState):
        rng, key = jax.random.split(state.rng)
        return state.replace(rng=rng), jax.random.uniform(key, (n, act_dim), minval=-1.0, maxval=1.0)

    def prefill_step(state: TrainState, _):
        state, _ = collect(*random_action(state))
        return state, None

    def init(rng, hparams=None) -> TrainState:
        k_sac, k_env, k_run = jax.random.split(rng, 3)
        env_state = v_reset(jax.random.split(k_env, n))
        example = transition(jax.tree_util.tree_map(lambda x: x[0], env_state), jnp.zeros(act_dim),
                             jax.tree_util.tree_map(lambda x: x[0], env_state))
        sac_state = sac.init(k_sac, hparams)
        sac_state = sac_state.replace(obs_stats=normalization.update(sac_state.obs_stats, env_state.obs, jnp.ones(n)))
        state = TrainState(
            sac=sac_state, env_state=env_state, buffer=replay.init(config.buffer_size, example),
            rng=k_run, env_steps=jnp.int32(0), chunk=jnp.int32(0), best_return=jnp.float32(-jnp.inf),
            episodes=jnp.int32(0),
        )
        return env_loop(prefill_step, state, prefill_steps)[0]

    def train_step(state: TrainState, _):
        rng, k_act, k_upd = jax.random.split(state.rng, 3)
        action = sac.policy(state.sac, state.env_state.obs, k_act)
        state, episodes = collect(state.replace(rng=rng), action)
        finished = jnp.where(episodes["done"] > 0, episodes["return"], -jnp.inf)
        state = state.replace(episodes=state.episodes + jnp.sum(episodes["done"]).astype(jnp.int32),
                              best_return=jnp.maximum(state.best_return, jnp.max(finished)))

        k_sample, k_loss = jax.random.split(k_upd)
        batches = replay.sample(state.buffer, k_sample, (config.updates_per_step, config.batch_size))
        sac_state, losses = sac.update_many(state.sac, batches, k_loss)
        return state.replace(sac=sac_state), (episodes, losses)

    def chunk(state: TrainState):
        state, (episodes, losses) = env_loop(train_step, state, config.steps_per_chunk)
        state = state.replace(chunk=state.chunk + 1)
        out = {"episodes": episodes, "losses": jax.tree_util.tree_map(jnp.mean, losses),
               "env_steps": state.env_steps, "best_return": state.best_return,
               "nonfinite_resets": jnp.sum(state.env_state.metrics.nonfinite_resets),
               "params_finite": all_finite((state.sac.actor_params, state.sac.critic_params, state.sac.log_alpha))}
        return state, out

    def evaluate(state: TrainState, rng):
        """Deterministic (mean-action) returns of eval_episodes fresh episodes on separate envs."""
        return evaluate_policy(state.sac, rng)

    def evaluate_policy(sac_state: SACState, rng):
        k_shots = None
        if config.shots:  # the readout's shots: keys of their own, sampled anew each step
            rng, k_shots = jax.random.split(rng)
        env_state = v_reset(jax.random.split(rng, config.eval_episodes))
        zeros = jnp.zeros(config.eval_episodes)

        def step(carry, _):
            (env_state, alive, ret, vel, length), k_shots = carry
            shot_key = None
            if k_shots is not None:
                k_shots, shot_key = jax.random.split(k_shots)
            action = sac.deterministic_policy(sac_state, env_state.obs, shot_key)
            env_state = v_step(env_state, action)
            live = alive * env_state.valid
            ret = ret + live * env_state.reward
            # Only forward velocity is tracked per step by the env as a completed-episode mean.
            vel = jnp.where((alive > 0) & (env_state.done > 0), env_state.metrics.completed_forward_velocity, vel)
            length = length + live
            alive = alive * (1.0 - env_state.done)
            return ((env_state, alive, ret, vel, length), k_shots), None

        carry = ((env_state, jnp.ones(config.eval_episodes), zeros, zeros, zeros), k_shots)
        ((_, _, ret, vel, length), _), _ = eval_loop(step, carry, config.episode_length)
        return {"return": ret, "forward_velocity": vel, "length": length}

    def train(rng, hparams=None):
        k_train, k_eval = jax.random.split(rng)
        state = init(k_train, hparams)
        state, outs = env_loop(lambda s, _: chunk(s), state, num_chunks)
        return state, outs, evaluate(state, k_eval)

    return Trainer(config=config, init=init, chunk=chunk, evaluate=evaluate, evaluate_policy=evaluate_policy,
                   train=train, num_chunks=num_chunks, prefill_steps=prefill_steps, env=env, sac=sac,
                   env_loop=env_loop, eval_loop=eval_loop,
                   evaluation_options=cuda_graphs.compiler_options() if hide_eval_loop else {})


if __name__ == "__main__":  # python -m qdrl_jax.train: the CLI, as qdrl-train
    from qdrl_jax.cli import main

    raise SystemExit(main())
