"""qdrl_jax.envs on CPU: Gymnasium Walker2d-v4 equivalence, brax Humanoid terms, reset/truncation/NaN logic.

MJX compiles slowly on CPU, so each env's `reset_to` and `step` are compiled
once per module (at XLA optimisation level 0, which halves compile time) and
every test reuses them with concrete states.
"""

import copy
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import gymnasium as gym

from qdrl_jax import envs, mjx_patches

EPISODE_LENGTH = 5


def _compile(fn, *example_args):
    return jax.jit(fn).lower(*example_args).compile(compiler_options={"xla_backend_optimization_level": 0})


def _harness(env):
    key = jax.random.PRNGKey(0)
    q, qd = jnp.zeros(env.sys.q_size()), jnp.zeros(env.sys.qd_size())
    reset_to = _compile(env.reset_to, key, q, qd)
    step = _compile(env.step, jax.eval_shape(env.reset, key), jnp.zeros(env.action_size))
    return SimpleNamespace(env=env, reset_to=lambda q, qd, rng=key: reset_to(rng, jnp.asarray(q, jnp.float32),
                                                                         jnp.asarray(qd, jnp.float32)),
                           step=lambda s, a: step(s, jnp.asarray(a, jnp.float32)))


@pytest.fixture(scope="module")
def walker():
    return _harness(envs.make("walker2d", episode_length=EPISODE_LENGTH))


@pytest.fixture(scope="module")
def humanoid():
    return _harness(envs.make("humanoid", episode_length=EPISODE_LENGTH))


@pytest.fixture(scope="module")
def gym_walker():
    """Gymnasium's Walker2d-v4 with its RK4 integrator swapped for brax's semi-implicit Euler.

    Without contacts the two XMLs then give identical dynamics (same bodies,
    masses, joints, gears); with RK4 the 8 ms forward velocity differs by ~0.06 m/s.
    """
    env = gym.make("Walker2d-v4").unwrapped
    env.model.opt.integrator = mujoco.mjtIntegrator.mjINT_EULER
    return env


def _actions(n, size, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (n, size)).astype(np.float32)


# -- API -----------------------------------------------------------------------

def test_make_validates_and_defaults():
    with pytest.raises(ValueError, match="walker2d.*humanoid"):
        envs.make("hopper")
    with pytest.raises(ValueError, match="unknown options"):
        envs.make("walker2d", solver_iters=3)
    with pytest.raises(ValueError, match="up to 16 rows; humanoid has 23"):
        envs.make("humanoid", cholesky="inline")
    with pytest.raises(ValueError, match="solver_loop must be one of"):
        envs.make("walker2d", solver_loop="unrolled")
    env = envs.make("walker2d")
    assert (env.solver_loop, env.cholesky) == ("fixed", "inline")
    mjx_own = envs.make("walker2d", mjx_step=True)
    assert (mjx_own.solver_loop, mjx_own.cholesky) == ("while", "library")
    assert env.episode_length == 1000
    assert (env.observation_size, env.action_size) == (17, 6)
    assert env.dt == pytest.approx(0.008)


# -- Walker2d vs Gymnasium Walker2d-v4 -------------------------------------------
# brax's XML drops rootz's ref=1.25, so Gymnasium's qpos[1] is ours + 1.25.

def _gym_qpos(env, qpos):
    qpos = np.asarray(qpos, np.float64).copy()
    qpos[1] += env.sys.mj_model.body_pos[1, 2]
    return qpos


def _walker_states(n, seed=0):
    """Random states near standing, some with |qvel| > 10 to exercise the clip."""
    rng = np.random.default_rng(seed)
    qpos = rng.uniform(-0.3, 0.3, (n, 9))
    qvel = rng.uniform(-15, 15, (n, 9))
    return qpos, qvel


def test_walker_obs_matches_gymnasium(walker, gym_walker):
    for qpos, qvel in zip(*_walker_states(8)):
        gym_walker.set_state(_gym_qpos(walker.env, qpos), qvel)
        ours = walker.reset_to(qpos, qvel).obs
        np.testing.assert_allclose(ours, gym_walker._get_obs(), rtol=1e-6, atol=1e-6)


