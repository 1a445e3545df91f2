"""SAC trainer: runs write their files, are deterministic, resume exactly, and learn."""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import shutil
import zlib
from typing import Any

import jax
import numpy as np
import pytest
from flax import struct

from qdrl_jax import cli, precision, train
from qdrl_jax.checkpoint import BEST_POLICY_FILE, POLICY_FILE, Checkpointer, load_policy, restore_sac
from qdrl_jax.cli import build_parser, explicit_flags, run
from qdrl_jax.config import Config
from qdrl_jax.runlog import read_jsonl
from qdrl_jax.train import make_train, with_env_defaults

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


def test_evaluations_follow_every_eval_every_chunks_and_the_last():
    every3 = Config(eval_every=3)
    assert [c for c in range(1, 11) if train.evaluates(every3, c, 10)] == [3, 6, 9, 10]
    assert train.evaluation_count(every3, 10) == 4 and train.evaluation_count(every3, 10, after=6) == 2
    assert train.evaluation_count(Config(eval_every=0), 10) == 1 and train.evaluation_count(every3, 9) == 3


def test_same_seed_gives_identical_metrics(tmp_path):
    config = point(total_steps=4000)
    for name in ("a", "b"):
        run(dataclasses.replace(config, out=str(tmp_path / name)), log=lambda *_: None)
    assert deterministic_rows(str(tmp_path / "a")) == deterministic_rows(str(tmp_path / "b"))
    other = dataclasses.replace(config, seed=1, out=str(tmp_path / "c"))
    run(other, log=lambda *_: None)
    assert deterministic_rows(str(tmp_path / "a")) != deterministic_rows(str(tmp_path / "c"))


@struct.dataclass
class SACStateBeforeTheAveragedActor:  # SACState as versions before --actor-ema saved it
    actor_params: Any
    critic_params: Any
    target_critic_params: Any
    log_alpha: Any
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any
    obs_stats: Any
    hparams: Any


def rewrite_as_before_the_averaged_actor(run_dir: str, config: Config) -> None:
    """The run's newest checkpoint, written again without SACState.ema_actor_params."""
    state = final_state(run_dir, config)
    old = SACStateBeforeTheAveragedActor(**{f.name: getattr(state.sac, f.name)
                                            for f in dataclasses.fields(SACStateBeforeTheAveragedActor)})
    directory = os.path.join(run_dir, "checkpoints")
    ckpt = Checkpointer(directory)
    step = ckpt.latest_step()
    ckpt.close()
    shutil.rmtree(os.path.join(directory, str(step)))
    ckpt = Checkpointer(directory)
    ckpt.save(step, state.replace(sac=old))
    ckpt.close()


def test_resume_is_bit_identical(tmp_path):
    """Also from a checkpoint of a version before the averaged actor existed."""
    full = point(total_steps=4000, checkpoint_every=3, out=str(tmp_path / "full"))
    run(full, log=lambda *_: None)
    half = dataclasses.replace(full, total_steps=2000, out=str(tmp_path / "split"))
    run(half, log=lambda *_: None)
    rewrite_as_before_the_averaged_actor(str(tmp_path / "split"), half)
    assert cli.main(["--resume", "--out", str(tmp_path / "split"), "--total-steps", "4000"]) == 0
    a, b = final_state(str(tmp_path / "full"), full), final_state(str(tmp_path / "split"), full)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    rows = lambda d: deterministic_rows(str(tmp_path / d), drop=EVAL_KEYS)  # noqa: E731
    assert rows("full") == rows("split")
    episodes = lambda d: (tmp_path / d / "episodes.csv").read_text()  # noqa: E731
    assert episodes("full") == episodes("split")


