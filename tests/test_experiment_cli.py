"""The experiment scripts refuse bad input as the CLIs do: one line on stderr, exit code 2, and
nothing written (no results directory made, no report or JSON replaced)."""

from __future__ import annotations

import os

import pytest

from qdrl_jax.config import Config
from qdrl_jax.train import with_env_defaults

import experiment_scripts

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "experiments", "results")


@pytest.mark.parametrize("argv, message", [
    (["--report-only", "--name", "no-such-study"], "holds no study"),
    (["--name", ""], "give a directory name"),
    (["--name", "../elsewhere"], "give a directory name"),
    (["--methods", ","], "choose from classical, quantum"),
    (["--methods", "quantum,bogus"], "choose from classical, quantum"),
    (["--methods", "quantum,quantum"], "names a method twice"),
    (["--name", "walker2d-1m"], "already holds classical, quantum"),
    (["--seeds", "0"], "must be a positive integer"),
    (["--steps", "-5"], "must be a positive integer"),
    (["--eval-every", "-1"], "must be 0 or more"),
])
def test_paper_scripts_refuse_before_making_a_directory(argv, message, refusal, monkeypatch):
    monkeypatch.chdir(ROOT)  # run_paper works from the repository root
    monkeypatch.syspath_prepend(experiment_scripts.EXPERIMENTS)  # paper_walker2d imports report from there
    before = sorted(os.listdir(RESULTS))
    paper = experiment_scripts.load("paper_walker2d")
    assert message in refusal(lambda: paper.run_paper("walker2d", argv))
    assert sorted(os.listdir(RESULTS)) == before


def test_report_refuses_what_it_cannot_build(tmp_path, refusal):
    report = experiment_scripts.load("report")
    (tmp_path / "file").write_text("x")
    (tmp_path / "empty").mkdir()
    (tmp_path / "stopped" / "members" / "c0-s0").mkdir(parents=True)  # a sweep stopped before any chunk
    (tmp_path / "stopped" / "members" / "c0-s0" / "config.json").write_text(Config().to_json())
    (tmp_path / "stopped" / "members" / "c0-s0" / "metrics.jsonl").write_text("")
    study = os.path.join(RESULTS, "walker2d-1m")
    cases = [
        ([str(tmp_path / "nope")], "no such directory"),
        ([str(tmp_path / "file")], "not a directory"),
        ([str(tmp_path / "empty")], "no runs"),
        ([str(tmp_path / "stopped")], "has logged a chunk yet"),
        ([study, "--out", str(tmp_path / "file")], "is a file"),
        ([study, "--baseline", "nosuch", "--out", str(tmp_path / "r")], "--baseline 'nosuch' is none of the groups"),
        ([study, os.path.join(RESULTS, "humanoid-1m"), "--out", str(tmp_path / "r")], "several envs"),
        ([study, "--window", "0"], "must be a positive integer"),
        ([study, "--target-return", "x"], "'x' is not a number"),
        ([study, "--target-return", "nan"], "must be a finite number"),
    ]
    for argv, message in cases:
        assert message in refusal(lambda: report.main(argv)), argv
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "file", "stopped"]
    assert sorted(p.name for p in (tmp_path / "stopped").iterdir()) == ["members"]


def test_eval_gymnasium_refuses_runs_it_cannot_evaluate(tmp_path, refusal):
    script = experiment_scripts.load("eval_gymnasium")
    (tmp_path / "point").mkdir()
    (tmp_path / "point" / "config.json").write_text(with_env_defaults(Config(), {"env": "point"}).to_json())
    assert "holds no run" in refusal(lambda: script.main([str(tmp_path / "nope")]))
    assert "walker2d runs only" in refusal(lambda: script.main([str(tmp_path / "point")]))
    assert "must be a positive integer" in refusal(
        lambda: script.main([str(tmp_path / "point"), "--episodes", "0"]))
    assert not (tmp_path / "point" / "gymnasium_eval.json").exists()


def test_every_study_row_is_a_sweep_the_sweep_cli_accepts(tmp_path):
    """A row whose flags the sweep refuses would cost a GPU call to find out."""
    import types

    from qdrl_jax import sweep_cli
    from qdrl_jax.sweep import plan

    paper = experiment_scripts.load("paper_walker2d")
    args = types.SimpleNamespace(seeds=5, first_seed=100, steps=300_000, eval_every=12, eval_episodes=8,
                                 num_envs=None, quick=False)
    for env, script in (("walker2d", "walker2d_design"), ("humanoid", "paper_humanoid")):
        for name, flags in experiment_scripts.load(script).ROWS.items():
            argv = paper.sweep_argv(env, flags, args, ["--no-checkpoints"], str(tmp_path / name))
            config, grid, seeds, _ = sweep_cli.parse_args(argv)
            assert config.env == env and len(plan(config, grid, seeds)) == 5, name
