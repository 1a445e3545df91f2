"""qdrl-export: the trained circuit as OpenQASM, read back by PennyLane, gives our <Z_i>."""

from __future__ import annotations

import json
import os

import jax
import numpy as np
import pennylane as qml
import pytest

from qdrl_jax import export, normalization
from qdrl_jax.checkpoint import save_policy
from qdrl_jax.config import Config
from qdrl_jax.sac import make_sac
from qdrl_jax.train import make_env, with_env_defaults

OBS = [0.4, -1.3, 0.7, 2.1]  # a point-task observation (4 dims)


def quantum_run(run_dir, **overrides):
    """A quantum run directory with a policy of random angles and nontrivial observation statistics."""
    config = with_env_defaults(Config(), {"env": "point", "quantum": True, "out": str(run_dir), **overrides})
    os.makedirs(run_dir)
    (run_dir / "config.json").write_text(config.to_json())
    env = make_env(config)
    sac = make_sac(config, env.observation_size, env.action_size)
    state = sac.init(jax.random.PRNGKey(3))
    samples = jax.random.normal(jax.random.PRNGKey(4), (64, env.observation_size)) * 2.0 + 0.5
    state = state.replace(obs_stats=normalization.update(state.obs_stats, samples, np.ones(64, np.float32)))
    save_policy(str(run_dir), state, 100, 2, which="best", eval_return=-7.0)
    return sac, state


def pennylane_expvals(qasm: str, n: int) -> np.ndarray:
    """<Z_i> of the QASM in default.qubit (float64). PennyLane's interpreter reads neither the
    standard include nor measurements, so those lines go; the state before them is the circuit's."""
    body = "\n".join(line for line in qasm.splitlines() if not line.startswith(("include", "bit", "c = measure")))
    wires = [f"q[{i}]" for i in range(n)]

    @qml.qnode(qml.device("default.qubit", wires=wires))
    def circuit():
        qml.from_qasm3(body)()
        return [qml.expval(qml.PauliZ(w)) for w in wires]

    return np.array(circuit(), np.float64)


@pytest.mark.parametrize("overrides", [{}, {"n_qubits": 3}, {"entangler": "none"}, {"readout": "zz"}],
                         ids=["qubit-per-obs", "encoder", "no-entangler", "pair-readout"])
def test_qasm_read_back_by_pennylane_gives_our_expvals(tmp_path, overrides):
    sac, state = quantum_run(tmp_path / "run", **overrides)
    qasm_path, json_path = export.export_run(str(tmp_path / "run"), obs=OBS, log=lambda *_: None)
    record = json.loads(open(json_path).read())
    assert (record["policy"], record["chunk"], record["observation"]) == ("best", 2, OBS)
    qasm = open(qasm_path).read()
    assert qasm.startswith("OPENQASM 3.0;") and qasm.rstrip().endswith("c = measure q;")
    n, L = record["n_qubits"], record["n_layers"]
    rings = 0 if overrides.get("entangler") == "none" else L * n  # a ring of n CZs per layer
    assert qasm.count("\nrz(") == L * n and qasm.count("\ncz ") == rings  # and no final RZ
    assert len(record["expvals"]) == (2 * n if overrides.get("readout") == "zz" else n)
    np.testing.assert_allclose(pennylane_expvals(qasm, n), record["expvals"][:n], atol=1e-6)
    # The record's action is the policy's, through the head it lists.
    want = np.asarray(sac.deterministic_policy(state, np.asarray([OBS], np.float32))[0])
    np.testing.assert_allclose(record["action"], want, atol=1e-5)
    # OpenQASM 2: the same gates under its own header and registers.
    qasm2 = open(export.export_run(str(tmp_path / "run"), "qasm2", OBS, out=str(tmp_path / "v2"),
                                   log=lambda *_: None)[0]).read()
    gates = lambda text: [ln for ln in text.splitlines() if ln.startswith(("rx", "ry", "rz", "cz"))]  # noqa: E731
    assert qasm2.startswith("OPENQASM 2.0;") and "qreg q[" in qasm2 and gates(qasm2) == gates(qasm)


