"""MJX Walker2d and Humanoid for off-policy RL.

`make(name, **options)` returns a single-env `Env` (vmap it over any number of
envs) whose `step` adds, over brax's wrappers:

* auto-reset to a fresh random initial state, drawn with a key carried in the
  state (brax's AutoResetWrapper replays one cached start per env);
* `terminated` (fell: no bootstrap) kept apart from `truncated` (time limit:
  bootstrap from `final_obs`, the pre-reset next observation);
* per-env running and completed episode metrics;
* quarantine of non-finite physics: the env is reset, the transition is marked
  `valid=0` (and not done), and no NaN leaves in obs, final_obs or reward.

Tasks
-----
walker2d  Gymnasium Walker2d-v4's definition on brax's walker2d model: obs,
          reward and termination are functions of qpos/qvel only.  brax's own
          Walker2d reads height and x from `xpos`, which MJX computes *before*
          the last substep's integration (2 ms stale); we use qpos instead.
          Physics is brax's XML (Euler; only torso and feet collide), not
          Gymnasium's (RK4, all geoms collide), so trajectories differ.
humanoid  brax's Humanoid unchanged (obs 244 includes CoM inertia/velocity and
          actuator forces; reward 1.25*CoM x-velocity + 5 - 0.1*|ctrl|^2).

Physics options (keyword arguments of `make`; defaults in config.ENVS)
---------------------------------------------------------------------
=================  ========  ========  ===========================================
option             walker2d  humanoid  what it changes
=================  ========  ========  ===========================================
reset_noise_scale  5e-3      1e-2      U(-s, s) noise on qpos0 and on qvel
solver_iterations  4 (XML)   1 (brax)  max Newton iterations per substep
ls_iterations      4 (XML:   4 (brax)  line-search steps per Newton iteration (MJX
                   50)                 runs all of them, so cost is linear in it)
euler_damping      True      False     implicit joint damping in the Euler step
solver_loop        "fixed"   "while"   "while": MJX's Newton while loop; "fixed":
                                       the same iterations as a loop of known
                                       length (mjx_patches.py; same physics)
cholesky           "inline"  "library" "library": jax.scipy's Cholesky; "inline":
                                       written out as scalar arithmetic XLA can
                                       fuse (mjx_patches.py; equal to f32
                                       rounding; at most 16 rows: walker2d only)
=================  ========  ========  ===========================================

`make(..., mjx_step=True)` (the trainer's `--mjx-step`) gives MJX's own solver_loop and
cholesky. With "fixed" and "inline" nothing in the step needs the host, so the GPU graphs
record it whole (cuda_graphs.py). The line search converges within 2 steps almost always, so
capping it at 4 reproduces the XML settings' physics to f32 rounding, while 3 does not; Newton
iterations cannot be cut (BENCHMARKS.md, "Env step").

Resets are exact and cheap: `mjx.step` recomputes every derived field from qpos, qvel, ctrl,
act and qacc_warmstart, and `pipeline_init` leaves qacc_warmstart at zero. So a state with fresh
qpos/qvel, zeroed warmstart and recomputed kinematics (humanoid's obs and brax's `x`/`xd` need
them) steps exactly like `pipeline_init`'s, at the cost of kinematics instead of a whole forward
pass: `reset` builds it on `mjx.make_data`'s state, the auto-reset on the just-stepped one. The
fields kinematics does not compute (contacts, constraint and dynamics terms, forces, sensors) keep
make_data's zeros or the last step's values, finite, until the next step; nothing reads them.
Under vmap the auto-reset is evaluated every step (a select), so its cost is what matters; the
forward pass would also put a constraint solve, with MJX's own while loop and library Cholesky,
into every program that resets (init, the evaluation).
"""

import contextlib
import functools
import warnings
from typing import Any

# First: it imports MJX without the noise of MJX's optional backends.
from qdrl_jax.mjx_patches import MAX_INLINE_SIZE, fixed_newton_loop, inline_cholesky  # isort: skip

import flax.struct
import jax
import jax.numpy as jnp
from brax import envs as brax_envs
from brax.base import Motion, Transform
from brax.envs.base import State as BraxState
from brax.mjx import pipeline as brax_pipeline
from mujoco import mjx

