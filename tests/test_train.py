"""SAC trainer: runs write their files, are deterministic, resume exactly, and learn."""

from __future__ import annotations

import dataclasses
import os

import jax
import numpy as np
import pytest

from qdrl_jax import precision, replay, train
from qdrl_jax.checkpoint import Checkpointer
from qdrl_jax.cli import build_parser, explicit_flags, run, run_cli
from qdrl_jax.config import Config
from qdrl_jax.runlog import read_jsonl
from qdrl_jax.train import make_train, with_env_defaults
from qdrl_jax.validate import validate

TIMING_KEYS = {"sps", "wall_s"}
EVAL_KEYS = {"eval_return", "eval_forward_velocity"}  # a run evaluates at its own last chunk

def point(**kw) -> Config:
    return with_env_defaults(Config(), {"env": "point", **kw})


def final_state(run_dir: str, config: Config):
    ckpt = Checkpointer(os.path.join(run_dir, "checkpoints"))
    like = jax.eval_shape(make_train(config).init, jax.random.PRNGKey(config.seed))
    state = ckpt.restore(ckpt.latest_step(), like)
    ckpt.close()
    return state


def deterministic_rows(run_dir: str, drop=()):
    rows = read_jsonl(os.path.join(run_dir, "metrics.jsonl"))
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS | set(drop)} for r in rows]


def test_same_seed_gives_identical_metrics(tmp_path):
    config = point(total_steps=4000)
    for name in ("a", "b"):
        run(dataclasses.replace(config, out=str(tmp_path / name)), log=lambda *_: None)
    assert deterministic_rows(str(tmp_path / "a")) == deterministic_rows(str(tmp_path / "b"))
    other = dataclasses.replace(config, seed=1, out=str(tmp_path / "c"))
    run(other, log=lambda *_: None)
    assert deterministic_rows(str(tmp_path / "a")) != deterministic_rows(str(tmp_path / "c"))


@pytest.mark.parametrize("overlap", [False, True], ids=["serial", "overlap"])
def test_resume_is_bit_identical(tmp_path, overlap):
    # With overlap_env_step the state carries the held-back transitions, which must resume too.
    full = point(total_steps=4000, checkpoint_every=3, overlap_env_step=overlap, out=str(tmp_path / "full"))
    run(full, log=lambda *_: None)
    half = dataclasses.replace(full, total_steps=2000, out=str(tmp_path / "split"))
    run(half, log=lambda *_: None)
    assert run_cli(["--resume", "--out", str(tmp_path / "split"), "--total-steps", "4000"]) == 0
    a, b = final_state(str(tmp_path / "full"), full), final_state(str(tmp_path / "split"), full)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    rows = lambda d: deterministic_rows(str(tmp_path / d), drop=EVAL_KEYS)  # noqa: E731
    assert rows("full") == rows("split")
    episodes = lambda d: (tmp_path / d / "episodes.csv").read_text()  # noqa: E731
    assert episodes("full") == episodes("split")


@pytest.mark.parametrize("quantum, overlap", [(False, False), (True, False), (False, True)],
                         ids=["classical", "quantum", "classical-overlap"])
def test_sac_learns_point_task(tmp_path, quantum, overlap):
    # Random actions score about -55 on this task; a policy that heads for the target about -5.
    config = point(quantum=quantum, overlap_env_step=overlap, total_steps=12000, out=str(tmp_path / "run"))
    trainer = make_train(config)
    untrained = trainer.init(jax.random.PRNGKey(0))
    before = float(np.mean(jax.jit(trainer.evaluate)(untrained, jax.random.PRNGKey(1))["return"]))
    summary = run(config, log=lambda *_: None)
    assert summary["eval_return"] > -15.0, (before, summary["eval_return"])
    assert summary["eval_return"] > before + 20.0


def test_step_option_flags_reach_the_training_envs():
    """--solver-loop, --cholesky and --substeps build the trainer's envs with those options (their
    physics against the defaults is tests/test_envs.py's); an explicit make_env option still wins."""
    args = build_parser().parse_args(["--solver-loop", "fixed", "--cholesky", "inline", "--substeps", "unrolled"])
    config = with_env_defaults(Config(), explicit_flags(args))
    validate(config, backend="cpu")  # (on a GPU, the inline Cholesky needs --no-gpu-graphs)
    env = train.make_env(config)
    assert (env.solver_loop, env.cholesky, env.substeps) == ("fixed", "inline", "unrolled")
    assert train.make_env(config, substeps="scan").substeps == "scan"
    mjx_own = train.make_env(Config())  # the class defaults, as envs.make's
    assert (mjx_own.solver_loop, mjx_own.cholesky, mjx_own.substeps) == ("while", "library", "scan")


