"""benchmarks/bench_sac.py: it trains what the CLI trains, runs the CLI's checks first, lets
--baseline run the product's defaults before the overrides, trains brax on our physics, and
counts kernels from the compiled program."""

from __future__ import annotations

import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qdrl_jax import envs, train
from qdrl_jax.cli import build_parser
from qdrl_jax.config import Config
from qdrl_jax.flags import explicit_flags

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import bench_sac  # noqa: E402  (benchmarks/)


def cli_config(*flags: str) -> Config:
    return train.with_env_defaults(Config(), explicit_flags(build_parser().parse_args(list(flags))))


def test_every_mode_trains_what_the_cli_trains_for_walker2d():
    """brax's notebook settings are the product's walker2d defaults, so the ratio brax mode
    measures, and the step profile times, are those of `qdrl-train --env walker2d`."""
    cli = cli_config("--env", "walker2d")
    assert bench_sac.brax_mode_config(1_000_000, {}) == cli
    assert bench_sac.profile_config(False, {}) == cli
    assert bench_sac.profile_config(True, {}) == cli_config("--env", "walker2d", "--quantum")
    assert bench_sac.brax_mode_config(1_000_000, {"mjx_step": True}) == cli_config("--env", "walker2d", "--mjx-step")
    assert bench_sac.eval_config("quantum", {}) == cli_config("--env", "walker2d", "--quantum")
    assert bench_sac.eval_config("quantum-xla", {}) == cli_config("--env", "walker2d", "--quantum",
                                                                  "--circuit-method", "heisenberg")


@pytest.mark.parametrize("kind", ["classical", "quantum"])
def test_eval_mode_times_the_clis_evaluation_program(monkeypatch, kind):
    """The evaluation eval mode times is the program qdrl-train compiles: the same lowered text
    (cli.run lowers it on the state's shapes) and compiler options, its loop hidden where make_train
    hides it (faked here, as on a GPU where the env step records whole: an MLP policy's); and its
    policy loop carries its actions from trip to trip."""
    from qdrl_jax import cuda_graphs

    graphs, options, real_jit, real_make_train = {"xla_backend_optimization_level": 0}, {}, jax.jit, bench_sac.make_train

    def recording_jit(fn, compiler_options=None, **kw):
        options[getattr(fn, "__name__", None)] = compiler_options
        return real_jit(fn, compiler_options=compiler_options, **kw)

    monkeypatch.setattr(cuda_graphs, "compiler_options", lambda backend=None: graphs)
    monkeypatch.setattr(bench_sac, "make_train", lambda config: real_make_train(config, hide_env_loops=True))
    config = bench_sac.eval_config(kind, {"env": "point", "episode_length": 6, "eval_episodes": 2})
    monkeypatch.setattr(jax, "jit", recording_jit)
    programs = bench_sac.eval_programs(config)
    monkeypatch.setattr(jax, "jit", real_jit)
    fn, (sac_state, key) = programs["evaluation"]
    trainer = train.make_train(config, hide_env_loops=True)
    assert options["evaluate_policy"] == trainer.evaluation_options == ({} if kind == "quantum" else graphs)
    cli_program = jax.jit(trainer.evaluate_policy, compiler_options=trainer.evaluation_options)
    text = fn.lower(sac_state, key).as_text()
    assert text == cli_program.lower(jax.eval_shape(lambda: sac_state), key).as_text()
    assert ("optimization_barrier" in text) is (kind == "classical")  # cuda_graphs.scan's hidden bound
    if kind == "classical":
        return
    policy, (state, obs) = programs["policy"]
    expected, sac = obs, trainer.sac
    for _ in range(config.episode_length):  # each trip's action fed into the next trip's observation
        action = sac.deterministic_policy(state, expected, None)
        expected = expected.at[:, :action.shape[1]].add(1e-3 * action)
    assert not jnp.array_equal(expected, obs)
    np.testing.assert_allclose(policy(state, obs), expected, rtol=1e-5, atol=1e-7)