from qdrl_jax.config import ENVS, MJX_SOLVER

NAMES = ("walker2d", "humanoid")
SOLVER_CHOICES = {"solver_loop": ("while", "fixed"), "cholesky": ("library", "inline")}

# Gymnasium Walker2d-v4 constants.
_WALKER_HEALTHY_Z = (0.8, 2.0)
_WALKER_HEALTHY_ANGLE = (-1.0, 1.0)
_WALKER_CTRL_COST = 1e-3


@flax.struct.dataclass
class EpisodeMetrics:
    """Running values of the current episode and values of the last completed one.

    episode_forward_velocity is the running *mean* forward velocity (m/s):
    walker2d torso x, humanoid centre-of-mass x.  completed_* are updated where
    done == 1 and hold the previous episode's values otherwise.
    """

    episode_return: jax.Array
    episode_length: jax.Array
    episode_forward_velocity: jax.Array
    completed_return: jax.Array
    completed_length: jax.Array
    completed_forward_velocity: jax.Array
    episodes: jax.Array
    nonfinite_resets: jax.Array


@flax.struct.dataclass
class EnvState:
    """One env after a transition (float32 flags; all scalars except obs/final_obs).

    obs is what to act on next: after an auto-reset, the fresh initial obs.
    final_obs is the transition's true next obs, before any reset (== obs when
    not reset): bootstrap from it where truncated.  terminated wins over
    truncated when both hold.  valid == 0 marks a transition from non-finite
    physics: it was reset, is neither done nor counted, its reward is 0 and it
    must not reach the learner.
    """

    pipeline_state: Any
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    final_obs: jax.Array
    valid: jax.Array
    metrics: EpisodeMetrics
    rng: jax.Array
    step_count: jax.Array


def _tune(sys, solver_iterations, ls_iterations, euler_damping):
    flags, bit = mjx.DisableBit(int(sys.opt.disableflags)), mjx.DisableBit.EULERDAMP
    return sys.tree_replace({
        "opt.iterations": int(solver_iterations),
        "opt.ls_iterations": int(ls_iterations),
        "opt.disableflags": flags & ~bit if euler_damping else flags | bit,
    })


