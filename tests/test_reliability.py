"""Bad input, NaNs, kills, Ctrl-C, damaged checkpoints, moved runs and full disks lose nothing."""

from __future__ import annotations

import dataclasses
import json
import errno
import os
import random
import shutil
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qdrl_jax import cli, quantum, sweep_cli, train
from qdrl_jax.checkpoint import Checkpointer, policy_info
from qdrl_jax.config import Config
from qdrl_jax.runlog import read_jsonl
from qdrl_jax.train import make_train, with_env_defaults
from qdrl_jax.validate import ConfigError, validate

POINT = ["--env", "point", "--total-steps", "2100", "--steps-per-chunk", "10", "--checkpoint-every", "1"]


def point(**kw) -> Config:
    return with_env_defaults(Config(), {"env": "point", **kw})


def restore_latest(run_dir: str, config: Config):
    ckpt = Checkpointer(os.path.join(run_dir, "checkpoints"))
    state = ckpt.restore(ckpt.latest_step(), jax.eval_shape(make_train(config).init, jax.random.PRNGKey(config.seed)))
    ckpt.close()
    return state


def assert_same_state(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.mark.parametrize("flags, message", [
    (["--env", "hopper"], "unknown env"),
    (["--env", "point", "--total-steps", "0"], "--total-steps must be positive"),
    (["--env", "point", "--num-envs", "-4"], "--num-envs must be positive"),
    (["--env", "point", "--batch-size", "0"], "--batch-size must be positive"),
    (["--env", "point", "--batch-size", "50000"], "larger than the replay buffer"),
    (["--env", "point", "--quantum", "--n-qubits", "100000"], "outside what the simulator supports"),
    (["--env", "point", "--quantum", "--n-qubits", "40", "--circuit-method", "statevector"], "statevector exceeds"),
    (["--env", "point", "--gamma", "1.5"], "--gamma"),
    (["--env", "point", "--quantum", "--n-layers", "3", "--circuit-method", "heisenberg"], "heisenberg needs"),
    (["--env", "point", "--quantum", "--circuit-method", "lightcone_kernel"], "--circuit-method must be one of"),
    (["--env", "point", "--mjx-step"], "the point env has no MJX"),
    (["--env", "point", "--quantum", "--entangler", "cnot"], "--entangler must be cz or none"),
    (["--env", "point", "--quantum", "--readout", "x"], "--readout must be z or zz"),
    (["--env", "point", "--quantum", "--shots", "-5"], "--shots must be 0"),
    (["--env", "point", "--quantum", "--readout-error", "1.5"], "probability in [0, 1)"),
    (["--env", "point", "--shots", "100"], "add --quantum"),
    (["--env", "point", "--quantum", "--shots", "100", "--readout", "zz"], "not for <Z_i Z_i+1>"),
    (["--env", "point", "--quantum", "--readout", "zz", "--circuit-method", "heisenberg"], "reads <Z_i> only"),
    (["--env", "point", "--quantum", "--entangler", "none", "--circuit-method", "heisenberg"], "closed form of the CZ ring"),
    (["--env", "point", "--actor-lr", "-1e-3"], "--actor-lr must be a positive finite"),  # a value, not a flag
    (["--env", "point", "--critic-lr", "nan"], "--critic-lr must be a positive finite"),
    (["--env", "point", "--circuit-lr", "inf"], "--circuit-lr must be a positive finite"),
    (["--env", "point", "--n-layers", "3", "--entangler", "none"], "--n-layers, --entangler: the circuit's, and "
                                                                  "this run has none; add --quantum"),
    (["--env", "point", "--qubits-per-obs"], "--qubits-per-obs: the circuit's"),
    (["--env", "point", "--quantum", "--actor-lr", "1e-3"], "which this quantum actor does not use; it trains "
                                                            "with --circuit-lr, --input-scale-lr, --head-lr"),
    (["--env", "point", "--head-lr", "1e-3", "--circuit-lr", "1e-2"], "--circuit-lr, --head-lr: a learning rate of "
                                                                      "the quantum actor"),
    (["--env", "point", "--eval-every", "-1"], "--eval-every must be positive (or 0"),
    (["--env", "point", "--seed", "4294967296"], "--seed must lie in [0, 2^32)"),  # its key would be seed 0's
    (["--env", "point", "--seed", "99999999999999999999"], "--seed must lie in [0, 2^32)"),
    (["--env", "point", "--buffer-size", "1000000000000"], "its replay needs"),
    (["--env", "point", "--quantum", "--n-qubits", "3", "--qubits-per-obs"], "drop --n-qubits 3"),
    (["--env", "point", "--actor-ema", "1.5"], "--actor-ema must lie in [0, 1]"),
    (["--env", "point", "--quantum", "--depolarizing", "1.0"], "--depolarizing is a probability in [0, 1)"),
    (["--env", "point", "--quantum", "--depolarizing", "-0.1"], "--depolarizing is a probability in [0, 1)"),
    (["--env", "point", "--depolarizing", "0.01"], "add --quantum"),
    (["--env", "point", "--quantum", "--quantum-critic", "--depolarizing", "0.01"], "drop --quantum-critic"),
    (["--env", "point", "--quantum", "--depolarizing", "0.01", "--circuit-method", "statevector"], "use --circuit-method lightcone"),
    (["--env", "point", "--quantum", "--depolarizing", "0.01", "--circuit-method", "heisenberg"], "use --circuit-method lightcone"),
    (["--env", "point", "--quantum", "--n-qubits", "17", "--n-layers", "6", "--depolarizing", "0.01"], "lower --n-layers"),
    (["--env", "point", "--quantum", "--shots-gradient", "finite-difference"], "--shots-gradient must be exact or parameter-shift"),
    (["--env", "point", "--shots", "100", "--quantum", "--shots-gradient", "parameter_shift"], "--shots-gradient must be"),
    (["--env", "point", "--shots-gradient", "parameter-shift"], "add --quantum"),
    (["--env", "point", "--quantum", "--quantum-critic", "--shots-gradient", "parameter-shift"], "drop --quantum-critic"),
    (["--env", "point", "--quantum", "--shots", "100", "--readout", "zz", "--shots-gradient", "parameter-shift"], "not for <Z_i Z_i+1>"),
])
def test_bad_config_is_one_line_and_exit_2(flags, message, capsys):
    assert cli.main(flags + ["--out", "/nonexistent/never-written"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("qdrl-train: error: ") and message in err[0], err
    assert not os.path.exists("/nonexistent/never-written")


@pytest.mark.parametrize("main", [cli.main, sweep_cli.main], ids=["train", "sweep"])
def test_abbreviated_and_unknown_flags_stop_the_run(main, capsys):
    """--total-step is a typo, not --total-steps: argparse's prefix matching is off."""
    with pytest.raises(SystemExit) as stop:
        main(["--env", "point", "--total-step", "100"])
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and len(err) == 1 and "unrecognized arguments: --total-step 100" in err[0], err


def test_a_run_and_a_sweep_never_share_a_directory(tmp_path, capsys):
    """Training into a sweep's directory, or a sweep into a run's, would replace its summary.json."""
    (tmp_path / "sweep" / "members").mkdir(parents=True)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.json").write_text(point().to_json())
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    assert cli.main(["--env", "point", "--out", str(tmp_path / "sweep")]) == 2
    assert "holds a sweep" in capsys.readouterr().err
    assert sweep_cli.main(["--env", "point", "--seeds", "2", "--out", str(tmp_path / "run")]) == 2
    assert "already holds a qdrl-train run" in capsys.readouterr().err
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before


@pytest.mark.parametrize("flags, message", [
    (["--seeds", "0"], "--seeds 0: give a positive count"),
    (["--segment-chunks", "0"], "argument --segment-chunks: must be a positive integer, got 0"),
    (["--devices", "0"], "argument --devices: must be a positive integer, got 0"),
    (["--devices", "64"], "--devices 64: jax sees"),
    (["--actor-lr", "3e-3,,1e-3"], "is not a comma list of numbers"),
    (["--actor-lr", "3e-3,3e-3"], "repeats a value"),
    (["--quantum", "--actor-lr", "3e-4,1e-3"], "--actor-lr: a learning rate of the classical actor"),
    (["--seeds", "4294967295,4294967296"], "seeds must lie in [0, 2^32)"),
    (["--seed", "5", "--seeds", "1,2"], "drop --seed"),
    (["--out", ""], "--out is empty"),
    (["--hidden", "64,x"], "is not a comma list of integers"),
    (["--eval-every", "2", "--segment-chunks", "4"], "must divide --eval-every 2"),
    (["--num-envs", "0"], "--num-envs must be positive"),  # before the schedule divides by it
    (["--steps-per-chunk", "0"], "--steps-per-chunk must be positive"),
])
def test_bad_sweep_flags_are_one_line_and_exit_2(flags, message, tmp_path, refusal):
    out = tmp_path / "sweep"
    assert message in refusal(lambda: sweep_cli.main(["--env", "point", "--out", str(out)] + flags))
    assert not out.exists()


@pytest.mark.parametrize("main", [cli.main, sweep_cli.main], ids=["train", "sweep"])
def test_unwritable_out_is_refused_before_compiling(main, tmp_path, capsys, monkeypatch):
    """CI runs as root, which no permission bit stops: a directory under a regular file cannot be made."""
    (tmp_path / "file").write_text("")
    from qdrl_jax import sweep

    for module in (cli, sweep):
        monkeypatch.setattr(module, "make_train", lambda *a, **k: pytest.fail("built before checking --out"))
    assert main(["--env", "point", "--out", str(tmp_path / "file" / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{tmp_path / 'file'} is a file, not a directory" in err[0], err
    assert main(["--env", "point", "--out", str(tmp_path / "file")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a file; give a directory" in err[0], err
    assert (tmp_path / "file").read_text() == ""


def test_n_qubits_beside_qubits_per_obs_sets_the_critics_or_is_refused():
    with pytest.raises(ConfigError, match="drop --n-qubits 16"):
        validate(point(quantum=True, qubits_per_obs=True, n_qubits=16))
    validate(point(quantum=True, qubits_per_obs=True, quantum_critic=True, n_qubits=16))


def test_statevector_memory_estimate_refuses_with_numbers():
    config = point(quantum=True, n_qubits=16, circuit_method="statevector", batch_size=4096, buffer_size=20000)
    with pytest.raises(ConfigError, match=r"needs about [\d.]+ GiB but the device has 1\.0 GiB"):
        validate(config, memory_bytes=2**30)
    validate(dataclasses.replace(config, batch_size=4, num_envs=4), memory_bytes=2**30)


def test_run_names_the_circuit_simulator_auto_picks():
    both = dataclasses.replace(Config(), env="walker2d", quantum=True, quantum_critic=True)
    want = {n: quantum.select_method(n, both.n_layers) for n in (17, 17 + 6)}  # walker2d's obs, obs + action
    assert cli.circuit_methods(both) == f"actor {want[17]}, critics {want[23]} (auto)"
    fixed = dataclasses.replace(Config(), quantum=True, circuit_method="lightcone")
    assert cli.circuit_methods(fixed) == "actor lightcone"


def test_bad_flag_in_a_real_process_has_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "qdrl_jax.train", "--env", "point", "--num-envs", "0"],
                          capture_output=True, text=True, cwd=tmp_path, env=_env(tmp_path))
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "qdrl-train: error: --num-envs must be positive" in proc.stderr


def test_nan_stops_training_and_keeps_last_good_checkpoint(tmp_path, monkeypatch):
    config = point(total_steps=2100, steps_per_chunk=10, checkpoint_every=1, out=str(tmp_path / "run"))
    trainer = make_train(config)
    bad_chunk = 4
    original = trainer.chunk

    def chunk_with_nan(state):
        state, out = original(state)
        poison = state.chunk >= bad_chunk
        nan_params = jax.tree_util.tree_map(lambda p: jnp.where(poison, jnp.nan, p), state.sac.critic_params)
        state = state.replace(sac=state.sac.replace(critic_params=nan_params))
        out = {**out, "params_finite": train.all_finite(nan_params)}
        return state, out

    monkeypatch.setattr(cli, "make_train", lambda c: trainer._replace(chunk=chunk_with_nan))
    with pytest.raises(cli.NonFiniteError, match=rf"non-finite parameters at chunk {bad_chunk} .*last good checkpoint: chunk {bad_chunk - 1}"):
        cli.run(config, log=lambda *_: None)
    state = restore_latest(config.out, config)
    assert int(state.chunk) == bad_chunk - 1
    assert bool(train.all_finite(state.sac.critic_params))
    assert [r["chunk"] for r in read_jsonl(os.path.join(config.out, "metrics.jsonl"))] == list(range(1, bad_chunk))


def test_a_run_is_refused_inside_another_and_an_empty_out(tmp_path, refusal):
    """An --out inside a run (its checkpoints/, say) would be moved aside or pruned with that run's
    checkpoints; an empty --out, as from an unset shell variable, is not the default."""
    holder = tmp_path / "run"
    (holder / "checkpoints").mkdir(parents=True)
    (holder / "config.json").write_text(point().to_json())
    inner = holder / "checkpoints" / "5"
    assert f"lies inside the run in {holder}" in refusal(lambda: cli.main(POINT + ["--out", str(inner)]))
    assert not inner.exists()
    assert "--out is empty" in refusal(lambda: cli.main(POINT + ["--out", ""]))


def test_resume_refuses_missing_foreign_or_corrupt_runs(tmp_path, capsys, refusal):
    assert cli.main(["--resume", "--out", str(tmp_path / "nothing")]) == 2
    assert "--resume: " in (err := capsys.readouterr().err) and "holds no run (no config.json)" in err
    run_dir = str(tmp_path / "run")
    assert cli.main(POINT + ["--total-steps", "1000", "--out", run_dir]) == 0
    metrics_before = open(os.path.join(run_dir, "metrics.jsonl")).read()
    assert cli.main(["--resume", "--out", run_dir, "--env", "walker2d"]) == 2
    assert "env='point'" in capsys.readouterr().err
    assert cli.main(["--resume", "--out", run_dir, "--batch-size", "7"]) == 2
    metrics = os.path.join(run_dir, "metrics.jsonl")
    capsys.readouterr()
    with open(metrics, "w") as f:  # a log line damaged by hand: refused before compiling, the log kept
        f.write("{not json\n" + metrics_before)
    assert "line 1 is not JSON; mend or delete" in refusal(lambda: cli.main(["--resume", "--out", run_dir]))
    assert open(metrics).read() == "{not json\n" + metrics_before
    with open(metrics, "w") as f:
        f.write(metrics_before)
    # Corrupt every array file of every checkpoint.
    damage(os.path.join(run_dir, "checkpoints"))
    capsys.readouterr()
    assert cli.main(["--resume", "--out", run_dir, "--total-steps", "2100"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no checkpoint in" in err[0] and "restores" in err[0] and "new --out" in err[0], err
    assert open(os.path.join(run_dir, "metrics.jsonl")).read() == metrics_before
    assert not any(name.endswith(".damaged") for name in os.listdir(os.path.join(run_dir, "checkpoints")))  # none moved
    # With no checkpoint at all (an empty checkpoints/), or a config.json that is no config, the
    # resume is refused and the logs stay as they are: a run never starts over in place.
    shutil.rmtree(os.path.join(run_dir, "checkpoints"))
    assert "no checkpoint in" in refusal(lambda: cli.main(["--resume", "--out", run_dir]))
    assert not os.path.exists(os.path.join(run_dir, "checkpoints"))  # the refusal made none
    os.makedirs(os.path.join(run_dir, "checkpoints"))
    assert "no checkpoint in" in refusal(lambda: cli.main(["--resume", "--out", run_dir]))  # before tracing
    assert open(os.path.join(run_dir, "metrics.jsonl")).read() == metrics_before
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        f.write("{}")
    assert cli.main(["--resume", "--out", run_dir]) == 2
    assert "is not a qdrl-jax config" in capsys.readouterr().err


def test_every_command_that_reads_a_run_refuses_a_missing_or_corrupt_one_alike(tmp_path, refusal):
    """They all read the run through trained.load_config: a directory without config.json, or with
    one that is no config, is refused in one line that names it, and nothing is written."""
    import experiment_scripts

    from qdrl_jax import circuit_diagram, export, render

    commands = {
        "qdrl-train --resume": lambda d: cli.main(["--resume", "--out", d]),
        "qdrl-render": lambda d: render.main([d]),
        "qdrl-export": lambda d: export.main([d]),
        "circuit_diagram": lambda d: circuit_diagram.main(["--run", d]),
        **{script: (lambda name: lambda d: experiment_scripts.load(name).main([d]))(script)
           for script in ("eval_gymnasium", "hardware_eval", "qpu_cost")},
    }
    empty, corrupt, swept = tmp_path / "empty", tmp_path / "corrupt", tmp_path / "sweep"
    empty.mkdir()
    corrupt.mkdir()
    (swept / "members").mkdir(parents=True)
    (corrupt / "config.json").write_text('{"env": "walker2d", "no_such_field": 1}')
    for name, command in commands.items():
        assert f"{empty} holds no run (no config.json)" in refusal(lambda: command(str(empty))), name
        line = refusal(lambda: command(str(corrupt)))
        assert "config.json is not a qdrl-jax config" in line and "no_such_field" in line, (name, line)
        line = refusal(lambda: command(str(swept)))  # eval_gymnasium evaluates a sweep's members, here none
        assert (f"{swept}/members holds no member" if name == "eval_gymnasium" else
                f"holds a sweep, not a run; pass one of its members, {swept}/members/<name>") in line, (name, line)
    assert os.listdir(empty) == [] and os.listdir(corrupt) == ["config.json"] and os.listdir(swept) == ["members"]


def damage(directory: str, step: int | None = None) -> None:
    """Truncate every array file of checkpoint `step` (default: all) under `directory`."""
    for root, _, files in os.walk(directory if step is None else os.path.join(directory, str(step))):
        for name in files:
            if "ocdbt" in root or name.endswith(".ocdbt") or "d" == os.path.basename(root):
                with open(os.path.join(root, name), "r+b") as f:
                    f.truncate(3)


def tensorboard_steps(run_dir: str, tag: str = "critic_loss") -> list[int]:
    """The env steps of every `tag` scalar in the run's TensorBoard event files (TFRecord framing:
    length, its CRC, the Event proto, its CRC)."""
    import struct

    from tensorboardX.proto import event_pb2

    steps = []
    for name in sorted(os.listdir(os.path.join(run_dir, "tb"))):
        data = open(os.path.join(run_dir, "tb", name), "rb").read()
        at = 0
        while at < len(data):
            (length,) = struct.unpack("<Q", data[at:at + 8])
            event = event_pb2.Event.FromString(data[at + 12:at + 12 + length])
            at += 16 + length
            steps += [event.step for v in event.summary.value if v.tag == tag]
    return sorted(steps)


def test_resume_skips_a_damaged_checkpoint_and_equals_an_uninterrupted_run(tmp_path, capsys):
    """The newest checkpoint damaged, --resume moves it aside and resumes from the one before;
    logs past that one are cut, and the run ends bit for bit where an uninterrupted one does."""
    reference, run_dir = str(tmp_path / "reference"), str(tmp_path / "run")
    assert cli.main(POINT + ["--out", reference]) == 0
    assert cli.main(POINT + ["--total-steps", "1500", "--out", run_dir]) == 0  # chunks 1..7, checkpoints 5..7
    damage(os.path.join(run_dir, "checkpoints"), 7)
    capsys.readouterr()
    assert cli.main(["--resume", "--out", run_dir, "--total-steps", "2100"]) == 0
    out = capsys.readouterr().out
    assert "checkpoint 7 " in out and "moved aside as 7.damaged; resuming from checkpoint 6" in out, out
    assert os.path.isdir(os.path.join(run_dir, "checkpoints", "7.damaged"))
    config = cli.load_for_resume(reference, {})
    assert_same_state(restore_latest(reference, config), restore_latest(run_dir, config))
    drop = {"sps", "wall_s"}
    rows = lambda d: [{k: v for k, v in r.items() if k not in drop} for r in read_jsonl(os.path.join(d, "metrics.jsonl"))]  # noqa: E731
    assert rows(reference) == rows(run_dir)
    episodes = lambda d: open(os.path.join(d, "episodes.csv"), "rb").read()  # noqa: E731  (bytes: line endings too)
    assert episodes(reference) == episodes(run_dir)
    assert tensorboard_steps(run_dir) == tensorboard_steps(reference) == [r["env_steps"] for r in rows(reference)]
    # The 1,500-step run's best, its final evaluation at chunk 7, is not one the 2,100-step schedule
    # makes: set aside, the best is the uninterrupted run's (chunk 10's, its only evaluation).
    assert "chunk 7, which this resume does not evaluate again" in out, out
    assert os.path.exists(os.path.join(run_dir, "policy_best.msgpack.chunk-7.set-aside"))
    assert policy_info(run_dir, "best") == policy_info(reference, "best") and policy_info(run_dir, "best")["chunk"] == 10
    assert json.load(open(os.path.join(run_dir, "config.json")))["total_steps"] == 2100  # the budget it trained to
    # Checkpoint 10 damaged, a resume that ends sooner: chunk 10's best is set aside too.
    damage(os.path.join(run_dir, "checkpoints"), 10)
    with open(os.path.join(run_dir, "policy.msgpack"), "wb") as f:  # and a policy file cut short
        f.write(b"\x85\xa6policy")
    assert cli.main(["--resume", "--out", run_dir, "--total-steps", "1500"]) == 0
    assert "chunk 10, which this resume does not evaluate again" in capsys.readouterr().out
    assert not os.path.exists(os.path.join(run_dir, "policy_best.msgpack"))
    assert policy_info(run_dir)["chunk"] == 9  # the latest policy is the resumed checkpoint's, not chunk 10's
    summary = json.load(open(os.path.join(run_dir, "summary.json")))
    assert summary["evaluations"] == 0 and summary["best_eval_env_steps"] is None  # none logged up to chunk 9


def test_resume_trains_the_directory_given_wherever_it_moved(tmp_path, monkeypatch):
    """config.json holds no `out`: a copied run resumes in the copy, from any working directory,
    and the original stays as it was."""
    monkeypatch.chdir(tmp_path)
    assert cli.main(POINT + ["--total-steps", "1000", "--out", "runs/original"]) == 0
    assert "out" not in json.loads((tmp_path / "runs" / "original" / "config.json").read_text())
    shutil.copytree(tmp_path / "runs" / "original", tmp_path / "copy")
    before = (tmp_path / "runs" / "original" / "metrics.jsonl").read_text()
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    assert cli.main(["--resume", "--out", str(tmp_path / "copy"), "--total-steps", "2100"]) == 0
    assert (tmp_path / "runs" / "original" / "metrics.jsonl").read_text() == before
    assert len(read_jsonl(str(tmp_path / "copy" / "metrics.jsonl"))) == 10
    assert not (tmp_path / "elsewhere" / "runs").exists()


def test_full_disk_at_a_checkpoint_stops_with_one_line_and_keeps_the_last(tmp_path, capsys, monkeypatch):
    run_dir = str(tmp_path / "run")
    real_save = Checkpointer.save

    def save(self, step, state):
        if step == 3:  # orbax's writer, as a full disk fails it
            raise self._failed(step, OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)))
        real_save(self, step, state)

    monkeypatch.setattr(Checkpointer, "save", save)
    assert cli.main(POINT + ["--out", run_dir]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "could not write checkpoint 3" in err[0] and "No space left on device" in err[0], err
    assert "checkpoint 2 is the last complete one" in err[0]
    monkeypatch.setattr(Checkpointer, "save", real_save)
    state = restore_latest(run_dir, cli.load_for_resume(run_dir, {}))
    assert int(state.chunk) == 2
    # The policy file's writer, as a full disk fails it: one line, and no half-written file left.
    from qdrl_jax import checkpoint

    def write_bytes(path, blob):
        with open(path, "wb") as f:
            f.write(blob[:10])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(checkpoint, "_write_bytes", write_bytes)
    capsys.readouterr()
    assert cli.main(POINT + ["--out", str(tmp_path / "policy")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "could not write" in err[0] and "policy.msgpack" in err[0], err
    assert not os.path.exists(tmp_path / "policy" / "policy.msgpack.tmp")


def test_refused_resume_in_a_real_process_prints_no_traceback(tmp_path):
    """Every error path closes orbax's checkpointer: no thread of it dies loudly at exit."""
    run_dir = str(tmp_path / "run")
    assert _train(POINT + ["--total-steps", "1000", "--out", run_dir], tmp_path).wait() == 0
    damage(os.path.join(run_dir, "checkpoints"))
    proc = subprocess.run([sys.executable, "-m", "qdrl_jax.train", "--resume", "--out", run_dir],
                          capture_output=True, text=True, cwd=tmp_path, env=_env(tmp_path))
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and "Event loop is closed" not in proc.stderr, proc.stderr
    assert "no checkpoint in" in proc.stderr


def test_a_sweeps_lines_reach_a_pipe_as_it_prints_them(tmp_path):
    """Without PYTHONUNBUFFERED, as under nohup or tee: the line that says what the sweep compiles
    arrives while it compiles, not when the sweep ends."""
    env = {k: v for k, v in _env(tmp_path).items() if k != "PYTHONUNBUFFERED"}
    proc = subprocess.Popen([sys.executable, "-m", "qdrl_jax.sweep", *POINT, "--seeds", "2", "--out", "sweep"],
                            cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if line.startswith(("compiling init", "loading compiled programs")):  # the suite's cache may hold them
                break
        assert lines and lines[-1].startswith(("compiling init", "loading compiled programs")), lines
        assert not (tmp_path / "sweep" / "summary.json").exists()  # still to compile and train
    finally:
        proc.kill()
        proc.wait()


def _env(tmp_path) -> dict:
    # The suite's persistent compilation cache (conftest.py, inherited through os.environ), with
    # every entry kept, makes each subprocess's compile a cache hit.
    return {**os.environ, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
            "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0", "PYTHONUNBUFFERED": "1",
            "PYTHONPATH": os.path.dirname(os.path.dirname(os.path.abspath(__file__)))}


def _train(args, tmp_path, **popen):
    return subprocess.Popen([sys.executable, "-m", "qdrl_jax.train", *args], cwd=tmp_path, env=popen.pop("env", _env(tmp_path)),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **popen)


def _wait_for_chunk(run_dir: str, chunk: int, timeout: float = 120.0) -> None:
    path = os.path.join(run_dir, "metrics.jsonl")
    deadline = time.time() + timeout
    while time.time() < deadline:
        if os.path.exists(path) and len(read_jsonl(path)) >= chunk:
            return
        time.sleep(0.05)
    raise TimeoutError(f"chunk {chunk} never logged in {run_dir}")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """The point run the interrupted ones must equal: its final state and its metrics rows."""
    tmp_path = tmp_path_factory.mktemp("uninterrupted")
    run_dir = str(tmp_path / "run")
    assert _train(POINT + ["--out", run_dir], tmp_path).wait() == 0
    config = cli.load_for_resume(run_dir, {})
    return config, restore_latest(run_dir, config), _rows(run_dir)


def _rows(run_dir: str) -> list[dict]:
    """metrics.jsonl less its timings."""
    drop = {"sps", "wall_s"}
    return [{k: v for k, v in r.items() if k not in drop} for r in read_jsonl(os.path.join(run_dir, "metrics.jsonl"))]


def test_sigkill_at_any_moment_resumes_bit_identical(tmp_path, uninterrupted):
    config, expected, rows = uninterrupted
    rng = random.Random(0)
    # Kill inside a checkpoint write (fault injection), then at random moments of later runs.
    run_dir = str(tmp_path / "killed")
    proc = _train(POINT + ["--out", run_dir], tmp_path, env={**_env(tmp_path), "QDRL_FAULT_KILL_IN_SAVE": "2"})
    assert proc.wait() == -signal.SIGKILL
    for kill_at_chunk in (4, 7):  # of 10; a killed run's log runs at most one chunk past its checkpoint
        proc = _train(["--resume", "--out", run_dir], tmp_path)
        _wait_for_chunk(run_dir, kill_at_chunk)
        time.sleep(rng.uniform(0.0, 0.3))
        proc.kill()
        proc.wait()
    assert _train(["--resume", "--out", run_dir], tmp_path).wait() == 0
    assert_same_state(expected, restore_latest(run_dir, config))
    assert _rows(run_dir) == rows


def test_ctrl_c_finishes_chunk_checkpoints_and_exits_130(tmp_path, uninterrupted):
    config, expected, rows = uninterrupted
    run_dir = str(tmp_path / "run")
    proc = _train(POINT + ["--out", run_dir], tmp_path)
    _wait_for_chunk(run_dir, 2)
    proc.send_signal(signal.SIGINT)
    output, _ = proc.communicate(timeout=120)
    assert proc.returncode == 130, output
    logged = len(read_jsonl(os.path.join(run_dir, "metrics.jsonl")))
    steps = Checkpointer(os.path.join(run_dir, "checkpoints")).all_steps()
    assert max(steps) == logged, (steps, logged)
    assert "--resume" in output
    assert _train(["--resume", "--out", run_dir], tmp_path).wait() == 0
    assert_same_state(expected, restore_latest(run_dir, config))
    assert _rows(run_dir) == rows


def test_a_log_line_cut_off_by_a_kill_is_left_out_and_a_damaged_one_named(tmp_path):
    path = tmp_path / "metrics.jsonl"
    path.write_text('{"chunk": 1}\n{"chunk": 2')  # killed inside the second row's write
    assert read_jsonl(str(path)) == [{"chunk": 1}]
    path.write_text('{"chunk": 1}\n{"chu\n{"chunk": 3}\n')
    with pytest.raises(ValueError, match="metrics.jsonl: line 2 is not JSON"):
        read_jsonl(str(path))


def test_a_cut_off_policy_file_is_refused_by_name(tmp_path):
    """A policy file cut short (a copy that stopped) is named in the error the commands report."""
    from qdrl_jax.checkpoint import POLICY_FILES, load_policy

    path = tmp_path / POLICY_FILES["best"]
    path.write_bytes(b"\x82\xa6policy\x81")  # a msgpack map cut off inside its first value
    with pytest.raises(ValueError, match=f"{path} is no policy file"):
        load_policy(str(tmp_path), None, "best")


def test_resuming_a_finished_run_compiles_nothing_and_changes_no_log(tmp_path, capsys):
    """A run trained to its --total-steps, resumed with no larger budget, says so and exits 0
    without compiling its programs, its logs as they were."""
    run_dir = str(tmp_path / "run")
    assert cli.main(POINT + ["--total-steps", "1000", "--out", run_dir, "--no-compile-cache"]) == 0
    metrics = open(os.path.join(run_dir, "metrics.jsonl")).read()
    capsys.readouterr()
    assert cli.main(["--resume", "--out", run_dir, "--no-compile-cache"]) == 0
    out = capsys.readouterr().out
    assert "pass a larger --total-steps to train on" in out and "compiling" not in out, out
    assert open(os.path.join(run_dir, "metrics.jsonl")).read() == metrics


def test_a_run_with_no_policy_at_all_says_only_that(tmp_path):
    """No best file, no checkpoint, no policy.msgpack: the error alone, with no line before it
    promising the latest policy."""
    from qdrl_jax.checkpoint import restore_sac

    said = []
    with pytest.raises(FileNotFoundError, match="no checkpoint under checkpoints/ and no policy.msgpack"):
        restore_sac(str(tmp_path), None, "best", said.append)
    assert said == []
