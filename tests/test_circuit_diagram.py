"""Circuit drawing and PennyLane export: every gate drawn, and PennyLane agrees with our simulator."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from qdrl_jax import circuit_diagram as cd
from qdrl_jax.checkpoint import Checkpointer
from qdrl_jax.config import Config


def random_params(n, L, seed=0):
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0, 2 * np.pi, (L + 1, n, 3)).astype(np.float32)
    return theta, rng.normal(size=(L, n)).astype(np.float32)


# (4, 2) runs the state vector, (6, 1) the light cone (2L+1 < n), (3, 2, cnot) the CNOT ring.
@pytest.mark.parametrize("n,L,entangler", [(4, 2, "cz"), (6, 1, "cz"), (3, 2, "cnot"), (2, 1, "cz")])
def test_qnode_matches_simulator(n, L, entangler):
    from qdrl_jax import quantum

    theta, lam = random_params(n, L)
    x = np.random.default_rng(1).uniform(-1, 1, (5, n)).astype(np.float32)
    ours = np.asarray(quantum.expvals(x, theta, lam, entangler=entangler))
    qnode = cd.to_qnode(theta, lam, entangler)
    np.testing.assert_allclose(np.stack(qnode(x), -1), ours, atol=1e-5)
    np.testing.assert_allclose(np.stack(qnode(x[0]), -1), ours[0], atol=1e-5)  # unbatched input


def test_drawing_lists_every_gate(tmp_path):
    n, L = 3, 2
    rows = cd.draw(n, L).splitlines()
    qubit_rows = [r for r in rows if r.lstrip().startswith("q")]
    assert len(qubit_rows) == n
    for row in qubit_rows:  # L+1 variational layers, the last without RZ; L encodings; 2 ring CZs per layer
        assert row.count("RY") == L + 1 and row.count("RZ") == L
        assert row.count("RX(x)") == L and row.count("RX") == 2 * L + 1
        assert row.count("*") == 2 * L and row.endswith("<Z>")
    assert all(f"ring {l}" in rows[0] and f"enc {l}" in rows[0] for l in range(L))
    assert len(cd.gates(n, L)) == L * n * 3 + n * 2 + L * (n + n)
    assert len(cd.gates(2, 1)) == 2 * 3 + 2 * 2 + 1 + 2  # n=2: a single CZ
    cnot = [r for r in cd.draw(n, L, "cnot").splitlines() if r.lstrip().startswith("q")]
    assert sum(r.count("@") for r in cnot) == sum(r.count("-X-") for r in cnot) == n * L

    theta, lam = random_params(n, L)
    path = cd.write_circuit_diagram(str(tmp_path), n, L, params={"params": {"circuit": {"theta": theta, "lam": lam}}})
    text = Path(path).read_text()
    assert "theta [2, 3, 3] + final [3, 2] = 24, lam [2, 3] = 6, total 30" in text
    assert f"{theta[1, 1, 2]:+.3f}" in text and f"{theta[2, 1, 1]:+.3f}" in text and f"{lam[1, 2]:+.3f}" in text


@pytest.mark.parametrize("layout", ["today", "with-final-rz", "averaged"])
def test_cli_reads_trained_circuit_from_checkpoint(tmp_path, capsys, layout):
    # The actor-params path of a real run's checkpoint; other TrainState fields are not read.
    # Runs save theta [L, n, 3] and theta_final [n, 2]; older ones theta [L+1, n, 3]. Under
    # --actor-ema the evaluated circuit is the averaged actor's.
    theta, lam = random_params(5, 2)
    circuit = {"theta": theta, "lam": lam} if layout == "with-final-rz" else \
        {"theta": theta[:2], "theta_final": np.ascontiguousarray(theta[2, :, :2]), "lam": lam}
    (tmp_path / "config.json").write_text(Config(quantum=True, n_layers=2).to_json())
    head = {"kernel": np.zeros((5, 4), np.float32)}
    sac = {"actor_params": {"params": {"circuit": circuit, "head": head}}}
    if layout == "averaged":
        latest = {k: np.zeros_like(v) for k, v in circuit.items()}
        sac = {"actor_params": {"params": {"circuit": latest, "head": head}},
               "ema_actor_params": {"params": {"circuit": circuit, "head": head}}}
    ckpt = Checkpointer(str(tmp_path / "checkpoints"))
    ckpt.save(3, {"sac": sac})
    ckpt.close()
    assert cd.main(["--run", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "5 qubit(s), 2 re-uploading layer(s)" in out and f"{theta[0, 4, 1]:+.3f}" in out
    assert f"{theta[2, 3, 1]:+.3f}" in out  # the final RY


@pytest.mark.parametrize("flags, message", [
    (["--n-qubits", "-3"], "--n-qubits: must be a positive integer"),
    (["--n-layers", "0"], "--n-layers: must be a positive integer"),
    (["--run", "anywhere", "--n-qubits", "7", "--readout", "zz"], "--run draws the run's own circuit; drop "
                                                                  "--n-qubits, --readout"),
    (["--policy", "latest"], "--policy picks a run's policy: give --run too"),
])
def test_a_circuit_that_cannot_be_drawn_is_refused(flags, message, refusal):
    assert message in refusal(lambda: cd.main(flags))


def test_cli_reads_the_policy_files_of_a_run_without_checkpoints(tmp_path, capsys):
    """A run copied without checkpoints/ (every committed study member): its best policy by default,
    policy.msgpack with --policy latest, as qdrl-export reads them; before any, no angles, said so."""
    from qdrl_jax.checkpoint import save_policy

    (tmp_path / "config.json").write_text(Config(quantum=True, n_layers=2).to_json())
    assert cd.main(["--run", str(tmp_path)]) == 0
    captured = capsys.readouterr()
    assert "Values" not in captured.out and "has no policy yet" in captured.err
    policies = {}
    for which, chunk, seed in (("latest", 7, 1), ("best", 5, 2)):
        theta, lam = random_params(5, 2, seed)
        circuit = {"theta": theta[:2], "theta_final": np.ascontiguousarray(theta[2, :, :2]), "lam": lam}
        policy = {"actor_params": {"params": {"circuit": circuit, "head": {"kernel": np.zeros((5, 4), np.float32)}}},
                  "obs_stats": {}}
        save_policy(str(tmp_path), policy, env_steps=chunk * 1000, chunk=chunk, which=which)
        policies[which] = theta
    for flags, which, chunk in (([], "best", 5), (["--policy", "latest"], "latest", 7)):
        assert cd.main(["--run", str(tmp_path), *flags]) == 0
        out = capsys.readouterr().out
        assert f"the run's {which} policy, chunk {chunk}" in out
        assert f"{policies[which][1, 3, 2]:+.3f}" in out and f"{policies[which][2, 4, 1]:+.3f}" in out