class Env:
    """Single-env MJX task; `reset` and `step` are pure and jit/vmap-able."""

    def __init__(self, name, *, reset_noise_scale, solver_iterations, ls_iterations, euler_damping,
                 solver_loop, cholesky, episode_length=1000):
        for option, value in dict(solver_loop=solver_loop, cholesky=cholesky).items():
            if value not in SOLVER_CHOICES[option]:
                raise ValueError(f"{option} must be one of {SOLVER_CHOICES[option]}, got {value!r}")
        self.solver_loop = solver_loop
        self.cholesky = cholesky
        self.name = name
        self.episode_length = int(episode_length)
        self.reset_noise_scale = float(reset_noise_scale)
        self.solver = dict(solver_iterations=solver_iterations, ls_iterations=ls_iterations, euler_damping=euler_damping)
        with warnings.catch_warnings():  # brax's notice that it is unmaintained; we use its models alone
            warnings.filterwarnings("ignore", message="Brax System, piplines and environments are not actively")
            brax_env = brax_envs.get_environment(name, backend="mjx", reset_noise_scale=self.reset_noise_scale)
        brax_env.sys = _tune(brax_env.sys, **self.solver)
        if cholesky == "inline" and brax_env.sys.nv > MAX_INLINE_SIZE:
            raise ValueError(f"cholesky='inline' inlines up to {MAX_INLINE_SIZE} rows; "
                             f"{name} has {brax_env.sys.nv} dofs")
        self._brax = brax_env
        self.sys = brax_env.sys
        self.dt = float(brax_env.dt)
        self.action_size = int(brax_env.action_size)
        # Walker: torso height = torso body z offset + rootz slide (brax's XML has no joint ref).
        self._torso_z0 = float(self.sys.mj_model.body_pos[1, 2])

    @functools.cached_property
    def observation_size(self) -> int:
        return int(jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs.shape[-1])

    # -- task definition -------------------------------------------------------
    def _obs(self, ps, action):
        if self.name == "walker2d":
            height = ps.qpos[1:2] + self._torso_z0
            return jnp.concatenate([height, ps.qpos[2:], jnp.clip(ps.qvel, -10.0, 10.0)])
        return self._brax._get_obs(ps, action)  # private, but brax is pinned (0.14.2)

    @property
    def records_whole(self) -> bool:
        """Whether nothing in the step needs the host: no Newton while loop (with one iteration
        MJX runs none) and no library factorisation."""
        no_loop = self.solver_loop == "fixed" or self.solver["solver_iterations"] == 1
        return no_loop and self.cholesky == "inline"

    def physics(self, ps0, action):
        """One step of the task without resets or quarantine (a render shows the fall itself):
        -> (next pipeline_state, obs, reward, fell, forward velocity)."""
        iterations = self.solver["solver_iterations"]
        with contextlib.ExitStack() as patches:
            if self.solver_loop == "fixed" and iterations > 1:  # one iteration: MJX runs no loop
                patches.enter_context(fixed_newton_loop(iterations))
            if self.cholesky == "inline":
                patches.enter_context(inline_cholesky())
            return self._task_step(ps0, action)

    def _task_step(self, ps0, action):
        if self.name == "walker2d":
            ps1 = self._brax.pipeline_step(ps0, action)
            x_vel = (ps1.qpos[0] - ps0.qpos[0]) / self.dt
            z, angle = ps1.qpos[1] + self._torso_z0, ps1.qpos[2]
            healthy = ((z > _WALKER_HEALTHY_Z[0]) & (z < _WALKER_HEALTHY_Z[1])
                       & (angle > _WALKER_HEALTHY_ANGLE[0]) & (angle < _WALKER_HEALTHY_ANGLE[1]))
            reward = x_vel + 1.0 - _WALKER_CTRL_COST * jnp.sum(action**2)
            return ps1, self._obs(ps1, action), reward, ~healthy, x_vel
        zero = jnp.zeros(())
        out = self._brax.step(BraxState(ps0, jnp.zeros(0), zero, zero, {}), action)  # obs is not read
        return out.pipeline_state, out.obs, out.reward, out.done > 0.5, out.metrics["x_velocity"]

    # -- resets ----------------------------------------------------------------
    def _sample(self, key):
        """Initial qpos/qvel, drawn exactly as brax's reset(key) draws them."""
        _, k_q, k_qd = jax.random.split(key, 3)
        s = self.reset_noise_scale
        qpos = self.sys.init_q + jax.random.uniform(k_q, (self.sys.q_size(),), minval=-s, maxval=s)
        return qpos, jax.random.uniform(k_qd, (self.sys.qd_size(),), minval=-s, maxval=s)

    def _start(self, ps, qpos, qvel):
        """An episode's start at qpos/qvel built on `ps` (the module docstring says why this is
        exact): -> (pipeline_state, obs)."""
        zero = jnp.zeros_like
        d = ps.replace(qpos=qpos, qvel=qvel, qacc_warmstart=zero(ps.qacc_warmstart),
                       ctrl=zero(ps.ctrl), act=zero(ps.act), time=zero(ps.time))
        d = mjx.com_vel(self.sys, mjx.com_pos(self.sys, mjx.kinematics(self.sys, d)))
        ps = d.replace(q=d.qpos, qd=d.qvel, **_brax_frames(self.sys, d))
        return ps, self._obs(ps, jnp.zeros(self.action_size))

    def _restart(self, ps, key):
        """A fresh episode's start built on the just-stepped `ps`."""
        return self._start(ps, *self._sample(key))

    def _blank(self):
        """`pipeline_init`'s state before its forward pass: mjx.make_data's, as brax's State."""
        data = mjx.make_data(self.sys)
        fields = dict(data.__dict__, contact=brax_pipeline._reformat_contact(self.sys, data.contact))
        return brax_pipeline.State(q=data.qpos, qd=data.qvel, **_brax_frames(self.sys, data), **fields)

    def reset_to(self, rng: jax.Array, qpos: jax.Array, qvel: jax.Array) -> EnvState:
        """Episode start at the given qpos/qvel; `rng` seeds later auto-resets."""
        ps, obs = self._start(self._blank(), qpos, qvel)
        f0, i0 = jnp.zeros((), jnp.float32), jnp.zeros((), jnp.int32)
        metrics = EpisodeMetrics(f0, i0, f0, f0, i0, f0, i0, i0)
        return EnvState(ps, obs, f0, f0, f0, f0, obs, jnp.ones((), jnp.float32), metrics, rng, i0)

    def reset(self, rng: jax.Array) -> EnvState:
        rng, key = jax.random.split(rng)
        return self.reset_to(rng, *self._sample(key))

    def step(self, state: EnvState, action: jax.Array) -> EnvState:
        ps1, obs1, reward, fell, fwd_vel = self.physics(state.pipeline_state, action)
        finite = (jnp.isfinite(ps1.qpos).all() & jnp.isfinite(ps1.qvel).all()
                  & jnp.isfinite(obs1).all() & jnp.isfinite(reward) & jnp.isfinite(fwd_vel))
        steps = state.step_count + 1
        terminated = fell & finite
        truncated = (steps >= self.episode_length) & ~fell & finite
        done = terminated | truncated
        restart = done | ~finite

        # Zero a blown-up state so NaN cannot leak through fields the reset keeps.
        ps1 = jax.tree_util.tree_map(
            lambda x: jnp.where(finite, x, 0) if jnp.issubdtype(x.dtype, jnp.inexact) else x, ps1)
        obs1 = jnp.where(finite, obs1, 0.0)
        reward = jnp.where(finite, reward, 0.0).astype(jnp.float32)
        fwd_vel = jnp.where(finite, fwd_vel, 0.0)
        next_rng, key = jax.random.split(state.rng)
        fresh_ps, fresh_obs = self._restart(ps1, key)
        pick = lambda a, b: jnp.where(restart, a, b)
        ps = jax.tree_util.tree_map(pick, fresh_ps, ps1)
        final_obs = jnp.where(finite, obs1, fresh_obs)

        m = state.metrics
        ret = m.episode_return + reward
        vel = m.episode_forward_velocity + (fwd_vel - m.episode_forward_velocity) / steps
        metrics = EpisodeMetrics(
            episode_return=pick(0.0, ret),
            episode_length=pick(0, steps),
            episode_forward_velocity=pick(0.0, vel),
            completed_return=jnp.where(done, ret, m.completed_return),
            completed_length=jnp.where(done, steps, m.completed_length),
            completed_forward_velocity=jnp.where(done, vel, m.completed_forward_velocity),
            episodes=m.episodes + done,
            nonfinite_resets=m.nonfinite_resets + ~finite,
        )
        f32 = lambda b: b.astype(jnp.float32)
        return EnvState(
            pipeline_state=ps, obs=pick(fresh_obs, obs1), reward=reward, done=f32(done),
            terminated=f32(terminated), truncated=f32(truncated), final_obs=final_obs,
            valid=f32(finite), metrics=metrics, rng=pick(next_rng, state.rng),
            step_count=pick(0, steps),
        )