def _gym_step_on_our_physics(gym_env, env, before, after, action):
    """Gymnasium's own step code (reward, termination, obs), with our MJX transition as physics."""
    gym_env.set_state(_gym_qpos(env, before.pipeline_state.qpos), np.asarray(before.pipeline_state.qvel))
    q1, qd1 = _gym_qpos(env, after.pipeline_state.qpos), np.asarray(after.pipeline_state.qvel)
    gym_env.do_simulation = lambda ctrl, n_frames: gym_env.set_state(q1, qd1)
    try:
        return gym_env.step(np.asarray(action, np.float64))
    finally:
        del gym_env.do_simulation


def test_walker_reward_matches_gymnasium_definition(walker, gym_walker):
    qpos, qvel = _walker_states(6, seed=3)
    actions = _actions(6, 6, seed=2)
    for q, qd, action in zip(0.2 * qpos, 0.2 * qvel, actions):  # mild states: no termination, no reset
        before = walker.reset_to(q, qd)
        after = walker.step(before, action)
        assert float(after.done) == 0.0
        # Gymnasium's step code applied to our transition: identical reward, termination and obs.
        obs, reward, terminated, _, info = _gym_step_on_our_physics(gym_walker, walker.env, before, after, action)
        assert float(after.reward) == pytest.approx(reward, abs=1e-4)
        assert not terminated
        np.testing.assert_allclose(after.obs, obs, rtol=1e-6, atol=1e-6)
        x_velocity = float(after.pipeline_state.qpos[0] - before.pipeline_state.qpos[0]) / walker.env.dt
        assert info["x_velocity"] == pytest.approx(x_velocity, abs=1e-4)
        assert reward == pytest.approx(x_velocity + 1.0 - 1e-3 * np.sum(action.astype(np.float64) ** 2), abs=1e-4)


# Gymnasium Walker2d-v4 states that are (un)healthy, all clear of the floor:
# healthy iff 0.8 < z < 2 and -1 < torso angle < 1.
_TERMINATION_CASES = {
    "standing": ([0, 0, 0, 0, 0, 0, 0, 0, 0], False),
    "too_high": ([0, 0.8, 0, 0, 0, 0, 0, 0, 0], True),
    "tilted_forward": ([0, 0.3, 1.05, 0, 0, 0, 0, 0, 0], True),
    "tilted_back": ([0, 0.3, -1.05, 0, 0, 0, 0, 0, 0], True),
    "too_low_folded": ([0, -0.5, 0, -2.6, 0, 0, -2.6, 0, 0], True),
}


@pytest.mark.parametrize("case", sorted(_TERMINATION_CASES))
def test_walker_termination_and_physics_match_gymnasium(walker, gym_walker, case):
    qpos, fell = _TERMINATION_CASES[case]
    qvel = np.random.default_rng(1).uniform(-0.1, 0.1, 9)
    action = _actions(1, 6, seed=2)[0]
    after = walker.step(walker.reset_to(qpos, qvel), action)
    height, angle = float(after.final_obs[0]), float(after.final_obs[1])
    assert bool(after.terminated) == fell == (not (0.8 < height < 2.0 and -1.0 < angle < 1.0))
    assert float(after.done) == float(fell) and float(after.truncated) == 0.0
    # Gymnasium end to end (its XML on CPU MuJoCo, f64) from the same airborne state.
    gym_walker.set_state(_gym_qpos(walker.env, qpos), qvel)
    gym_obs, gym_reward, gym_terminated, _, _ = gym_walker.step(action.astype(np.float64))
    assert gym_terminated == fell
    assert float(after.reward) == pytest.approx(gym_reward, abs=1e-3)
    np.testing.assert_allclose(after.final_obs, gym_obs, atol=1e-3)


