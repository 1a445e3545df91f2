"""Short walker2d runs of each actor kind write every file a run directory promises."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from qdrl_jax.checkpoint import Checkpointer
from qdrl_jax.cli import run
from qdrl_jax.config import Config
from qdrl_jax.runlog import read_jsonl
from qdrl_jax.train import make_train, with_env_defaults

TINY_WALKER = dict(
    env="walker2d", num_envs=4, batch_size=16, updates_per_step=1, learning_starts=16,
    buffer_size=512, steps_per_chunk=4, total_steps=48, hidden=(32, 32), eval_episodes=2,
    episode_length=20, checkpoint_every=1,
)


@pytest.mark.parametrize("quantum", [False, True], ids=["classical", "quantum"])
def test_walker_run_writes_its_files(tmp_path, quantum):
    config = with_env_defaults(Config(), {**TINY_WALKER, "quantum": quantum, "out": str(tmp_path / "run")})
    summary = run(config, log=lambda *_: None)
    run_dir = tmp_path / "run"
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["quantum"] is quantum and saved["env"] == "walker2d"
    rows = read_jsonl(str(run_dir / "metrics.jsonl"))
    trainer = make_train(config)
    assert [r["chunk"] for r in rows] == list(range(1, trainer.num_chunks + 1))
    required = {"env_steps", "episodes", "avg_return", "max_return", "sps", "wall_s", "forward_velocity",
                "critic_loss", "actor_loss", "alpha"}
    assert required <= set(rows[0])
    assert rows[-1]["env_steps"] == summary["env_steps"] >= config.total_steps
    assert np.isfinite(summary["eval_return"])
    assert (run_dir / "episodes.csv").read_text().startswith("episode,env_steps,return")
    assert any(name.startswith("events.out.tfevents") for name in os.listdir(run_dir / "tb"))
    counts = json.loads((run_dir / "params.json").read_text())
    if quantum:
        # theta [L+1, n, 3] and lam [L, n] at n=17 (one qubit per walker2d observation), L=2.
        assert counts["actor"]["circuit"] == 3 * 17 * 3 + 2 * 17
        assert counts["actor"]["head"] == 17 * 12 + 12
    steps = Checkpointer(str(run_dir / "checkpoints")).all_steps()
    assert max(steps) == trainer.num_chunks