def _brax_frames(sys, d):
    """brax's world-frame body pose `x` and velocity `xd` (at body origin) from MJX data."""
    ang, lin_com = d.cvel[1:, :3], d.cvel[1:, 3:]
    offset = d.xpos[1:] - d.subtree_com[sys.body_rootid[1:]]
    # cvel's linear part is the velocity of the point at the subtree CoM; shift it to the body origin.
    vel = lin_com + jnp.cross(ang, offset)
    return dict(x=Transform(pos=d.xpos[1:], rot=d.xquat[1:]), xd=Motion(vel=vel, ang=ang))


def make(name: str, *, episode_length: int = 1000, mjx_step: bool = False, **physics) -> Env:
    """Builds `name` (one of NAMES) with config.ENVS[name].physics, MJX's own solver where
    `mjx_step`, then the `physics` overrides (the options in this module's docstring table)."""
    if name not in NAMES:
        raise ValueError(f"unknown env {name!r}; valid names: {', '.join(NAMES)}")
    defaults = ENVS[name].physics
    unknown = set(physics) - set(defaults)
    if unknown:
        raise ValueError(f"unknown options {sorted(unknown)} for {name}")
    return Env(name, episode_length=episode_length, **{**defaults, **(MJX_SOLVER if mjx_step else {}), **physics})

