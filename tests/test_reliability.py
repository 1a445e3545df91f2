"""Bad input, NaNs, kills and Ctrl-C lose nothing (issue 6)."""

from __future__ import annotations

import dataclasses
import os
import random
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qdrl_jax import cli, quantum, train
from qdrl_jax.checkpoint import Checkpointer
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
    (["--env", "point", "--quantum", "--n-layers", "3", "--circuit-method", "lightcone_kernel"], "lightcone_kernel needs"),
    (["--env", "point", "--quantum", "--n-layers", "3", "--circuit-method", "heisenberg"], "heisenberg needs"),
    (["--env", "point", "--quantum-critic", "--merged-twin-critics"], "--merged-twin-critics applies to classical"),
    (["--env", "walker2d", "--substeps", "unroled"], "--substeps must be one of scan, unrolled"),
    (["--env", "point", "--solver-loop", "fixed"], "the point env has no MJX"),
    (["--env", "humanoid", "--cholesky", "inline"], "--cholesky inline writes out factorisations of up to 16 rows"),
])
def test_bad_config_is_one_line_and_exit_2(flags, message, capsys):
    assert cli.run_cli(flags + ["--out", "/nonexistent/never-written"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and message in err[0], err
    assert not os.path.exists("/nonexistent/never-written")


def test_inline_cholesky_under_gpu_graphs_needs_a_fixed_newton_loop_and_device_env_loops():
    """On an H100 the inline factorisations under concurrent graphs stop the first program with an
    XLA INTERNAL error (BENCHMARKS.md); without the graphs, or off the GPU, the config stands."""
    inline = with_env_defaults(Config(), {"env": "walker2d", "cholesky": "inline", "solver_loop": "while"})
    with pytest.raises(ConfigError, match=r"--solver-loop fixed \(or unrolled\) or --no-gpu-graphs"):
        validate(inline, backend="gpu")
    validate(inline, backend="cpu")
    validate(dataclasses.replace(inline, gpu_graphs=False), backend="gpu")
    validate(dataclasses.replace(inline, cholesky="library"), backend="gpu")
    for loop in ("fixed", "unrolled"):  # no Newton loop of unknown length inside the unrolled loops
        validate(dataclasses.replace(inline, solver_loop=loop), backend="gpu")
        with pytest.raises(ConfigError, match="--env-loops device"):  # whole chunks unrolled into graphs
            validate(dataclasses.replace(inline, solver_loop=loop, env_loops="scan"), backend="gpu")
        validate(dataclasses.replace(inline, solver_loop=loop, env_loops="scan"), backend="cpu")
    with pytest.raises(ConfigError, match="--env-loops must be one of auto, scan, device"):
        validate(dataclasses.replace(inline, env_loops="host"), backend="cpu")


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
    assert "Traceback" not in proc.stderr and "error: --num-envs must be positive" in proc.stderr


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


def test_resume_refuses_missing_foreign_or_corrupt_runs(tmp_path, capsys):
    assert cli.run_cli(["--resume", "--out", str(tmp_path / "nothing")]) == 2
    assert "no run to resume" in capsys.readouterr().err
    run_dir = str(tmp_path / "run")
    assert cli.run_cli(POINT + ["--total-steps", "1000", "--out", run_dir]) == 0
    metrics_before = open(os.path.join(run_dir, "metrics.jsonl")).read()
    assert cli.run_cli(["--resume", "--out", run_dir, "--env", "walker2d"]) == 2
    assert "env='point'" in capsys.readouterr().err
    assert cli.run_cli(["--resume", "--out", run_dir, "--batch-size", "7"]) == 2
    # Corrupt every array file of the latest checkpoint.
    latest = os.path.join(run_dir, "checkpoints", str(Checkpointer(os.path.join(run_dir, "checkpoints")).latest_step()))
    for root, _, files in os.walk(latest):
        for name in files:
            if "ocdbt" in root or name.endswith(".ocdbt") or "d" == os.path.basename(root):
                with open(os.path.join(root, name), "wb") as f:
                    f.write(b"garbage")
    capsys.readouterr()
    assert cli.run_cli(["--resume", "--out", run_dir, "--total-steps", "2100"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot be restored" in err[0]
    assert open(os.path.join(run_dir, "metrics.jsonl")).read() == metrics_before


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


def test_sigkill_at_any_moment_resumes_bit_identical(tmp_path):
    reference = str(tmp_path / "reference")
    assert _train(POINT + ["--out", reference], tmp_path).wait() == 0
    config = cli.load_for_resume(reference, {})
    expected = restore_latest(reference, config)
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
    drop = {"sps", "wall_s"}
    rows = lambda d: [{k: v for k, v in r.items() if k not in drop} for r in read_jsonl(os.path.join(d, "metrics.jsonl"))]  # noqa: E731
    assert rows(reference) == rows(run_dir)


def test_ctrl_c_finishes_chunk_checkpoints_and_exits_130(tmp_path):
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
