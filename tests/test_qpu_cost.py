"""experiments/qpu_cost.py: the circuits a quantum run's training and evaluation execute."""

from __future__ import annotations

import os

import pytest

from qdrl_jax.config import Config
from qdrl_jax.train import with_env_defaults

import experiment_scripts


def write_config(run_dir, **kw):
    os.makedirs(run_dir)
    config = with_env_defaults(Config(), {"env": "walker2d", "quantum": True, "out": str(run_dir), **kw})
    (run_dir / "config.json").write_text(config.to_json())
    return config


def test_counts_of_the_walker2d_shots_study(tmp_path, capsys):
    """By hand for walker2d's defaults at 1M steps (128 envs, 64-step chunks, 32 updates of 128
    rows per step, 8,192 prefill steps): 122 chunks of 64 steps after 64 prefill steps; a
    17-qubit, L = 2 circuit shifts K = (3L + 2) n = 136 angles; evaluations after chunks 12, 24,
    ..., 120 and 122."""
    script = experiment_scripts.load("qpu_cost")
    config = write_config(tmp_path / "run", total_steps=1_000_000, shots=1000, eval_every=12, eval_episodes=8)
    c = script.cost(config)
    steps = 122 * 64
    assert c["env_steps"] == (64 + steps) * 128 == 1_007_616 and c["updates"] == steps * 32 and c["qubits"] == 17
    assert c["circuits"] == {"acting": steps * 128, "updates: forward": steps * 32 * 2 * 128,
                             "updates: parameter-shift gradient": steps * 32 * 2 * 136 * 128,
                             "evaluation (at most)": 11 * 8 * 1000}
    assert script.main([str(tmp_path / "run"), "--shot-rate", "1e3"]) == 0
    out = capsys.readouterr().out
    as_trained = steps * 128 + steps * 32 * 2 * 128 + 11 * 8 * 1000
    assert f"| total, as trained | {as_trained:,} | {as_trained / 1_007_616:,.1f} | {as_trained * 1000:.3g} | " \
           f"{as_trained * 1000 / 1e3 / 3600:,.1f} |" in out


@pytest.mark.parametrize("overrides, args, message", [
    ({"shots": 0}, [], "trained on exact expectations: give --shots N"),
    ({"quantum": False}, [], "trains a classical actor"),
    ({"shots": 100, "quantum_critic": True}, [], "trains quantum critics"),
    ({"shots": 100}, ["--shot-rate", "0"], "must be a positive finite number"),
    ({"shots": 100}, ["--shot-rate", "nan"], "must be a positive finite number"),
    ({"shots": 100}, ["--shot-rate", "inf"], "must be a positive finite number"),
    ({"shots": 100}, ["--shots", "-5"], "must be a positive integer"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, refusal, overrides, args, message):
    write_config(tmp_path / "run", **overrides)
    assert message in refusal(lambda: experiment_scripts.load("qpu_cost").main([str(tmp_path / "run"), *args]))


def test_a_bad_run_among_good_ones_is_refused_before_any_table(tmp_path, refusal):
    write_config(tmp_path / "good", shots=100)
    script = experiment_scripts.load("qpu_cost")
    assert "holds no run" in refusal(lambda: script.main([str(tmp_path / "good"), str(tmp_path / "nope")]))