def test_compile_modes_variants_compile_as_they_say(monkeypatch):
    """compile mode's "cli" variant is the CLI's options (the evaluation's from its trainer) with the
    env loops hidden (faked here, as on a GPU where the env step records whole), "no-unroll" the
    same graphs with XLA's loop unrolling off, "xla" XLA's defaults with plain scans."""
    from qdrl_jax import cuda_graphs

    graphs, real_jit, real_make_train = {"xla_backend_optimization_level": 0}, jax.jit, bench_sac.make_train
    monkeypatch.setattr(cuda_graphs, "compiler_options", lambda backend=None: graphs)
    monkeypatch.setattr(bench_sac, "make_train",
                        lambda config, hide_env_loops=None: real_make_train(config, hide_env_loops=hide_env_loops
                                                                            is not False))
    overrides = {"env": "point", "episode_length": 6, "eval_episodes": 2}
    for variant, training in [("cli", graphs), ("no-unroll", bench_sac.NO_UNROLL), ("xla", {})]:
        options = {}

        def recording_jit(fn, compiler_options=None, **kw):
            if fn.__name__ in ("init", "chunk", "evaluate_policy"):
                options[fn.__name__] = compiler_options
            return real_jit(fn, compiler_options=compiler_options, **kw)

        monkeypatch.setattr(jax, "jit", recording_jit)
        _, programs = bench_sac.variant_programs("classical", variant, overrides)
        monkeypatch.setattr(jax, "jit", real_jit)
        assert options == {"init": training, "chunk": training, "evaluate_policy": training}, variant
        text = programs["init"][0].lower(*programs["init"][1]).as_text()
        assert ("optimization_barrier" in text) is (variant != "xla"), variant  # cuda_graphs.scan's hidden bound
    assert {k: v for k, v in bench_sac.NO_UNROLL.items() if k != "xla_gpu_command_buffer_unroll_loops"} == \
        {k: v for k, v in cuda_graphs.CONCURRENT_GRAPHS.items() if k != "xla_gpu_command_buffer_unroll_loops"}
    assert bench_sac.NO_UNROLL["xla_gpu_command_buffer_unroll_loops"] is False


def test_compile_mode_times_each_program(tmp_path, refusal, capsys):
    out = tmp_path / "c.json"
    assert bench_sac.main(["compile", "--kinds", "classical", "--variants", "xla", "--out", str(out), "--overrides",
                           '{"env": "point", "episode_length": 6, "eval_episodes": 2}']) == 0
    (row,) = json.loads(out.read_text())["compile"]
    assert {k for k, v in row.items() if isinstance(v, float) and v > 0} == {
        "trace_s", "compile_s", "compile_init_s", "compile_chunk_s", "compile_evaluation_s", "init_s", "chunk_ms",
        "evaluation_ms"}
    slowest = max(row["compile_init_s"], row["compile_chunk_s"], row["compile_evaluation_s"])
    assert slowest <= row["compile_s"] < slowest + 1.0  # the wait for the slowest, tracing apart
    capsys.readouterr()  # the table
    assert "--variants takes" in refusal(lambda: bench_sac.main(["compile", "--variants", "fast"]))
    assert "--variants applies to compile" in refusal(lambda: bench_sac.main(["eval", "--variants", "xla"]))


def test_baseline_runs_the_product_defaults_before_the_overrides(tmp_path, monkeypatch):
    """--baseline trains ours at the defaults (walker2d's default step), then with the overrides
    (MJX's own step here), then brax, and the JSON keeps every finished run with both ratios."""
    runs, saved = [], []

    def fake_ours(config, eval_every, seconds=float("inf"), name="ours"):
        sps = 300.0 if config.mjx_step else 200.0
        runs.append((config.mjx_step, train.make_train(config).env.solver_loop))  # the env ours steps
        return {"sps": sps, "curve": [{"env_steps": config.total_steps, "eval_return": sps}]}

    def fake_brax(steps, evals, on_eval):
        theirs = {"sps": 100.0, "curve": [{"env_steps": steps, "eval_return": 1.0}]}
        on_eval(theirs)
        return theirs

    monkeypatch.setattr(bench_sac, "train_ours", fake_ours)
    monkeypatch.setattr(bench_sac, "train_brax", fake_brax)
    monkeypatch.setattr(bench_sac, "write_json", lambda args, result: saved.append(dict(result)))
    assert bench_sac.main(["brax", "--steps", "64", "--baseline", "--out", str(tmp_path / "b.json"),
                           "--overrides", '{"mjx_step": true}']) == 0
    assert runs == [(False, "fixed"), (True, "while")]
    assert "ours_baseline" in saved[0] and "ours" not in saved[0]  # a cut during the second run keeps the first
    final = saved[-1]
    assert (final["baseline_speedup"], final["speedup"]) == (2.0, 3.0)
    assert final["ours_config"]["mjx_step"] and not final["ours_baseline_config"]["mjx_step"]
    assert final["brax"]["complete"]