def _contact_states(model, n, seed=0):
    """Walker states from CPU MuJoCo rollouts after landing (feet on the floor, contacts active)."""
    rng, data, states = np.random.default_rng(seed), mujoco.MjData(model), []
    while len(states) < n:
        mujoco.mj_resetData(model, data)
        data.qpos[:] += rng.uniform(-5e-3, 5e-3, 9)
        for t in range(400):
            data.ctrl[:] = rng.uniform(-1, 1, 6)
            mujoco.mj_step(model, data)
            if t > 60 and t % 40 == 0 and data.ncon > 0 and data.qpos[1] > -0.3 and abs(data.qpos[2]) < 0.7:
                states.append((data.qpos.copy(), data.qvel.copy()))
    return states[:n]


def test_walker_mjx_matches_cpu_mujoco_with_contacts(walker):
    """Tuned MJX (f32) vs converged f64 CPU MuJoCo on the same XML, one env step from a contact state.

    The tolerances are about 10x the one-step qvel differences between solver settings that
    BENCHMARKS.md's "Env step" section lists (qvel changes by O(10) per step); qpos moves by
    qvel * dt, so its tolerance is qvel's times about dt.
    """
    ref = copy.deepcopy(walker.env.sys.mj_model)
    ref.opt.iterations, ref.opt.ls_iterations, ref.opt.tolerance = 200, 200, 1e-12
    data = mujoco.MjData(ref)
    for qpos, qvel in _contact_states(ref, 6):
        action = _actions(1, 6, seed=int(1e3 * abs(qpos[0])))[0]
        after = walker.step(walker.reset_to(qpos, qvel), action)
        assert float(after.done) == 0.0
        ours = after.pipeline_state
        mujoco.mj_resetData(ref, data)
        data.qpos[:], data.qvel[:], data.ctrl[:] = qpos, qvel, action
        mujoco.mj_step(ref, data, nstep=4)
        np.testing.assert_allclose(ours.qpos, data.qpos, atol=1e-4)
        np.testing.assert_allclose(ours.qvel, data.qvel, atol=1e-2)


@pytest.fixture(scope="module")
def walker_mjx():
    """Walker2d with MJX's own solver (--mjx-step): the Newton while loop, jax.scipy's Cholesky."""
    return _harness(envs.make("walker2d", episode_length=EPISODE_LENGTH, mjx_step=True))


@pytest.mark.parametrize("step", ["default", "fixed-loop"])
def test_default_step_and_its_fixed_loop_are_mjx_own_physics(walker, walker_mjx, step):
    """From contact states: the Newton loop of fixed length alone (4 guarded trips) gives MJX's
    while loop's physics bit for bit; walker2d's default step (that loop and the factorisations
    written out) is within 3e-5 of each field's largest value (f32 rounding, through a contact
    Hessian's conditioning). The default step has no while loop and no LAPACK call left (on the
    CPU, at XLA optimisation level 0 as compiled here); the batched case, where envs stop at
    different trips, is the next test's."""
    if step == "default":
        h, tolerance = walker, 3e-5
    else:
        env = envs.make("walker2d", episode_length=EPISODE_LENGTH, cholesky="library")
        h, tolerance = SimpleNamespace(env=env, step=_compile(env.step, walker.reset_to(env.sys.init_q, np.zeros(9)),
                                                              jnp.zeros(6))), None
    ref = copy.deepcopy(walker.env.sys.mj_model)
    for i, (qpos, qvel) in enumerate(_contact_states(ref, 4)):
        states = {"mjx": walker_mjx.reset_to(qpos, qvel), step: walker.reset_to(qpos, qvel)}  # resets run no solver
        for action in jnp.asarray(_actions(3, 6, seed=i)):
            states = {"mjx": walker_mjx.step(states["mjx"], action), step: h.step(states[step], action)}
            for field in ("qpos", "qvel", "qacc"):
                got, want = (np.asarray(getattr(states[k].pipeline_state, field)) for k in (step, "mjx"))
                if tolerance is None:
                    np.testing.assert_array_equal(got, want)
                else:
                    np.testing.assert_allclose(got, want, rtol=0, atol=tolerance * float(np.max(np.abs(want))))
    state = states["mjx"]
    jaxpr = lambda env: str(jax.make_jaxpr(env.step)(state, jnp.zeros(6)))  # noqa: E731
    assert "while[" in jaxpr(walker_mjx.env) and "while[" not in jaxpr(h.env)
    if step == "default":
        lowered = lambda env: jax.jit(env.step).lower(state, jnp.zeros(6)).as_text()  # noqa: E731
        assert "lapack_spotrf" in lowered(walker_mjx.env) and "lapack_" not in lowered(walker.env)


