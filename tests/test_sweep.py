"""Sweeps: every member of one vmapped program is the run that its seed and config give alone.

What holds exactly and what only closely (XLA:CPU, jax 0.10): the random prefill (env, RNG
streams, replay ring, observation statistics) is bit-identical under vmap, as are every
integer count. The SAC updates are not: XLA compiles the batched program with other fusions
(the gradient reductions fused with Adam's update into different YNNPACK/loop kernels, scalar
factors folded in another order), which moves some parameters by a float32 ulp from the first
update on (checked op by op: every forward pass and plain gradient still matches), and
the closed RL loop then amplifies that chaotically (about 1e-2 relative after a few hundred
updates). So the comparison runs few updates and uses a tolerance far below the effect of the
swept hyper-parameter, which the test also checks.
"""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from qdrl_jax import sweep, sweep_cli
from qdrl_jax.checkpoint import Checkpointer, load_policy
from qdrl_jax.config import Config
from qdrl_jax.runlog import read_jsonl
from qdrl_jax.sac import default_hparams
from qdrl_jax.train import with_env_defaults

LRS = (3e-3, 3e-4)
SEEDS = (0, 1)
CHUNKS, EVAL_EVERY = 3, 2  # segments of 2 chunks: the second one is the masked short tail
# LLVM's optimisation level changes how fast the code runs, not what the HLO computes; level 0
# halves XLA:CPU compile times, which dominate these tests.
FAST_COMPILE = {"xla_backend_optimization_level": 0}


def point(**kw) -> Config:
    # 10 steps x 4 updates per chunk keep the run short enough that roundoff stays small.
    return with_env_defaults(Config(), {"env": "point", "steps_per_chunk": 10, "total_steps": 512 + 16 * 10 * CHUNKS,
                                        "eval_every": EVAL_EVERY, "eval_episodes": 4, **kw})


def alone(trainer, config: Config):
    """The single run as cli.run drives it: PRNGKey(seed) split, one jitted chunk at a time."""
    k_train, k_eval = jax.random.split(jax.random.PRNGKey(config.seed))
    fns = _jitted(trainer)
    state = fns["init"](k_train, default_hparams(config))
    prefill = state
    evals = {}
    for c in range(1, trainer.num_chunks + 1):
        state, _ = fns["chunk"](state)
        if c % config.eval_every == 0 or c == trainer.num_chunks:
            evals[c] = np.asarray(fns["evaluate"](state, jax.random.fold_in(k_eval, c))["return"])
    return prefill, state, evals


_CACHE: dict = {}


def _jitted(trainer):
    # One compile per function shared by all members: hparams enter as arguments, not constants.
    # The entry holds the trainer too: otherwise a collected trainer's id could be reused by a new
    # one, which would then get the old one's functions.
    if id(trainer) not in _CACHE:
        _CACHE[id(trainer)] = (trainer, {name: jax.jit(getattr(trainer, name), compiler_options=FAST_COMPILE)
                                         for name in ("init", "chunk", "evaluate")})
    return _CACHE[id(trainer)][1]


def leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_members_equal_their_runs_alone(tmp_path):
    config = point(out=str(tmp_path / "sweep"))
    sw = sweep.make_sweep(config, {"actor_lr": list(LRS)}, SEEDS, compiler_options=FAST_COMPILE)
    assert [(m.config.actor_lr, m.seed) for m in sw.members] == [(lr, s) for lr in LRS for s in SEEDS]
    assert sw.num_segments == 2 and sw.trainer.num_chunks == CHUNKS
    batched_prefill = sw.init(sw.train_keys, sw.hparams)
    lines = []
    summary = sweep_cli.run_sweep(config, sweep=sw, log=lambda *_: None, progress=lines.append)
    assert len(lines) == sw.num_segments and "segment 2/2" in lines[-1]

    out = tmp_path / "sweep"
    finals = {}
    for m in sw.members:
        run_dir = out / "members" / m.name
        saved = json.loads((run_dir / "config.json").read_text())
        assert saved["seed"] == m.seed and saved["actor_lr"] == m.config.actor_lr
        prefill, state, evals = alone(sw.trainer, m.config)
        # Exact: everything before the first SAC update.
        for a, b in zip(leaves(prefill), leaves(sweep.member_slice(batched_prefill, m.index))):
            np.testing.assert_array_equal(a, b)
        rows = read_jsonl(str(run_dir / "metrics.jsonl"))
        assert [r["chunk"] for r in rows] == list(range(1, CHUNKS + 1))
        assert [r["env_steps"] for r in rows] == [512 + 160 * c for c in range(1, CHUNKS + 1)]
        assert rows[-1]["episodes"] == int(state.episodes)
        logged = {r["chunk"]: r["eval_return"] for r in rows if "eval_return" in r}
        assert sorted(logged) == sorted(evals) == [EVAL_EVERY, CHUNKS]
        for c, ret in evals.items():
            np.testing.assert_allclose(logged[c], ret.mean(), rtol=1e-4)
        # Close: the member's final checkpoint against the state of the run alone.
        ckpt = Checkpointer(str(run_dir / "checkpoints"))
        restored = ckpt.restore(ckpt.latest_step(), jax.eval_shape(sw.trainer.init, jax.random.PRNGKey(0)))
        ckpt.close()
        assert int(restored.chunk) == CHUNKS and int(restored.env_steps) == int(state.env_steps)
        for a, b in zip(leaves(state.sac.actor_params) + leaves(state.sac.critic_params),
                        leaves(restored.sac.actor_params) + leaves(restored.sac.critic_params)):
            np.testing.assert_allclose(b, a, rtol=1e-4, atol=1e-6)
        assert float(restored.sac.hparams["actor_lr"]) == np.float32(m.config.actor_lr)
        policy, info = load_policy(str(run_dir), jax.tree_util.tree_map(np.zeros_like, restored.sac))
        assert (info["env_steps"], info["chunk"]) == (int(restored.env_steps), CHUNKS)
        for got, want in zip(leaves((policy.actor_params, policy.obs_stats)),
                             leaves((restored.sac.actor_params, restored.sac.obs_stats))):
            np.testing.assert_array_equal(got, want)
        # policy_best.msgpack: the member's best evaluation, and the summary's three figures.
        best_chunk = max(logged, key=logged.get)
        _, best = load_policy(str(run_dir), jax.tree_util.tree_map(np.zeros_like, restored.sac), "best")
        assert best["chunk"] == best_chunk and best["eval_return"] == pytest.approx(logged[best_chunk], rel=1e-6)
        member = next(s for s in summary["members"] if s["name"] == m.name)
        assert member["best_eval_return"] == pytest.approx(max(logged.values()), rel=1e-6)
        assert member["final_eval_return"] == pytest.approx(logged[CHUNKS], rel=1e-6)
        assert member["last3_eval_return"] == pytest.approx(np.mean(list(logged.values())), rel=1e-6)
        on_disk = json.loads((run_dir / "summary.json").read_text())  # the member's, as a run's
        assert on_disk == {"env_steps": int(state.env_steps), "episodes": int(state.episodes), "evaluations": 2,
                           **{k: pytest.approx(member[k], rel=1e-6) for k in
                              ("final_eval_return", "best_eval_return", "last3_eval_return")},
                           "best_eval_env_steps": 512 + 160 * best_chunk}
        finals[m.name] = np.concatenate([x.ravel() for x in leaves(state.sac.actor_params)])

    # The tolerance is far below what the swept learning rate changes.
    for seed in SEEDS:
        gap = np.max(np.abs(finals[f"c0-s{seed}"] - finals[f"c1-s{seed}"]))
        assert gap > 1e-3, gap

    written = json.loads((out / "summary.json").read_text())
    assert [c["label"] for c in written["configs"]] == [f"actor_lr={lr:g}" for lr in LRS]
    for c in summary["configs"]:
        finals_c = [m["final_eval_return"] for m in summary["members"] if m["config_index"] == c["config_index"]]
        assert c["final_eval_return"]["mean"] == pytest.approx(np.mean(finals_c))
        lo, hi = c["final_eval_return"]["mean_ci"]
        assert min(finals_c) <= lo <= hi <= max(finals_c)
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["grid"] == {"actor_lr": list(LRS)} and meta["seeds"] == list(SEEDS)


