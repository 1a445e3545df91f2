"""Sweeps sharded over several devices give each member's single-device result (issue 7).

Forced host devices must be configured before jax starts, so each check runs in a subprocess.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SWEEP = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    from qdrl_jax.config import Config
    from qdrl_jax.sweep_cli import run_sweep
    from qdrl_jax.train import with_env_defaults
    assert jax.device_count() == 4
    out = {}
    for name, devices in (("four", jax.devices()), ("one", jax.devices()[:1])):
        config = with_env_defaults(Config(), {"env": "point", "total_steps": 992, "steps_per_chunk": 10,
                                              "out": sys.argv[1] + "/" + name})
        summary = run_sweep(config, {"actor_lr": [1e-3, 3e-3]}, seeds=[0, 1], checkpoints=False,
                            log=lambda *_: None, progress=lambda *_: None, devices=devices)
        meta = json.load(open(sys.argv[1] + "/" + name + "/sweep.json"))
        out[name] = {"devices": meta["num_devices"],
                     "eval": [m["final_eval_return"] for m in summary["members"]]}
    print(json.dumps(out))
""")


def _python(code: str, *args, devices: int = 4):
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}", "PYTHONPATH": ROOT}
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env, timeout=600)


def test_sweep_sharded_over_four_devices_matches_one_device(tmp_path):
    proc = _python(SWEEP, str(tmp_path))
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    assert result["four"]["devices"] == 4 and result["one"]["devices"] == 1
    four, one = result["four"]["eval"], result["one"]["eval"]
    assert len(four) == len(one) == 4
    # The partitioned program runs one member per device; XLA:CPU builds that slice's matmuls
    # and fused updates differently from the 4-member batch, and 120 SAC updates amplify the
    # float32 rounding differences (measured up to 8e-4 relative). Members differ from each
    # other far more than that, so a swapped or mixed-up member cannot pass.
    tol = 2e-3
    for a, b in zip(four, one):
        assert abs(a - b) <= tol * abs(b), (four, one)
    gaps = [abs(x - y) / abs(y) for i, x in enumerate(one) for j, y in enumerate(one) if i != j]
    assert min(gaps) > 10 * tol, one


def test_sharded_sweeps_keep_pallas_kernels_out_of_auto(monkeypatch):
    # XLA cannot partition a Pallas kernel, so "auto" must not pick one for members spread over
    # devices; here the CPU's closed form stands in for the GPU's fused kernel
    from qdrl_jax import quantum
    from qdrl_jax.config import Config
    from qdrl_jax.sweep import shardable_circuits

    monkeypatch.setitem(quantum.AUTO_CLOSED_FORM, "cpu", "heisenberg_fused")
    config, two, lines = Config(env="walker2d", quantum=True), [object(), object()], []
    assert shardable_circuits(config, 4, two, lines.append).circuit_method == "lightcone"
    assert "lightcone instead of heisenberg_fused" in lines[-1]
    assert shardable_circuits(config, 4, two[:1], lines.append) == config  # one device: the kernel stays
    assert shardable_circuits(config, 3, two, lines.append) == config  # 3 members use one of the two
    explicit = Config(env="walker2d", quantum=True, circuit_method="heisenberg_fused")
    assert shardable_circuits(explicit, 4, two, lines.append) == explicit
    assert lines[-1].startswith("warning: --circuit-method heisenberg_fused")
    monkeypatch.setitem(quantum.AUTO_CLOSED_FORM, "cpu", "heisenberg")
    assert shardable_circuits(config, 4, two, lines.append) == config  # plain XLA partitions