def test_walker2d_defaults_record_the_env_step_whole_and_humanoid_keeps_mjx_own():
    """`--env walker2d` trains with the fixed Newton loop and the inline factorisations, which on a
    GPU pass validate and make the loops over env steps hide their length (so the whole env step
    records into the graphs); humanoid, too large to inline, keeps MJX's own step."""
    from qdrl_jax import graphs

    walker = with_env_defaults(Config(), explicit_flags(build_parser().parse_args(["--env", "walker2d"])))
    assert (walker.solver_loop, walker.cholesky, walker.substeps) == ("fixed", "inline", "scan")
    env = train.make_env(walker)
    assert (env.solver_loop, env.cholesky) == ("fixed", "inline")
    validate(walker, backend="gpu")
    assert graphs.device_env_loops(walker, backend="gpu") and not graphs.device_env_loops(walker, backend="cpu")
    humanoid = with_env_defaults(Config(), explicit_flags(build_parser().parse_args(["--env", "humanoid"])))
    assert (humanoid.solver_loop, humanoid.cholesky) == ("while", "library")
    validate(humanoid, backend="gpu")
    assert not graphs.device_env_loops(humanoid, backend="gpu")
    back = with_env_defaults(Config(), explicit_flags(build_parser().parse_args(
        ["--env", "walker2d", "--solver-loop", "while", "--cholesky", "library"])))
    assert (back.solver_loop, back.cholesky) == ("while", "library")  # flags still win


def test_overlap_env_step_only_delays_the_insert():
    """overlap_env_step holds each env step's transitions back until the next step. After the
    prefill and after one train step (whose actions both modes draw from the same policy), the envs
    are as without it, and the replay plus the held-back rows is the replay without it, bit for bit."""
    config = point(learning_starts=96, num_envs=16, steps_per_chunk=1, updates_per_step=2, batch_size=8)
    serial, overlap = (make_train(dataclasses.replace(config, overlap_env_step=o)) for o in (False, True))
    assert overlap.prefill_steps == serial.prefill_steps == 6
    states = {}
    for name, trainer in (("serial", serial), ("overlap", overlap)):
        state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
        states[name, "init"] = state
        states[name, "chunk"] = jax.jit(trainer.chunk)(state)[0]
    assert not hasattr(states["serial", "init"], "pending")  # the serial state's tree is as before the option
    assert int(states["overlap", "init"].buffer.size) == 5 * 16
    equal = lambda a, b: all(np.array_equal(x, y) for x, y in  # noqa: E731
                             zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True))
    for when in ("init", "chunk"):
        a, b = states["serial", when], states["overlap", when]
        assert equal(a.buffer, replay.insert(b.buffer, b.pending)), when
        assert equal(a.env_state, b.env_state) and equal(a.sac.obs_stats, b.sac.obs_stats), when
        assert int(a.env_steps) == int(b.env_steps) and int(a.episodes) == int(b.episodes)
    assert equal(states["serial", "init"].sac, states["overlap", "init"].sac)
    # The updates learned from the replay before the step's env step, with the pre-step statistics.
    init = states["overlap", "init"]
    _, _, k_upd = jax.random.split(init.rng, 3)
    k_sample, k_loss = jax.random.split(k_upd)
    batches = replay.sample(replay.insert(init.buffer, init.pending), k_sample, (2, 8))
    learned, _ = jax.jit(overlap.sac.update_many)(init.sac, batches, k_loss)
    after = states["overlap", "chunk"].sac
    assert equal((learned.actor_params, learned.critic_params, learned.log_alpha),
                 (after.actor_params, after.critic_params, after.log_alpha))
    assert not equal(states["serial", "chunk"].sac.actor_params, after.actor_params)


def test_existing_run_dir_is_not_overwritten(tmp_path, capsys):
    out = str(tmp_path / "run")
    assert run_cli(["--env", "point", "--total-steps", "1000", "--out", out]) == 0
    before = (tmp_path / "run" / "metrics.jsonl").read_text()
    assert run_cli(["--env", "point", "--total-steps", "1000", "--out", out]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert (tmp_path / "run" / "metrics.jsonl").read_text() == before


def test_training_clis_default_to_highest_matmul_precision():
    """On a GPU the process default is TF32-like; training must not inherit it unasked."""
    before = jax.config.jax_default_matmul_precision
    try:
        jax.config.update("jax_default_matmul_precision", None)
        assert precision.use_training_precision() == "highest"
        assert jax.config.jax_default_matmul_precision == "highest"
        # a user's choice (JAX_DEFAULT_MATMUL_PRECISION, which jax reads into its config at
        # import, or a jax.config.update) is left alone
        jax.config.update("jax_default_matmul_precision", "tensorfloat32")
        assert precision.use_training_precision() == "tensorfloat32"
    finally:
        jax.config.update("jax_default_matmul_precision", before)