def test_fixed_loop_equals_while_loop_where_envs_stop_at_different_trips():
    """The walker test above has nearly every env use all 4 trips; here each element stops
    at its own count (0 to 5), batched and unbatched, and the swap is undone afterwards."""
    from mujoco.mjx._src import solver as mjx_solver

    def loop(lax, limit):  # counts to `limit`, doubling a float on the way (in a scan, as MJX's line search)
        def body(c):
            doubled = lax.scan(lambda a, _: (a * 2.0, None), c[1], None, length=1)[0]
            return c[0] + 1, doubled + c[0]

        return lax.while_loop(lambda c: c[0] < limit, body, (jnp.int32(0), 1.5))

    limits = jnp.array([0, 1, 3, 5, 2], jnp.int32)
    want = [jax.vmap(lambda k: loop(jax.lax, k))(limits), loop(jax.lax, jnp.int32(3))]
    with mjx_patches.fixed_newton_loop(5):
        got = [jax.vmap(lambda k: loop(mjx_solver.jax.lax, k))(limits), loop(mjx_solver.jax.lax, jnp.int32(3))]
    assert mjx_solver.jax is jax
    for w, g in zip(want, got):
        for a, b in zip(w, g):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_fixed_solver_loop_refuses_to_replace_nothing():
    from mujoco.mjx._src import solver as mjx_solver

    with pytest.raises(ValueError, match="at least 1"):
        with mjx_patches.fixed_newton_loop(0):
            pass
    with pytest.raises(RuntimeError, match="no jax.lax.while_loop"):
        with mjx_patches.fixed_newton_loop(4):
            jax.make_jaxpr(jnp.sin)(1.0)
    assert mjx_solver.jax is jax


# -- Humanoid: brax's definition ------------------------------------------------

def _com_x(model, pipeline_state):
    mass = model.body_mass[1:]
    return float(np.sum(mass * np.asarray(pipeline_state.xipos)[1:, 0]) / mass.sum())


def test_humanoid_sizes_reward_terms(humanoid):
    env, model = humanoid.env, humanoid.env.sys.mj_model
    assert (env.observation_size, env.action_size) == (244, 17)
    assert env.dt == pytest.approx(0.015)
    before = humanoid.reset_to(env.sys.init_q, np.zeros(23))
    assert before.obs.shape == (244,)
    action = _actions(1, 17, seed=3)[0]
    after = humanoid.step(before, action)
    # brax maps [-1, 1] onto each actuator's ctrlrange; the cost is on the mapped control.
    lo, hi = model.actuator_ctrlrange.T
    ctrl = lo + (action + 1) * (hi - lo) / 2
    np.testing.assert_allclose(after.pipeline_state.ctrl, ctrl, rtol=1e-6, atol=1e-7)
    # Forward velocity: of the whole-body centre of mass (MJX's xipos, body masses).
    velocity = (_com_x(model, after.pipeline_state) - _com_x(model, before.pipeline_state)) / env.dt
    expected = 1.25 * velocity + 5.0 - 0.1 * np.sum(ctrl.astype(np.float64) ** 2)
    assert float(after.reward) == pytest.approx(expected, abs=1e-3)
    assert float(after.metrics.episode_forward_velocity) == pytest.approx(velocity, abs=1e-3)
    assert float(after.terminated) == 0.0


def _quat_about_y(angle):
    return [np.cos(angle / 2), 0.0, np.sin(angle / 2), 0.0]