def test_best_policy_is_the_best_evaluation_and_survives_resume(tmp_path):
    """policy_best.msgpack holds the best-evaluated policy (evaluated again with its chunk's key,
    it scores its logged return exactly); summary.json gives final, best and the last 3's mean;
    a run stopped and resumed keeps the same best policy as one that never stopped."""
    full = point(total_steps=8000, eval_every=1, eval_episodes=2, checkpoint_every=2, out=str(tmp_path / "full"))
    run(full, log=lambda *_: None)
    evals = [(r["chunk"], r["eval_return"]) for r in read_jsonl(str(tmp_path / "full" / "metrics.jsonl"))]
    returns = [ret for _, ret in evals]
    best_chunk, best_return = max(evals, key=lambda e: e[1])
    assert best_chunk != evals[-1][0], evals  # the test needs a best that is not the final policy
    trainer = make_train(full)
    sac_like = jax.eval_shape(trainer.sac.init, jax.random.PRNGKey(0))
    policy, info = load_policy(str(tmp_path / "full"), jax.tree_util.tree_map(lambda x: np.zeros(x.shape, x.dtype),
                                                                               sac_like), "best")
    assert info["chunk"] == best_chunk and info["eval_return"] == pytest.approx(best_return, rel=1e-6)
    k_eval = jax.random.split(jax.random.PRNGKey(full.seed))[1]
    again = jax.jit(trainer.evaluate_policy)(policy, jax.random.fold_in(k_eval, best_chunk))
    assert float(np.mean(again["return"])) == pytest.approx(best_return, rel=1e-6)
    summary = json.loads((tmp_path / "full" / "summary.json").read_text())
    assert summary["final_eval_return"] == pytest.approx(returns[-1], rel=1e-6)
    assert summary["best_eval_return"] == pytest.approx(best_return, rel=1e-6)
    assert summary["best_eval_env_steps"] == info["env_steps"]
    assert summary["last3_eval_return"] == pytest.approx(np.mean(returns[-3:]), rel=1e-6)
    assert summary["evaluations"] == len(returns)
    # Stopped at the best chunk: the resumed run must not take a later, worse policy as its best.
    half = dataclasses.replace(full, total_steps=info["env_steps"], out=str(tmp_path / "split"))
    run(half, log=lambda *_: None)
    assert cli.main(["--resume", "--out", str(tmp_path / "split"), "--total-steps", "8000"]) == 0
    for name in (BEST_POLICY_FILE, "summary.json"):
        assert (tmp_path / "split" / name).read_bytes() == (tmp_path / "full" / name).read_bytes(), name


def test_averaged_actor_is_what_a_run_evaluates_saves_and_restores(tmp_path):
    """--actor-ema: training logs as without it, rate 1 evaluates as without it, and the
    policy files and a checkpoint's restore hold the average, which scores the logged return."""
    base = point(total_steps=3000, eval_every=1, eval_episodes=2)
    for name, rate in (("plain", 0.0), ("copy", 1.0), ("ema", 0.05)):
        run(dataclasses.replace(base, actor_ema=rate, out=str(tmp_path / name)), log=lambda *_: None)
    rows = lambda d, drop=(): deterministic_rows(str(tmp_path / d), drop)  # noqa: E731
    assert rows("copy") == rows("plain") and rows("ema", EVAL_KEYS) == rows("plain", EVAL_KEYS)
    assert rows("ema") != rows("plain")  # the average is evaluated, and it is not the latest actor
    config = dataclasses.replace(base, actor_ema=0.05)
    final = final_state(str(tmp_path / "ema"), config).sac
    trainer = make_train(config)
    zeros = jax.tree_util.tree_map(lambda x: np.zeros(x.shape, x.dtype),
                                   jax.eval_shape(trainer.sac.init, jax.random.PRNGKey(0)))
    from_file, _ = load_policy(str(tmp_path / "ema"), zeros, "latest")
    from_checkpoint, _ = restore_sac(str(tmp_path / "ema"), zeros, "latest")
    leaves = jax.tree_util.tree_leaves
    for state in (from_file, from_checkpoint):
        for got, want in zip(leaves(state.actor_params), leaves(final.ema_actor_params)):
            np.testing.assert_array_equal(got, want)
    k_eval = jax.random.split(jax.random.PRNGKey(config.seed))[1]
    last = read_jsonl(str(tmp_path / "ema" / "metrics.jsonl"))[-1]
    again = jax.jit(trainer.evaluate_policy)(from_file, jax.random.fold_in(k_eval, last["chunk"]))
    assert float(np.mean(again["return"])) == pytest.approx(last["eval_return"], rel=1e-6)
    # Stopped and resumed, the average and both policy files are those of the run that never stopped.
    run(dataclasses.replace(config, total_steps=1500, out=str(tmp_path / "split")), log=lambda *_: None)
    assert cli.main(["--resume", "--out", str(tmp_path / "split"), "--total-steps", "3000"]) == 0
    split, whole = (final_state(str(tmp_path / d), config) for d in ("split", "ema"))
    for got, want in zip(leaves(split), leaves(whole)):
        np.testing.assert_array_equal(got, want)
    for name in (POLICY_FILE, BEST_POLICY_FILE):
        assert (tmp_path / "split" / name).read_bytes() == (tmp_path / "ema" / name).read_bytes(), name