def test_brax_mode_refuses_what_the_cli_refuses_before_training(monkeypatch, refusal):
    monkeypatch.setattr(bench_sac, "train_ours", lambda *a, **k: pytest.fail("trained"))
    monkeypatch.setattr(bench_sac, "train_brax", lambda *a, **k: pytest.fail("trained"))
    assert "--batch-size must be positive" in refusal(lambda: bench_sac.main(["brax", "--overrides", '{"batch_size": 0}']))


@pytest.mark.parametrize("flags, message", [
    (["--overrides", "{bad"], "not JSON"), (["--overrides", "[1]"], "a JSON object"),
    (["--overrides", '{"bogus": 1}'], "no Config field bogus"), (["--evals", "0"], "must be a positive integer"),
    (["--seconds", "nan"], "must be positive"),
    (["--overrides", '{"batch_size": "abc"}'], 'batch_size takes an integer, got "abc"'),
    (["--overrides", '{"batch_size": 1.5}'], "batch_size takes an integer, got 1.5"),
    (["--overrides", '{"quantum": 1}'], "quantum takes true or false, got 1"),
    (["--overrides", '{"gamma": "0.99"}'], 'gamma takes a number, got "0.99"'),
    (["--overrides", '{"hidden": [32, "a"]}'], 'hidden takes a list of integers, got [32, "a"]'),
    (["--kinds", "foo"], "--kinds applies to profile, eval and compile modes only"),
    (["--out", os.path.join(os.path.abspath(__file__), "sac.json")], "test_bench_sac.py is a file"),
])
def test_bad_arguments_are_one_line_before_anything_trains(flags, message, refusal, monkeypatch):
    monkeypatch.setattr(bench_sac, "train_ours", lambda *a, **k: pytest.fail("trained"))
    assert message in refusal(lambda: bench_sac.main(["quantum", *flags]))


def test_overrides_of_the_right_types_make_the_clis_config():
    overrides = bench_sac._overrides('{"hidden": [32, 32], "gamma": 1, "quantum": true, "batch_size": 64}')
    ours = bench_sac.profile_config(False, overrides)
    assert ours.to_json() == cli_config(  # the same JSON: gamma 1.0, not 1
        "--env", "walker2d", "--hidden", "32,32", "--gamma", "1", "--quantum", "--batch-size", "64").to_json()


@pytest.mark.parametrize("argv, message", [
    (["brax", "--kinds", "classical"], "--kinds applies to profile, eval and compile modes only"),
    (["profile", "--steps", "1000"], "--steps applies to brax and quantum modes only"),
    (["eval", "--evals", "3"], "--evals applies to brax and quantum modes only"),
    (["brax", "--seconds", "60"], "--seconds applies to quantum mode only"),
])
def test_a_flag_is_refused_in_a_mode_which_ignores_it(argv, message, refusal, monkeypatch):
    for name in ("train_ours", "train_brax", "mode_profile", "mode_eval"):
        monkeypatch.setattr(bench_sac, name, lambda *a, **k: pytest.fail("ran"))
    assert message in refusal(lambda: bench_sac.main(argv))


def test_bench_envs_refuses_an_env_it_cannot_build(refusal, monkeypatch, tmp_path):
    """config.ENVS holds the point task, which envs.make does not build."""
    import bench_envs

    monkeypatch.setattr(bench_envs, "prepare", lambda *a, **k: pytest.fail("compiled"))
    line = refusal(lambda: bench_envs.main(["--quick", "--envs", "point", "--parts", "throughput",
                                            "--out", str(tmp_path / "e.json")]))
    assert "--envs takes a comma list of walker2d, humanoid" in line
    assert list(tmp_path.iterdir()) == []


def test_baseline_is_refused_outside_brax_mode(capsys):
    with pytest.raises(SystemExit):
        bench_sac.main(["profile", "--baseline"])
    assert "--baseline applies to brax mode only" in capsys.readouterr().err


