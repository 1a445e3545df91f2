"""A tiny pure-JAX reaching task with the MJX envs' interface, so CPU tests can show learning.

A point in the plane moves by 0.1 * action per step towards a random target; reward is minus
the distance; leaving the box |x|_inf > 2 terminates (a real terminal, no bootstrap), the time
limit truncates. A random policy scores about -55 over 50 steps, a good one about -5.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from qdrl_jax.envs import EnvState, EpisodeMetrics

BOX = 2.0
STEP = 0.1


class PointEnv:
    name = "point"
    observation_size = 4
    action_size = 2
    dt = 1.0

    def __init__(self, episode_length: int = 50):
        self.episode_length = episode_length

    def _fresh(self, key):
        k_pos, k_target = jax.random.split(key)
        pos = jax.random.uniform(k_pos, (2,), minval=-1.0, maxval=1.0)
        target = jax.random.uniform(k_target, (2,), minval=-1.0, maxval=1.0)
        return jnp.concatenate([pos, target])

    @staticmethod
    def _obs(physics):
        return jnp.concatenate([physics[:2], physics[2:] - physics[:2]])

    def reset(self, rng) -> EnvState:
        key, rng = jax.random.split(rng)
        physics = self._fresh(key)
        zero, izero = jnp.float32(0.0), jnp.int32(0)
        metrics = EpisodeMetrics(
            episode_return=zero, episode_length=izero, episode_forward_velocity=zero,
            completed_return=zero, completed_length=izero, completed_forward_velocity=zero,
            episodes=izero, nonfinite_resets=izero,
        )
        obs = self._obs(physics)
        return EnvState(pipeline_state=physics, obs=obs, reward=zero, done=zero, terminated=zero,
                        truncated=zero, final_obs=obs, valid=jnp.float32(1.0), metrics=metrics,
                        rng=rng, step_count=izero)

    def step(self, state: EnvState, action) -> EnvState:
        action = jnp.clip(action, -1.0, 1.0)
        pos = state.pipeline_state[:2] + STEP * action
        physics = jnp.concatenate([pos, state.pipeline_state[2:]])
        reward = -jnp.linalg.norm(physics[2:] - pos)
        velocity = STEP * action[0] / self.dt
        steps = state.step_count + 1
        terminated = (jnp.max(jnp.abs(pos)) > BOX).astype(jnp.float32)
        truncated = (1.0 - terminated) * (steps >= self.episode_length)
        done = jnp.maximum(terminated, truncated)
        m = state.metrics
        ep_return = m.episode_return + reward
        ep_velocity = m.episode_forward_velocity + velocity
        key, rng = jax.random.split(state.rng)
        final_obs = self._obs(physics)
        physics = jnp.where(done > 0, self._fresh(key), physics)
        keep = 1.0 - done
        metrics = EpisodeMetrics(
            episode_return=ep_return * keep,
            episode_length=(steps * keep).astype(jnp.int32),
            episode_forward_velocity=ep_velocity * keep,
            completed_return=jnp.where(done > 0, ep_return, m.completed_return),
            completed_length=jnp.where(done > 0, steps, m.completed_length),
            completed_forward_velocity=jnp.where(done > 0, ep_velocity / steps, m.completed_forward_velocity),
            episodes=m.episodes + done.astype(jnp.int32),
            nonfinite_resets=m.nonfinite_resets,
        )
        return EnvState(pipeline_state=physics, obs=self._obs(physics), reward=reward, done=done,
                        terminated=terminated, truncated=truncated, final_obs=final_obs,
                        valid=jnp.float32(1.0), metrics=metrics, rng=rng,
                        step_count=(steps * keep).astype(jnp.int32))