def test_averaged_actor_rates_share_one_training(tmp_path):
    """--actor-ema 1,r in one program: the members train alike (the rate only moves the average),
    and each member's policy files hold its own average, as its checkpoint does."""
    config = point(out=str(tmp_path / "sweep"))  # the grid turns the average on
    sw = sweep.make_sweep(config, {"actor_ema": [1.0, 0.05]}, [0], compiler_options=FAST_COMPILE)
    sweep_cli.run_sweep(config, sweep=sw, log=lambda *_: None, progress=lambda *_: None)
    drop = {"eval_return", "eval_forward_velocity", "sps", "wall_s"}
    rows, evals, finals = {}, {}, {}
    for name in ("c0-s0", "c1-s0"):
        run_dir = tmp_path / "sweep" / "members" / name
        logged = read_jsonl(str(run_dir / "metrics.jsonl"))
        rows[name] = [{k: v for k, v in r.items() if k not in drop} for r in logged]
        evals[name] = [r["eval_return"] for r in logged if "eval_return" in r]
        ckpt = Checkpointer(str(run_dir / "checkpoints"))
        like = jax.eval_shape(sw.trainer.init, jax.random.PRNGKey(0))
        restored = ckpt.restore(ckpt.latest_step(), like).sac
        ckpt.close()
        policy, _ = load_policy(str(run_dir), jax.tree_util.tree_map(np.zeros_like, restored), "latest")
        for got, want in zip(leaves(policy.actor_params), leaves(restored.ema_actor_params)):
            np.testing.assert_array_equal(got, want)
        finals[name] = restored
    assert rows["c0-s0"] == rows["c1-s0"] and evals["c0-s0"] != evals["c1-s0"]
    for got, want in zip(leaves(finals["c0-s0"].ema_actor_params), leaves(finals["c0-s0"].actor_params)):
        np.testing.assert_array_equal(got, want)  # rate 1: the average is the latest actor


def test_cli_parses_grids_and_rejects_static_sweeps(capsys):
    config, grid, seeds, _ = sweep_cli.parse_args(
        ["--env", "point", "--seeds", "3", "--seed", "4", "--circuit-lr", "3e-4,1e-3", "--tau", "0.01,0.02",
         "--num-envs", "8", "--quantum"])
    assert grid == {"circuit_lr": [3e-4, 1e-3], "tau": [0.01, 0.02]} and seeds == [4, 5, 6]
    assert config.quantum and config.num_envs == 8 and config.circuit_lr == 3e-4 and config.gamma == 0.95
    members = sweep.plan(config, grid, seeds)
    assert len(members) == 12 and len({(m.config.circuit_lr, m.config.tau, m.seed) for m in members}) == 12
    assert sweep_cli.parse_args(["--seeds", "2,7"])[2] == [2, 7]
    with pytest.raises(SystemExit) as stop:
        sweep_cli.main(["--env", "point", "--num-envs", "8,16"])
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and len(err) == 1 and "num_envs is static" in err[0], err
    with pytest.raises(sweep.SweepError, match="cannot sweep batch_size"):
        sweep.plan(config, {"batch_size": [32, 64]}, [0])
    with pytest.raises(sweep.SweepError, match="distinct"):
        sweep.plan(config, {}, [1, 1])
    with pytest.raises(sweep.SweepError, match="use 1 as the control"):
        sweep.plan(config, {"actor_ema": [0.0, 0.01]}, [0])


def test_segments_must_line_up_with_evaluations():
    config = point(eval_every=2, total_steps=512 + 160 * 6)  # 6 chunks: evaluations after 2, 4 and 6
    with pytest.raises(sweep.SweepError, match="must divide"):
        sweep.make_sweep(config, {}, [0], segment_chunks=4)
    assert sweep.make_sweep(config, {}, [0]).segment_chunks == 2


@pytest.mark.parametrize("quantum", [False, True])
def test_the_sweep_compiles_training_and_evaluation_with_their_own_options(monkeypatch, quantum):
    """On a GPU (faked here, with the env loops hidden as where the env step records whole) the
    segments, init and an MLP policy's evaluation get the graph options, a circuit's evaluation
    XLA's defaults, each with the caller's options after them."""
    from qdrl_jax import cuda_graphs

    seen, real_jit, real_make_train = [], jax.jit, sweep.make_train

    def recording_jit(fn, compiler_options=None, **kw):  # make_train's env jits pass none
        if compiler_options is not None:
            seen.append(compiler_options)
        return real_jit(fn, compiler_options=compiler_options, **kw)

    monkeypatch.setattr(cuda_graphs, "compiler_options", lambda backend=None: {"graphs": 1})
    monkeypatch.setattr(sweep, "make_train", lambda config: real_make_train(config, hide_env_loops=True))
    monkeypatch.setattr(sweep.jax, "jit", recording_jit)
    sweep.make_sweep(point(quantum=quantum), {}, [0], compiler_options=FAST_COMPILE)
    init, segment, evaluate = seen
    assert init == segment == {"graphs": 1, **FAST_COMPILE}
    assert evaluate == ({} if quantum else {"graphs": 1}) | FAST_COMPILE


