"""The experiment scripts refuse bad input as the CLIs do: one line on stderr, exit code 2, and
nothing written (no results directory made, no report or JSON replaced)."""

from __future__ import annotations

import os
import shlex

import pytest

from qdrl_jax import sweep_cli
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
    (["--name", "no-such-study", "--", "--bogus-flag", "1"], "unrecognized arguments: --bogus-flag 1"),
    (["--name", "no-such-study", "--", "--seeds", "-3"], "--seeds -3"),
    (["--name", "no-such-study", "--", "--segment-chunks", "5"], "must divide --eval-every 12"),
    (["--name", "no-such-study", "--", "--devices", "64"], "--devices 64: jax sees"),
    (["--name", "no-such-study", "--", "--steps-per-chunk", "0"], "--steps-per-chunk must be positive"),
])
def test_paper_scripts_refuse_before_making_a_directory(argv, message, refusal, monkeypatch):
    monkeypatch.chdir(ROOT)  # run_paper works from the repository root
    monkeypatch.syspath_prepend(experiment_scripts.EXPERIMENTS)  # paper_walker2d imports report from there
    before = sorted(os.listdir(RESULTS))
    paper = experiment_scripts.load("paper_walker2d")
    monkeypatch.setattr(sweep_cli, "main", lambda argv: pytest.fail("a sweep ran"))
    assert message in refusal(lambda: paper.run_paper("walker2d", argv))
    assert sorted(os.listdir(RESULTS)) == before


def test_a_later_methods_bad_flags_stop_the_study_before_any_sweep(refusal, monkeypatch):
    """quantum would train for hours before quantum-critic's sweep refused --shots."""
    monkeypatch.chdir(ROOT)
    monkeypatch.syspath_prepend(experiment_scripts.EXPERIMENTS)
    monkeypatch.setattr(sweep_cli, "main", lambda argv: pytest.fail("a sweep ran"))
    before = sorted(os.listdir(RESULTS))
    design = experiment_scripts.load("walker2d_design")
    paper = experiment_scripts.load("paper_walker2d")
    argv = ["--name", "no-such-study", "--methods", "quantum,quantum-critic", "--", "--shots", "100"]
    line = refusal(lambda: paper.run_paper("walker2d", argv, methods=design.ROWS))
    assert ": error: quantum-critic: " in line and "--shots" in line, line
    assert sorted(os.listdir(RESULTS)) == before


def _study_in(tmp_path, monkeypatch):
    """paper_walker2d with its results under tmp_path, not the repository's."""
    monkeypatch.chdir(ROOT)  # run_paper's chdir is undone after the test
    monkeypatch.syspath_prepend(experiment_scripts.EXPERIMENTS)
    paper = experiment_scripts.load("paper_walker2d")
    monkeypatch.setattr(paper, "ROOT", str(tmp_path))
    (tmp_path / "experiments" / "results").mkdir(parents=True)
    return paper, tmp_path / "experiments" / "results"


def test_report_only_refuses_sweep_flags_it_would_ignore(tmp_path, monkeypatch, refusal):
    paper, results = _study_in(tmp_path, monkeypatch)  # not the committed study: a regression rewrites its report
    (results / "s" / "raw").mkdir(parents=True)
    line = refusal(lambda: paper.run_paper("walker2d", ["--report-only", "--name", "s", "--", "--shots", "1"]))
    assert "drop the sweep flags after -- (--shots 1)" in line
    assert list((results / "s").iterdir()) == [results / "s" / "raw"]


def test_a_sweep_refused_when_it_starts_leaves_no_empty_directory(tmp_path, monkeypatch):
    paper, results = _study_in(tmp_path, monkeypatch)
    monkeypatch.setattr(sweep_cli, "main", lambda argv: 2)  # e.g. an --out it cannot write
    assert paper.run_paper("walker2d", ["--name", "s", "--steps", "10", "--seeds", "1"]) == 2
    assert list(results.iterdir()) == []


def test_commands_txt_keeps_each_finished_sweep_when_a_later_one_fails(tmp_path, monkeypatch):
    paper, results = _study_in(tmp_path, monkeypatch)
    ran = []

    def sweep(argv):
        ran.append(argv)
        os.makedirs(argv[argv.index("--out") + 1])
        return 0 if len(ran) == 1 else 130  # the second is interrupted

    monkeypatch.setattr(sweep_cli, "main", sweep)
    assert paper.run_paper("walker2d", ["--name", "s", "--steps", "10", "--seeds", "1"]) == 130
    lines = (results / "s" / "commands.txt").read_text().splitlines()
    assert lines == ["python experiments/paper_walker2d.py --name s --steps 10 --seeds 1",
                     "python -m qdrl_jax.sweep " + shlex.join(ran[0])]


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