@pytest.mark.parametrize("case", ["standing", "too_high", "lying_low"])
def test_humanoid_termination_on_torso_height(humanoid, case):
    """brax: terminated iff the torso height leaves (1.0, 2.0)."""
    qpos = np.array(humanoid.env.sys.init_q)
    if case == "too_high":
        qpos[2] = 2.3
    elif case == "lying_low":
        qpos[2], qpos[3:7] = 0.5, _quat_about_y(np.pi / 2)
    after = humanoid.step(humanoid.reset_to(qpos, np.zeros(23)), np.zeros(17))
    torso_z = float(after.final_obs[0])  # obs starts with the root (torso) height
    assert float(after.terminated) == float(case != "standing") == float(not 1.0 < torso_z < 2.0)
    assert float(after.done) == float(after.terminated) and float(after.truncated) == 0.0


# -- auto-reset, truncation, metrics, quarantine (shared logic) -----------------

def _leaves_close(a, b, atol):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(y, np.float64), atol=atol, rtol=0)


def _walker_velocity(env, state, action):
    """Per-step forward velocity implied by the (separately verified) Walker2d reward."""
    return float(state.reward) - 1.0 + 1e-3 * float(np.sum(np.square(action)))


def test_truncation_at_episode_length_and_metrics(walker):
    env = walker.env
    state = walker.reset_to(env.sys.init_q, np.zeros(9))
    actions = _actions(EPISODE_LENGTH, 6, seed=4)
    rewards, velocities, states = [], [], [state]
    for t, a in enumerate(actions, start=1):
        state = walker.step(state, a)
        states.append(state)
        rewards.append(float(state.reward))
        velocities.append(_walker_velocity(env, state, a))
        assert float(state.terminated) == 0.0 and float(state.valid) == 1.0
        if t < EPISODE_LENGTH:
            assert int(state.step_count) == t and float(state.done) == 0.0
            np.testing.assert_array_equal(state.final_obs, state.obs)
            assert float(state.metrics.episode_return) == pytest.approx(sum(rewards), abs=1e-4)
    assert float(state.truncated) == 1.0 and float(state.done) == 1.0
    assert int(state.step_count) == 0 and int(state.metrics.episodes) == 1
    m = state.metrics
    assert int(m.completed_length) == EPISODE_LENGTH and int(m.episode_length) == 0
    assert float(m.completed_return) == pytest.approx(sum(rewards), abs=1e-4)
    assert float(m.completed_forward_velocity) == pytest.approx(np.mean(velocities), abs=1e-3)
    assert float(m.episode_return) == 0.0
    # final_obs is the true next obs: the same step without the time limit (step_count rewound).
    rewound = walker.step(states[-2].replace(step_count=jnp.int32(0)), actions[-1])
    np.testing.assert_allclose(state.final_obs, rewound.obs, atol=1e-6)
    assert not np.allclose(state.final_obs, state.obs)


def test_terminated_has_priority_over_truncated(walker):
    qpos, _ = _TERMINATION_CASES["too_high"]
    state = walker.reset_to(qpos, np.zeros(9)).replace(step_count=jnp.int32(EPISODE_LENGTH - 1))
    state = walker.step(state, np.zeros(6))
    assert (float(state.terminated), float(state.truncated), float(state.done)) == (1.0, 0.0, 1.0)