@pytest.mark.parametrize("kind", [{}, {"quantum": True}, {"quantum": True, "shots": 100, "readout_error": 0.02}],
                         ids=["classical", "quantum", "quantum-100-shots"])
def test_sac_learns_point_task(tmp_path, kind):
    # Random actions score about -55 on this task; a policy that heads for the target about -5.
    # With 100 shots a readout is off by up to 0.1 (1 sigma), as on a QPU, in acting, updates and evaluation.
    config = point(**kind, total_steps=12000, out=str(tmp_path / "run"))
    trainer = make_train(config)
    untrained = trainer.init(jax.random.PRNGKey(0))
    before = float(np.mean(jax.jit(trainer.evaluate)(untrained, jax.random.PRNGKey(1))["return"]))
    summary = run(config, log=lambda *_: None)
    assert summary["eval_return"] > -15.0, (before, summary["eval_return"])
    assert summary["eval_return"] > before + 20.0


def test_walker2d_defaults_record_the_env_step_whole_and_mjx_step_gives_mjx_own():
    """The CLI's walker2d defaults build the env step that records whole into the GPU graphs
    (no Newton while loop, no library factorisation); --mjx-step and humanoid, too large to
    inline, get MJX's own step."""
    defaults = lambda argv: with_env_defaults(Config(), explicit_flags(build_parser().parse_args(argv)))  # noqa: E731
    walker = train.make_env(defaults(["--env", "walker2d"]))
    assert (walker.solver_loop, walker.cholesky) == ("fixed", "inline") and walker.records_whole
    for argv in (["--env", "walker2d", "--mjx-step"], ["--env", "humanoid"]):
        env = train.make_env(defaults(argv))
        assert (env.solver_loop, env.cholesky) == ("while", "library") and not env.records_whole, argv


def test_the_cli_compiles_each_program_with_its_options(tmp_path, monkeypatch):
    """init and the chunk get the training programs' options (cuda_graphs.compiler_options), the
    evaluation its trainer's (make_train's evaluation_options), as qdrl-sweep and the benchmarks
    compile them; stopped at the evaluation's trace, after which init's and the chunk's compiles,
    already started, are waited for."""
    import threading

    from qdrl_jax import cuda_graphs

    training, evaluation, seen = {"xla_backend_optimization_level": 1}, {"xla_backend_optimization_level": 0}, {}
    real_jit, real_make_train = jax.jit, cli.make_train

    class Traced(Exception):
        pass

    def recording_jit(fn, compiler_options=None, **kw):
        name = getattr(fn, "__name__", None)
        if name in ("init", "chunk", "evaluate_policy"):
            seen[name] = compiler_options
            if name == "evaluate_policy":
                raise Traced
        return real_jit(fn, compiler_options=compiler_options, **kw)

    monkeypatch.setattr(cuda_graphs, "compiler_options", lambda backend=None: training)
    monkeypatch.setattr(cli, "make_train", lambda config: real_make_train(config)._replace(evaluation_options=evaluation))
    monkeypatch.setattr(jax, "jit", recording_jit)
    with pytest.raises(Traced):
        run(point(total_steps=4000, out=str(tmp_path / "run")), log=lambda *_: None)
    assert seen == {"init": training, "chunk": training, "evaluate_policy": evaluation}
    for thread in threading.enumerate():  # no compile outlives the test
        if thread.name.startswith("compiling "):
            thread.join()


