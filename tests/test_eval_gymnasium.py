"""experiments/eval_gymnasium.py on runs it can and cannot evaluate: refusals come before any policy
is restored or episode run, and a run copied without its log is still evaluated."""

from __future__ import annotations

import json
import os
import shutil

import pytest

import experiment_scripts

MEMBER = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                      "experiments", "results", "walker2d-1m", "raw", "quantum", "members", "c0-s0")


def copy_member(run_dir, without=()):
    """The committed walker2d member (config, logs, policy.msgpack) copied to `run_dir`."""
    shutil.copytree(MEMBER, run_dir)
    for name in without:
        os.remove(os.path.join(run_dir, name))
    return str(run_dir)


@pytest.mark.parametrize("value,message", [("99999999999999999999", "must lie in [0, 2^32)"),
                                           ("-1", "must be 0 or more")])
def test_a_seed_outside_what_a_run_takes_is_refused(tmp_path, refusal, value, message):
    run_dir = copy_member(tmp_path / "run")
    script = experiment_scripts.load("eval_gymnasium")
    line = refusal(lambda: script.main([run_dir, "--episodes", "1", "--mjx-episodes", "0", "--seed", value]))
    assert f"argument --seed: {message}" in line
    assert not os.path.exists(os.path.join(run_dir, "gymnasium_eval.json"))


def test_a_sweep_member_without_a_policy_is_refused_before_any_member_is_evaluated(tmp_path, refusal):
    copy_member(tmp_path / "sweep" / "members" / "a")
    copy_member(tmp_path / "sweep" / "members" / "b", without=("policy.msgpack",))
    script = experiment_scripts.load("eval_gymnasium")
    line = refusal(lambda: script.main([str(tmp_path / "sweep"), "--episodes", "1", "--mjx-episodes", "0"]))
    assert f"{tmp_path}/sweep/members/b: no checkpoint under checkpoints/ and no policy.msgpack" in line
    for member in "ab":
        assert not (tmp_path / "sweep" / "members" / member / "gymnasium_eval.json").exists()


def test_a_damaged_log_is_refused_naming_it_before_the_evaluation(tmp_path, refusal):
    run_dir = copy_member(tmp_path / "run")
    path = os.path.join(run_dir, "metrics.jsonl")
    with open(path) as f:
        lines = f.read().splitlines()
    with open(path, "w") as f:
        f.write("\n".join([lines[0], "{", *lines[1:]]) + "\n")
    script = experiment_scripts.load("eval_gymnasium")
    line = refusal(lambda: script.main([run_dir, "--episodes", "1", "--mjx-episodes", "0"]))
    assert f"{path}: line 2 is not JSON" in line
    assert not os.path.exists(os.path.join(run_dir, "gymnasium_eval.json"))


def test_a_run_without_its_log_is_evaluated_with_no_logged_return(tmp_path, capsys):
    run_dir = copy_member(tmp_path / "run", without=("metrics.jsonl",))
    script = experiment_scripts.load("eval_gymnasium")
    assert script.main([run_dir, "--episodes", "1", "--mjx-episodes", "0"]) == 0
    with open(os.path.join(run_dir, "gymnasium_eval.json")) as f:
        result = json.load(f)
    assert result["logged_eval_return"] is None and result["policy"] == "latest"
    assert len(result["gymnasium_episodes"]) == 1 and "mjx_return_mean" not in result
    assert capsys.readouterr().out.splitlines()[-1].split()[-2:] == ["n/a", "n/a"]  # MJX, logged