@pytest.mark.parametrize("name", ["walker", "humanoid"])
def test_auto_reset_is_fresh_and_exact(request, name):
    h = request.getfixturevalue(name)
    env, noise = h.env, h.env.reset_noise_scale
    state = h.reset_to(env.sys.init_q, np.zeros(env.sys.qd_size()), rng=jax.random.PRNGKey(7))
    actions = _actions(3 * EPISODE_LENGTH, env.action_size, seed=5)
    starts = []
    for a in actions:
        state = h.step(state, a)
        if float(state.done):
            starts.append(state)
    assert len(starts) == 3
    qpos = np.stack([np.asarray(s.pipeline_state.qpos) for s in starts])
    qvel = np.stack([np.asarray(s.pipeline_state.qvel) for s in starts])
    # Fresh draws: all distinct, within brax's reset noise around qpos0.
    assert len({tuple(q) for q in np.round(qpos, 7)}) == 3
    if name == "walker":  # humanoid's quaternion is renormalised after the draw
        assert np.all(np.abs(qpos - np.asarray(env.sys.init_q)) <= noise + 1e-7)
    assert np.all(np.abs(qvel) <= noise + 1e-7)
    # The cheap resets, the in-step one and reset_to's (kinematics on make_data's state), equal a
    # full pipeline_init (a forward pass) at the same qpos/qvel, and step identically.
    pipeline_init = _compile(env._brax.pipeline_init, qpos[0], qvel[0])
    for fresh in starts:
        started = h.reset_to(fresh.pipeline_state.qpos, fresh.pipeline_state.qvel)
        ps = pipeline_init(fresh.pipeline_state.qpos, fresh.pipeline_state.qvel)
        full = started.replace(pipeline_state=ps, obs=env._obs(ps, jnp.zeros(env.action_size)))
        reference = h.step(full, actions[0])
        for cheap in (fresh, started):
            np.testing.assert_allclose(cheap.obs, full.obs, atol=1e-5)
            _leaves_close((cheap.pipeline_state.x, cheap.pipeline_state.xd),
                          (full.pipeline_state.x, full.pipeline_state.xd), 1e-5)
            stepped = h.step(cheap, actions[0])
            # 1e-5: the auto-reset renormalises humanoid's already-unit quaternion, moving its last bits.
            _leaves_close((stepped.pipeline_state.qpos, stepped.pipeline_state.qvel),
                          (reference.pipeline_state.qpos, reference.pipeline_state.qvel), 1e-5)
            _leaves_close((stepped.obs, stepped.reward), (reference.obs, reference.reward), 1e-4)
        stepped = h.step(started, actions[0])  # reset_to's state steps bit for bit as pipeline_init's
        for ours, theirs in [(stepped.pipeline_state.qpos, reference.pipeline_state.qpos),
                             (stepped.pipeline_state.qvel, reference.pipeline_state.qvel),
                             (stepped.obs, reference.obs), (stepped.reward, reference.reward)]:
            np.testing.assert_array_equal(ours, theirs)


@pytest.mark.parametrize("name", ["walker2d", "humanoid"])
def test_a_reset_runs_no_constraint_solve(name):
    """reset builds its state with kinematics: no while loop (MJX's Newton solver) and no
    factorisation in it, so that the programs that reset (init, the evaluation) hold none."""
    text = str(jax.make_jaxpr(envs.make(name).reset)(jax.random.PRNGKey(0)))
    assert "while[" not in text and "cholesky" not in text and "lu[" not in text


@pytest.mark.parametrize("poison", [np.nan, np.inf])
def test_nonfinite_state_is_quarantined(walker, poison):
    state = walker.step(walker.reset_to(walker.env.sys.init_q, np.zeros(9)), np.zeros(6))
    ps = state.pipeline_state
    qvel = ps.qvel.at[4].set(poison)
    qpos = ps.qpos.at[2].set(poison) if np.isnan(poison) else ps.qpos
    bad = state.replace(pipeline_state=ps.replace(qpos=qpos, q=qpos, qvel=qvel, qd=qvel))
    out = walker.step(bad, np.zeros(6))
    assert float(out.valid) == 0.0
    assert (float(out.done), float(out.terminated), float(out.truncated)) == (0.0, 0.0, 0.0)
    assert int(out.metrics.nonfinite_resets) == 1 and int(out.metrics.episodes) == 0
    assert int(out.step_count) == 0 and float(out.metrics.episode_return) == 0.0
    for leaf in jax.tree_util.tree_leaves((out.obs, out.final_obs, out.reward, out.pipeline_state)):
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    fresh = walker.reset_to(out.pipeline_state.qpos, out.pipeline_state.qvel)
    np.testing.assert_allclose(out.obs, fresh.obs, atol=1e-5)
    nxt = walker.step(out, np.zeros(6))
    assert float(nxt.valid) == 1.0 and int(nxt.metrics.nonfinite_resets) == 1