def test_ctrl_c_stops_a_sweep_after_its_segment_and_each_member_resumes_as_a_run(tmp_path):
    """The first SIGINT lets the segment finish, writes every member's checkpoint and policy at
    that chunk (no sweep summary: the sweep did not finish), and exits as interrupted; a member
    then trains on alone as a qdrl-train run, to the sweep's length."""
    import os
    import signal

    from qdrl_jax import cli

    config = point(out=str(tmp_path / "sweep"))  # 3 chunks in segments of 2

    def progress(line):  # after the first segment, as a user's Ctrl-C
        if not sent:
            sent.append(line)
            os.kill(os.getpid(), signal.SIGINT)

    sent: list = []
    with pytest.raises(cli.Interrupted, match="stopped after chunk 2 of 3; each member continues alone"):
        sweep_cli.run_sweep(config, {}, [0, 1], progress=progress)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    assert not (tmp_path / "sweep" / "summary.json").exists()
    member = tmp_path / "sweep" / "members" / "c0-s1"
    assert sorted(os.listdir(member / "checkpoints")) == ["2"] and (member / "policy.msgpack").exists()
    assert [r["chunk"] for r in read_jsonl(str(member / "metrics.jsonl"))] == [1, 2]
    assert cli.main(["--resume", "--out", str(member)]) == 0
    assert [r["chunk"] for r in read_jsonl(str(member / "metrics.jsonl"))] == [1, 2, 3]


def test_sweeps_whose_programs_share_a_key_lower_to_the_same_programs():
    """What the stored programs' keys leave out (sweep.programs_keys) changes no program: the swept
    values and the seeds are arguments, and the run's length reaches only the segment's loop,
    which its key holds; init and the evaluation do not depend on it."""
    import jax.numpy as jnp

    def lowered(config, grid, seeds):
        sw = sweep.make_sweep(config, grid, seeds)
        init = sw.init.trace(sw.train_keys, sw.hparams)
        like = init.out_info
        keys = sweep.programs_keys(sw, jax.devices()[:1])
        return [keys["init"], keys["segment"], keys["evaluation"]], [
            init.lower().as_text(), sw.segment.lower(like, jnp.int32(2)).as_text(),
            sw.evaluate.lower(like, sw.eval_keys, jnp.int32(0)).as_text()]

    base = lowered(point(), {"actor_lr": [1e-3, 3e-3]}, [0, 1])
    # 5 chunks, not 3: segments of 2, the last one masked in both
    assert base == lowered(point(total_steps=512 + 16 * 10 * 5, critic_lr=1e-4), {"actor_lr": [2e-3, 5e-3]}, [7, 8])
    unmasked = lowered(point(total_steps=512 + 16 * 10 * 4), {"actor_lr": [1e-3, 3e-3]}, [0, 1])
    assert [k == b for k, b in zip(unmasked[0], base[0])] == [True, False, True]
    assert [t == b for t, b in zip(unmasked[1], base[1])] == [True, False, True]
    ema = lowered(point(), {"actor_ema": [1.0, 0.01]}, [0, 1])  # an averaged actor is static
    assert ema[0][0] != base[0][0] and ema[1][0] != base[1][0]


def _sweep_cli(args, cwd, cache) -> str:
    from cli_runs import run_cli

    return run_cli("qdrl_jax.sweep", args, cwd, cache)


def test_a_sweep_stores_its_programs_and_another_of_the_same_shapes_loads_them(tmp_path):
    """On one CPU qdrl-sweep stores its three programs whole; a sweep of other seeds, values
    and length (the same members and segments) loads them without tracing and trains as a
    compile afresh (--no-compile-cache) does."""
    import os

    cache = tmp_path / "cache"
    common = ["--env", "point", "--seeds", "2", "--eval-every", "2", "--eval-episodes", "2", "--no-checkpoints"]
    first = _sweep_cli(common + ["--actor-lr", "1e-3,3e-3", "--total-steps", "1500", "--out", "first"], tmp_path, cache)
    assert "compiling init" in first and "loading compiled programs" not in first
    assert len(os.listdir(cache / "programs")) == 3
    other = ["--seed", "7", "--actor-lr", "2e-3,4e-3", "--total-steps", "3000"]  # 4 chunks in 2 segments, not 2 in 1
    second = _sweep_cli(common + other + ["--out", "second"], tmp_path, cache)
    assert "loading compiled programs (init, segment, evaluation) ..." in second and "compiling" not in second
    assert "compiling init" in _sweep_cli(common + other + ["--out", "third", "--no-compile-cache"], tmp_path, cache)
    assert json.loads((tmp_path / "second" / "summary.json").read_text())["programs_loaded"]
    for member in ("c0-s7", "c1-s8"):
        rows = [[{k: v for k, v in r.items() if k not in ("sps", "wall_s")}
                 for r in read_jsonl(str(tmp_path / run / "members" / member / "metrics.jsonl"))]
                for run in ("second", "third")]
        assert len(rows[0]) == 4 and rows[0] == rows[1]
    assert len(os.listdir(cache / "programs")) == 3  # nothing new