def test_the_cli_compiles_each_program_while_the_next_one_traces(tmp_path, monkeypatch):
    """A fresh run starts each program's compile as soon as that program is traced, so that the
    compiles (which release the GIL) hide the later programs' tracing; a resume starts its
    compiles only after its restore, which may refuse it."""
    import contextlib

    from qdrl_jax import compile_cache
    from qdrl_jax.runlog import Phases

    events, real_start, real_time, real_restore = [], compile_cache.SideBySide.start, Phases.time, cli.restore_newest

    def start(self, name, call):
        events.append(f"compile {name}")
        return real_start(self, name, call)

    @contextlib.contextmanager
    def timed(self, name):
        if name.startswith("tracing"):  # not the loop's logging and checkpoints
            events.append(name)
        with real_time(self, name):
            yield

    def restore(*args, **kw):
        events.append("restore")
        return real_restore(*args, **kw)

    monkeypatch.setattr(compile_cache.SideBySide, "start", start)
    monkeypatch.setattr(Phases, "time", timed)
    monkeypatch.setattr(cli, "restore_newest", restore)
    out = str(tmp_path / "run")
    run(point(total_steps=1000, out=out), log=lambda *_: None)
    assert events == ["tracing init", "compile init", "tracing chunk", "compile chunk",
                      "tracing evaluation", "compile evaluation"]
    events.clear()
    run(point(total_steps=2000, out=out), resume=True, log=lambda *_: None)
    assert events == ["tracing shapes", "tracing chunk", "tracing evaluation", "restore",
                      "compile chunk", "compile evaluation"]


def test_existing_run_dir_is_not_overwritten(tmp_path, capsys):
    out = str(tmp_path / "run")
    assert cli.main(["--env", "point", "--total-steps", "1000", "--out", out]) == 0
    before = (tmp_path / "run" / "metrics.jsonl").read_text()
    assert cli.main(["--env", "point", "--total-steps", "1000", "--out", out]) == 2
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


def _cli(args, cwd, cache) -> str:
    from cli_runs import run_cli

    return run_cli("qdrl_jax.train", args, cwd, cache)


def test_second_identical_run_compiles_from_the_persistent_cache(tmp_path):
    """A new cache folder: the first run traces and compiles, and stores its programs whole; the
    second, and one that differs in the host loop's fields alone (seed, length, where it writes),
    load them without tracing (timings.json, the run's record of its phases) and train the same."""
    args = ["--env", "point", "--total-steps", "1000", "--eval-episodes", "2"]
    cache = tmp_path / "cache"
    first = _cli(args + ["--out", "first"], tmp_path, cache)
    assert "tracing (init, chunk, evaluation) ..." in first
    assert "compiling (init: 32 random-action steps x 16 envs; chunk: 50 steps x 16 envs, 4 updates per step; " \
           "evaluation: 2 episodes) ..." in first
    assert "Failed to import" not in first
    def programs():  # jax's entries of the three programs, and the stored programs
        return ({e for e in os.listdir(cache) if e.startswith(("jit_init-", "jit_chunk-", "jit_evaluate_policy-"))},
                os.listdir(cache / "programs"))

    entries = programs()
    assert len(entries[0]) == 3 and len(entries[1]) == 3
    second = _cli(args + ["--out", "second"], tmp_path, cache)
    assert "loading compiled programs (init, chunk, evaluation) ..." in second and "tracing" not in second
    timings = {d: json.loads((tmp_path / d / "timings.json").read_text()) for d in ("first", "second")}
    compile_s = {"first": timings["first"]["tracing_s"] + timings["first"]["compiling_s"],
                 "second": timings["second"]["loading_compiled_programs_s"]}
    assert compile_s["first"] >= 3 * compile_s["second"], timings
    loop = [timings["second"][k] for k in ("train_s", "eval_s", "logging_s", "checkpoints_s")]
    assert min(loop) > 0 and sum(loop) <= timings["second"]["wall_s"], timings  # disjoint parts of wall_s
    assert deterministic_rows(str(tmp_path / "first")) == deterministic_rows(str(tmp_path / "second"))
    third = _cli(["--env", "point", "--total-steps", "1500", "--eval-episodes", "2", "--seed", "4",
                  "--eval-every", "1", "--out", "third"], tmp_path, cache)
    assert "loading compiled programs" in third and "tracing" not in third
    assert programs() == entries  # nothing new
    resumed = _cli(["--env", "point", "--total-steps", "1500", "--eval-episodes", "2", "--resume", "--out", "first"],
                   tmp_path, cache)  # the fresh run's chunk and evaluation serve its resume
    assert "loading compiled programs (chunk, evaluation) ..." in resumed and "tracing" not in resumed
    # Without the stored programs (--no-compile-cache), the same seed trains the same.
    _cli(["--env", "point", "--total-steps", "1500", "--eval-episodes", "2", "--seed", "4", "--eval-every", "1",
          "--out", "fourth", "--no-compile-cache"], tmp_path, cache)
    assert deterministic_rows(str(tmp_path / "third")) == deterministic_rows(str(tmp_path / "fourth"))
    # Programs that jax loads from its own cache are not stored (compile_cache.CacheHits): the run
    # traces, loads them from jax's cache and trains as before.
    shutil.rmtree(cache / "programs")
    fifth = _cli(args + ["--out", "fifth"], tmp_path, cache)
    assert "tracing" in fifth and not ((cache / "programs").exists() and os.listdir(cache / "programs"))
    assert deterministic_rows(str(tmp_path / "second")) == deterministic_rows(str(tmp_path / "fifth"))


