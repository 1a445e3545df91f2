"""experiments/bench_sac.py's brax mode: env options reach our trainer's envs only, --baseline
runs the product's defaults first, and the CLI's checks run before any training."""

from __future__ import annotations

import os
import sys

import jax
import pytest

from qdrl_jax import envs, train

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "experiments"))
import bench_sac  # noqa: E402  (experiments/)


def test_env_options_apply_inside_the_block_only():
    real_make = envs.make
    default = envs.make("walker2d").solver_loop
    other = {"while": "fixed", "fixed": "while"}[default]
    with bench_sac.env_options_for_ours({"solver_loop": other}):
        inside = envs.make("walker2d", episode_length=7)
    assert (inside.solver_loop, inside.episode_length) == (other, 7)
    assert envs.make is real_make and envs.make("walker2d").solver_loop == default
    with pytest.raises(RuntimeError, match="boom"):
        with bench_sac.env_options_for_ours({"solver_loop": other}):
            raise RuntimeError("boom")
    assert envs.make is real_make


def test_baseline_runs_the_product_defaults_before_the_options(tmp_path, monkeypatch):
    """--baseline trains ours at the defaults (no overrides, the trainer's walker2d step), then with the
    options, then brax, and the JSON keeps every finished run with both ratios."""
    runs, saved = [], []

    def fake_ours(config, eval_every, seconds=float("inf"), name="ours"):
        sps = 300.0 if config.overlap_env_step else 200.0
        runs.append((config.overlap_env_step, train.make_env(config).substeps))  # the env ours steps
        return {"sps": sps, "curve": [{"env_steps": config.total_steps, "eval_return": sps}]}

    def fake_brax(steps, evals, env_options, on_eval):
        theirs = {"sps": 100.0, "curve": [{"env_steps": steps, "eval_return": 1.0}]}
        on_eval(theirs)
        return theirs

    monkeypatch.setattr(bench_sac, "train_ours", fake_ours)
    monkeypatch.setattr(bench_sac, "train_brax", fake_brax)
    monkeypatch.setattr(bench_sac, "write_json", lambda args, result: saved.append(dict(result)))
    monkeypatch.setattr(sys, "argv", ["bench_sac.py", "brax", "--steps", "64", "--baseline", "--out", str(tmp_path / "b.json"),
                                      "--overrides", '{"overlap_env_step": true}', "--env-options", '{"substeps": "unrolled"}'])
    bench_sac.main()
    default_substeps = envs.STEP_CHOICES["substeps"][0]
    assert runs == [(False, default_substeps), (True, "unrolled")]
    assert "ours_baseline" in saved[0] and "ours" not in saved[0]  # a cut during the second run keeps the first
    final = saved[-1]
    assert (final["baseline_speedup"], final["speedup"]) == (2.0, 3.0)
    assert final["ours_env_options"] == {"substeps": "unrolled"} and final["ours_config"]["overlap_env_step"]
    assert final["ours_config"]["substeps"] == "unrolled"
    assert not final["ours_baseline_config"]["overlap_env_step"]


def test_brax_mode_refuses_what_the_cli_refuses_before_training(monkeypatch):
    """The CLI's checks run first, the env step options among them: on a GPU the inline Cholesky
    under the graphs fails in XLA (BENCHMARKS.md), and validate decides that by the backend."""
    from qdrl_jax.validate import ConfigError

    monkeypatch.setattr(bench_sac, "train_ours", lambda *a, **k: pytest.fail("trained"))
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(sys, "argv", ["bench_sac.py", "brax", "--env-options", '{"cholesky": "inline", "solver_loop": "while"}'])
    with pytest.raises(ConfigError, match="--no-gpu-graphs"):
        bench_sac.main()


def test_brax_mode_trains_what_the_cli_trains_for_walker2d():
    """The 2026-12-22 H100 run (--overrides '{}' --env-options with the fixed Newton loop and the
    inline Cholesky, BENCHMARKS.md) trained the config `python -m qdrl_jax.train --env walker2d`
    trains by default, so its ratio is the product's."""
    from qdrl_jax.cli import build_parser, explicit_flags
    from qdrl_jax.config import Config

    cli = train.with_env_defaults(Config(), explicit_flags(build_parser().parse_args(["--env", "walker2d"])))
    run = bench_sac.brax_mode_config(1_000_000, {"solver_loop": "fixed", "cholesky": "inline"})
    assert run == cli == bench_sac.brax_mode_config(1_000_000, {})
