"""experiments/hardware_eval.py: a quantum policy's evaluation over shots x depolarizing noise."""

from __future__ import annotations

import dataclasses
import json
import os

import jax
import numpy as np
import pytest

from qdrl_jax.checkpoint import save_policy
from qdrl_jax.config import Config
from qdrl_jax.train import make_train, with_env_defaults

import experiment_scripts


def write_run(run_dir, **kw):
    """A run directory with its config and an (untrained) policy, as hardware_eval reads it."""
    config = with_env_defaults(Config(), {"env": "point", "quantum": True, "eval_episodes": 4, "out": str(run_dir), **kw})
    os.makedirs(run_dir)
    (run_dir / "config.json").write_text(config.to_json())
    state = make_train(config).sac.init(jax.random.PRNGKey(1))
    save_policy(str(run_dir), state, env_steps=0, chunk=0, which="best", eval_return=0.0)
    return config, state


def test_grid_of_shots_and_noise_with_the_exact_corner_as_the_runs_own_evaluation(tmp_path, capsys):
    config, state = write_run(tmp_path / "run")
    script = experiment_scripts.load("hardware_eval")
    assert script.main([str(tmp_path / "run"), "--shots", "0,50", "--depolarizing", "0,0.2", "--episodes", "4"]) == 0
    result = json.loads((tmp_path / "run" / "hardware_eval.json").read_text())
    cells = {(c["shots"], c["depolarizing"]): c for c in result["cells"]}
    assert sorted(cells) == [(0, 0.0), (0, 0.2), (50, 0.0), (50, 0.2)]
    for shots in (0, 50):  # each cell is the run's own evaluation with that readout
        want = jax.device_get(jax.jit(make_train(dataclasses.replace(config, shots=shots)).evaluate_policy)(
            state, jax.random.PRNGKey(0)))
        np.testing.assert_allclose(cells[shots, 0.0]["returns"], want["return"], rtol=1e-6)
    assert not np.allclose(cells[50, 0.0]["returns"], cells[0, 0.0]["returns"])
    # Gate noise changes what the actor does; the returns stay finite, one per episode.
    assert not np.allclose(cells[0, 0.2]["returns"], cells[0, 0.0]["returns"])
    assert all(len(c["returns"]) == 4 and np.isfinite(c["returns"]).all() for c in cells.values())
    assert (tmp_path / "run" / "hardware_eval.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = capsys.readouterr().out
    assert "| shots | p = 0 | p = 0.2 |" in out and "| exact |" in out and "| 50 |" in out


@pytest.mark.parametrize("args,overrides,message", [
    (["--depolarizing", "1.5"], {}, "--depolarizing is a probability"),
    (["--shots", "-3"], {}, "--shots must be"),
    ([], {"quantum": False}, "trained a classical actor"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, args, overrides, message):
    write_run(tmp_path / "run", **overrides)
    assert experiment_scripts.load("hardware_eval").main([str(tmp_path / "run"), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert ": error: " in err and message in err and "\n" not in err
    assert not (tmp_path / "run" / "hardware_eval.json").exists()


@pytest.mark.parametrize("value", ["99999999999999999999", "4294967296", "-1"])
def test_a_seed_outside_what_a_run_takes_is_refused(tmp_path, refusal, value):
    write_run(tmp_path / "run")
    script = experiment_scripts.load("hardware_eval")
    assert "argument --seed: must" in refusal(lambda: script.main([str(tmp_path / "run"), "--seed", value]))
    assert not (tmp_path / "run" / "hardware_eval.json").exists()


def test_a_refused_run_leaves_no_out_directory_and_a_written_one_makes_it(tmp_path, refusal):
    write_run(tmp_path / "run")
    (tmp_path / "file").write_text("x")
    os.remove(tmp_path / "run" / "policy_best.msgpack")  # nothing to evaluate
    script = experiment_scripts.load("hardware_eval")
    line = refusal(lambda: script.main([str(tmp_path / "run"), "--out", str(tmp_path / "new" / "dir")]))
    assert "no checkpoint under checkpoints/ and no policy.msgpack" in line
    write_run(tmp_path / "good")
    line = refusal(lambda: script.main([str(tmp_path / "good"), "--out", str(tmp_path / "file" / "dir")]))
    assert f"{tmp_path / 'file'} is a file, not a directory" in line
    line = refusal(lambda: script.main([str(tmp_path / "good"), "--out", str(tmp_path / "file")]))
    assert f"--out {tmp_path / 'file'}: {tmp_path / 'file'} is a file, not a directory" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "good", "run"]
    # Made only when its files are written.
    args = ["--shots", "0", "--depolarizing", "0", "--episodes", "1", "--out", str(tmp_path / "new" / "dir")]
    assert script.main([str(tmp_path / "good"), *args]) == 0
    assert sorted(os.listdir(tmp_path / "new" / "dir")) == ["hardware_eval.json", "hardware_eval.png"]