def test_fields_the_programs_key_leaves_out_do_not_change_the_programs():
    """compile_cache.HOST_FIELDS: configs that differ in all of them lower the CLI's three
    programs to the same text, so stored programs may serve them all; any other field is keyed."""
    from qdrl_jax import compile_cache
    from qdrl_jax.train import make_train

    texts, keys = [], set()
    for overrides in ({"seed": 0, "total_steps": 1000, "eval_every": 0, "checkpoint_every": 20, "out": "a"},
                      {"seed": 7, "total_steps": 9000, "eval_every": 3, "checkpoint_every": 2, "out": "b"}):
        config = point(**overrides)
        assert set(overrides) == set(compile_cache.HOST_FIELDS)
        trainer = make_train(config)
        k_train, k_eval = jax.random.split(jax.random.PRNGKey(config.seed))
        like = jax.eval_shape(trainer.init, k_train)
        texts.append([jax.jit(trainer.init).lower(k_train).as_text(), jax.jit(trainer.chunk).lower(like).as_text(),
                      jax.jit(trainer.evaluate_policy).lower(like.sac, k_eval).as_text()])
        keys.add(compile_cache.programs_key(config, {}))
    assert texts[0] == texts[1] and len(keys) == 1
    assert compile_cache.programs_key(point(batch_size=8), {}) not in keys


def test_compile_cache_folder_and_switch(monkeypatch, tmp_path):
    """$QDRL_JAX_CACHE names the folder, empty or --no-compile-cache turns the cache off."""
    from qdrl_jax import compile_cache

    before = (jax.config.jax_enable_compilation_cache, jax.config.jax_compilation_cache_dir)
    try:
        monkeypatch.setenv("QDRL_JAX_CACHE", str(tmp_path / "c"))
        assert compile_cache.enable() == str(tmp_path / "c") == jax.config.jax_compilation_cache_dir
        assert jax.config.jax_enable_compilation_cache
        assert compile_cache.enable(off=True) is None and not jax.config.jax_enable_compilation_cache
        monkeypatch.setenv("QDRL_JAX_CACHE", "")
        assert compile_cache.enable() is None
        monkeypatch.delenv("QDRL_JAX_CACHE")
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
        jax.config.update("jax_compilation_cache_dir", None)
        assert compile_cache.enable() == str(tmp_path / "xdg" / "qdrl_jax" / "jax")
    finally:
        jax.config.update("jax_enable_compilation_cache", before[0])
        jax.config.update("jax_compilation_cache_dir", before[1])


def test_programs_are_stored_whole_where_loaded_ones_have_run(monkeypatch):
    """On a CPU and a GPU, where loaded programs have run at a compiled one's speed; nowhere else."""
    from qdrl_jax import compile_cache

    for backend, stores in (("cpu", True), ("gpu", True), ("tpu", False)):
        monkeypatch.setattr(jax, "default_backend", lambda b=backend: b)
        assert compile_cache.stores_programs() is stores, backend