def test_cli_refuses_bad_input_in_one_line(tmp_path, capsys, monkeypatch):
    quantum_run(tmp_path / "run")
    # Refused before the policy is restored: none of what follows needs it.
    monkeypatch.setattr(export, "load_run", lambda *args, **kwargs: pytest.fail("restored before refusing"))
    assert export.main([str(tmp_path / "run"), "--obs", "1,2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--obs has 2 values" in err[0], err
    assert export.main([str(tmp_path / "run"), "--obs", "1,x,2,3"]) == 2
    assert "comma-separated numbers" in capsys.readouterr().err
    assert export.main([str(tmp_path / "run"), "--obs", "nan,0,0,0"]) == 2
    assert "non-finite" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert export.main([str(tmp_path / "run"), "--out", str(tmp_path / "file" / "circuit")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{tmp_path / 'file'} is a file, not a directory" in err[0], err
    classical = tmp_path / "classical"
    classical.mkdir()
    (classical / "config.json").write_text(with_env_defaults(Config(), {"env": "point"}).to_json())
    assert export.main([str(classical)]) == 2
    assert "classical actor" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "run" / "export")  # nothing written by a refused export


def test_a_run_saved_with_the_final_rz_angles_exports_from_its_policy_file(tmp_path):
    """A quantum run from before the final RZ angles were dropped: its checkpoint no longer fits
    the actor, so the latest policy comes from its policy.msgpack (upgraded), saying so."""
    from qdrl_jax.checkpoint import Checkpointer
    from qdrl_jax.networks import full_theta

    run_dir = tmp_path / "run"
    sac, state = quantum_run(run_dir)
    (run_dir / "policy_best.msgpack").unlink()
    circuit = state.actor_params["params"]["circuit"]
    old = {"params": {**state.actor_params["params"], "circuit": {
        "theta": np.asarray(full_theta(circuit["theta"], circuit["theta_final"])), "lam": np.asarray(circuit["lam"])}}}
    save_policy(str(run_dir), {"actor_params": old, "obs_stats": state.obs_stats}, 100, 2)
    ckpt = Checkpointer(str(run_dir / "checkpoints"))
    ckpt.save(2, {"sac": state.replace(actor_params=old), "env_steps": np.int32(100)})
    ckpt.close()
    said = []
    qasm_path, json_path = export.export_run(str(run_dir), obs=OBS, policy="latest", log=said.append)
    assert any("holds an actor of another layout" in line and "policy.msgpack" in line for line in said), said
    want = np.asarray(sac.deterministic_policy(state, np.asarray([OBS], np.float32))[0])
    np.testing.assert_allclose(json.loads(open(json_path).read())["action"], want, atol=1e-5)
    angles = [ln.split("(")[1].split(")")[0] for ln in open(qasm_path).read().splitlines() if ln.startswith("r")]
    assert angles and all("." in a and "e" not in a for a in angles)  # OpenQASM 2's reals: a decimal point


def test_out_replaces_its_own_files_only(tmp_path, refusal, capsys):
    """--out may rewrite an earlier export's .qasm and .json, never a file it did not write, and a
    refused --out makes no directory."""
    quantum_run(tmp_path / "run")
    run, stem = str(tmp_path / "run"), tmp_path / "out" / "c"
    assert export.main([run, "--out", str(stem) + ".qasm"]) == 0
    first = (tmp_path / "out" / "c.json").read_text()
    assert export.main([run, "--out", str(stem), "--obs", "1,2,3,4"]) == 0  # its own: replaced
    assert (tmp_path / "out" / "c.json").read_text() != first
    capsys.readouterr()
    (tmp_path / "out" / "mine.json").write_text('{"my": "notes"}')
    assert "mine.json exists and this tool did not write it" in refusal(
        lambda: export.main([run, "--out", str(tmp_path / "out" / "mine.qasm")]))
    assert (tmp_path / "out" / "mine.json").read_text() == '{"my": "notes"}'
    assert "is a directory; give a path stem in it" in refusal(lambda: export.main([run, "--out", str(tmp_path / "out")]))
    assert "must lie in [0, 2^32)" in refusal(lambda: export.main([run, "--seed", str(2**32)]))
    (tmp_path / "run" / "policy_best.msgpack").unlink()
    assert "no policy.msgpack" in refusal(lambda: export.main([run, "--out", str(tmp_path / "new" / "c")]))
    assert not (tmp_path / "new").exists()