def test_brax_mode_refuses_another_env(refusal, monkeypatch):
    monkeypatch.setattr(bench_sac, "train_brax", lambda *a, **k: pytest.fail("trained"))
    assert "compares walker2d only" in refusal(lambda: bench_sac.main(["brax", "--overrides", '{"env": "humanoid"}']))


@pytest.mark.parametrize("mode,kinds", [("profile", "quantum,bogus"), ("eval", "shots"), ("eval", ",")])
def test_unknown_kinds_are_refused_in_one_line_before_anything_compiles(mode, kinds, capsys, monkeypatch):
    monkeypatch.setattr(bench_sac, "profile_kind", lambda *a: pytest.fail("profiled"))
    monkeypatch.setattr(bench_sac, "eval_parts", lambda *a: pytest.fail("timed"))
    with pytest.raises(SystemExit) as exit_info:
        bench_sac.main([mode, "--kinds", kinds])
    assert exit_info.value.code == 2
    assert f"{mode}: --kinds takes a comma list of" in capsys.readouterr().err.splitlines()[-1]


def test_brax_trains_on_our_walker2d_physics():
    """brax's trainer steps its own walker2d (its observation, reward and MJX's own solver), with
    the solver settings and reset noise of ours."""
    ours, theirs = envs.make("walker2d"), bench_sac.brax_env()
    for field in ("iterations", "ls_iterations", "disableflags"):
        assert int(getattr(theirs.sys.opt, field)) == int(getattr(ours.sys.opt, field))
    assert int(theirs.sys.opt.ls_iterations) == 4  # not the XML's 50
    assert theirs._reset_noise_scale == ours.reset_noise_scale


HLO = """HloModule m

%fused_computation (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  ROOT %sine = f32[4]{0} sine(%p)
}

ENTRY %main.1 (a.1: f32[4]) -> (f32[4], f32[4], f32[2,2]) {
  %a.1 = f32[4]{0} parameter(0), metadata={op_name="a"}
  %constant.2 = f32[] constant(0)
  %sine_fusion = f32[4]{0} fusion(%a.1), kind=kLoop, calls=%fused_computation
  %copy = f32[4]{0} copy(%a.1)
  %bitcast = f32[2,2]{1,0} bitcast(%sine_fusion)
  %custom-call = (f32[4]{0}, s8[16]{0}) custom-call(%a.1), custom_call_target="cusolver"
  %get-tuple-element = f32[4]{0} get-tuple-element(%custom-call), index=0
  ROOT %tuple = (f32[4]{0}, f32[4]{0}, f32[2,2]{1,0}) tuple(%copy, %get-tuple-element, %bitcast)
}
"""


class _Compiled:
    def as_text(self):
        return HLO


def test_kernel_count_counts_the_work_launching_ops_of_the_entry_computation():
    # A fusion, a copy and a library call; parameters, constants, bitcasts, tuples and the
    # fused computation's own instructions launch nothing.
    assert bench_sac.kernel_count(_Compiled()) == 3
    x = jnp.ones((64, 8))
    assert bench_sac.kernel_count(jax.jit(lambda a: jnp.sin(a) * 2 + 1).lower(x).compile()) == 1  # one fused kernel


def test_longest_chain_counts_the_kernels_that_must_run_one_after_another():
    # The mock's three kernels all read only the parameter: none waits for another.
    assert bench_sac.longest_chain(_Compiled()) == 1
    x, w = jnp.ones((8, 8)), jnp.eye(8) * 0.5
    chained = jax.jit(lambda a: jnp.sin(jnp.sin(a @ w) @ w) @ w).lower(x).compile()
    side_by_side = jax.jit(lambda a: (a @ w, jnp.sin(a) @ (w + 1.0), jnp.cos(a) @ (w * 3.0))).lower(x).compile()
    assert bench_sac.longest_chain(chained) >= 3  # each product needs the one before it
    assert bench_sac.longest_chain(side_by_side) < bench_sac.kernel_count(side_by_side)


def test_entry_ops_counts_the_entry_computations_ops_by_name():
    assert bench_sac.entry_ops(_Compiled()) == {"parameter": 1, "constant": 1, "fusion": 1, "copy": 1,
                                                "bitcast": 1, "custom-call": 1, "get-tuple-element": 1, "tuple": 1}