def test_stored_programs_round_trip_are_pruned_and_a_broken_one_is_dropped(tmp_path, monkeypatch):
    from qdrl_jax import compile_cache

    before = (jax.config.jax_enable_compilation_cache, jax.config.jax_compilation_cache_dir)
    try:
        jax.config.update("jax_enable_compilation_cache", True)
        jax.config.update("jax_compilation_cache_dir", str(tmp_path))
        monkeypatch.setattr(compile_cache, "MAX_STORED", 2)
        program = jax.jit(lambda x: 2.0 * x + 1.0).lower(jax.ShapeDtypeStruct((3,), np.float32)).compile()
        for i, key in enumerate(("a", "b", "c")):
            assert compile_cache.save_programs(key, {"chunk": program}, extra={"i": i}) == ["chunk"]
            os.utime(compile_cache._programs_path(key, "chunk"), (i, i))
        assert sorted(os.listdir(tmp_path / "programs")) == ["b-chunk.pkl.z", "c-chunk.pkl.z"]  # the newest 2
        compiled, extra = compile_cache.load_programs("c", ["chunk"])
        assert extra == {"i": 2} and np.array_equal(compiled["chunk"](np.arange(3, dtype=np.float32)), [1.0, 3.0, 5.0])
        path = compile_cache._programs_path("b", "chunk")
        with open(path, "wb") as f:
            f.write(b"not a program")
        assert compile_cache.has_programs("b", ["chunk"]) and not compile_cache.has_programs("b", ["chunk", "init"])
        assert compile_cache.load_programs("b", ["chunk"]) is None and not os.path.exists(path)
        # One that unpickles but does not load (as from other software) is dropped alike.
        assert compile_cache.save_programs("d", {"chunk": program, "init": program}) == ["chunk", "init"]
        path = compile_cache._programs_path("d", "init")
        with open(path, "wb") as f:
            f.write(zlib.compress(pickle.dumps({"program": (b"not a program", None, None), "extra": None})))
        assert compile_cache.load_programs("d", ["chunk", "init"]) is None and not os.path.exists(path)
    finally:
        jax.config.update("jax_enable_compilation_cache", before[0])
        jax.config.update("jax_compilation_cache_dir", before[1])


def test_a_phase_timed_again_adds_up(tmp_path):
    """Phases.time adds the seconds of a name timed again (the loop's logging and checkpoints, once
    per chunk), and timings.json names each phase by its words."""
    import time

    from qdrl_jax.runlog import Phases

    phases = Phases()
    for _ in range(2):
        with phases.time("checkpoints"):
            time.sleep(0.05)
    assert phases.seconds["checkpoints"] >= 0.1
    phases.write_json(str(tmp_path / "timings.json"), train_s=1.0)
    assert json.loads((tmp_path / "timings.json").read_text()) == {"checkpoints_s": phases.seconds["checkpoints"],
                                                                    "train_s": 1.0}


def test_side_by_side_runs_its_calls_at_once_and_keeps_their_order():
    """compile_cache.side_by_side, which compile_all and load_programs run through, runs its calls at
    once (each waits here for all of them), keeps their order and seconds, and raises a failed
    call's error on the calling thread; SideBySide, which the CLIs start a compile at a time with,
    runs each call from its start."""
    import threading

    from qdrl_jax import compile_cache
    from qdrl_jax.runlog import Phases

    barrier = threading.Barrier(3, timeout=30)  # broken, and so raising, were they run one by one
    phases = Phases()
    results = compile_cache.side_by_side({name: (lambda n=name: (barrier.wait(), n)[1]) for name in "abc"},
                                         phases, "loading")
    assert list(results.items()) == [("a", "a"), ("b", "b"), ("c", "c")]
    assert {"loading a", "loading b", "loading c"} <= set(phases.seconds)
    # A call runs from its start, not from when the results are asked for.
    ran, runs = threading.Event(), compile_cache.SideBySide()
    runs.start("first", ran.set)
    assert ran.wait(timeout=30) and runs.started("first") and not runs.started("second")
    runs.start("second", lambda: 2)
    assert runs.results() == {"first": None, "second": 2}
    with pytest.raises(ZeroDivisionError):
        compile_cache.side_by_side({"ok": lambda: 1, "bad": lambda: 1 / 0})
