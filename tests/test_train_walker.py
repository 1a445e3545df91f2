"""A short walker2d run writes every file a run directory promises, through a physics NaN."""

from __future__ import annotations

import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from qdrl_jax import train
from qdrl_jax.checkpoint import Checkpointer, load_policy
from qdrl_jax.cli import run
from qdrl_jax.config import Config
from qdrl_jax.runlog import read_jsonl
from qdrl_jax.train import make_train, with_env_defaults

import experiment_scripts

POISON_AT_STEP = 6  # of each env's first episode: after the 4-step random prefill, inside chunk 2


class PhysicsPoisonedOnce:
    """The training env, with each env's velocities turned to NaN once, mid-training."""

    def __init__(self, env):
        self._env = env

    def __getattr__(self, name):
        return getattr(self._env, name)

    def step(self, state, action):
        ps = state.pipeline_state
        hit = (state.step_count == POISON_AT_STEP) & (state.metrics.nonfinite_resets == 0)
        qvel = jnp.where(hit, ps.qvel.at[0].set(jnp.nan), ps.qvel)
        return self._env.step(state.replace(pipeline_state=ps.replace(qvel=qvel, qd=qvel)), action)

TINY_WALKER = dict(
    env="walker2d", num_envs=4, batch_size=16, updates_per_step=1, learning_starts=16,
    buffer_size=512, steps_per_chunk=4, total_steps=48, hidden=(32, 32), eval_episodes=2,
    episode_length=20, checkpoint_every=1,
)


def test_walker_run_writes_its_files(tmp_path, monkeypatch):
    """The quantum actor on walker2d's default step (the fixed Newton loop, the inline
    factorisations; the MLP actor's runs are the point task's), each env's physics poisoned once:
    the NaN never reaches the learner, and the run evaluates in Gymnasium's Walker2d-v4."""
    config = with_env_defaults(Config(), {**TINY_WALKER, "quantum": True, "out": str(tmp_path / "run")})
    built = []
    real_make_env = train.make_env

    def make_env(cfg):
        env = real_make_env(cfg)
        built.append(env)
        return PhysicsPoisonedOnce(env) if len(built) == 1 else env  # training env only

    monkeypatch.setattr(train, "make_env", make_env)
    summary = run(config, log=lambda *_: None)
    run_dir = tmp_path / "run"
    saved = json.loads((run_dir / "config.json").read_text())
    assert saved["quantum"] is True and saved["env"] == "walker2d" and saved["mjx_step"] is False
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
    # The run's checkpoint, evaluated in Gymnasium's Walker2d-v4 (CPU MuJoCo) beside MJX.
    eval_gymnasium = experiment_scripts.load("eval_gymnasium")
    result = eval_gymnasium.evaluate_run(str(run_dir), episodes=2, mjx_episodes=2, seed=0)
    assert json.loads((run_dir / "gymnasium_eval.json").read_text()) == result
    assert result["chunk"] == trainer.num_chunks and result["policy"] == "best"  # one evaluation, at the end
    assert result["logged_eval_return"] == pytest.approx(summary["eval_return"], rel=1e-6)
    for episode in result["gymnasium_episodes"]:
        assert 1 <= episode["length"] <= config.episode_length and np.isfinite(episode["return"])
        assert episode["terminated"] or episode["length"] == config.episode_length
    assert len(result["mjx_returns"]) == 2 and all(1 <= n <= config.episode_length for n in result["mjx_lengths"])
    # The same run copied without its checkpoints evaluates the same, from policy.msgpack alone.
    bare = tmp_path / "bare"
    bare.mkdir()
    for name in ("config.json", "metrics.jsonl", "policy.msgpack"):
        shutil.copy(run_dir / name, bare / name)
    again = eval_gymnasium.evaluate_run(str(bare), episodes=2, mjx_episodes=0, seed=0,  # 0: no second MJX compile
                                        which="latest")
    for key in ("gymnasium_episodes", "chunk", "env_steps", "logged_eval_return"):
        assert again[key] == result[key]
    # theta [L, n, 3], the final RX RY [n, 2] and lam [L, n] at n=17 (one qubit per walker2d
    # observation), L=2: the final RZ angles, which cannot change the output, are not there.
    assert counts["actor"]["circuit"] == 2 * 17 * 3 + 17 * 2 + 2 * 17
    assert counts["actor"]["head"] == 17 * 12 + 12
    ckpt = Checkpointer(str(run_dir / "checkpoints"))
    assert max(ckpt.all_steps()) == trainer.num_chunks
    for key in ("critic_loss", "actor_loss", "alpha"):
        assert all(np.isfinite(r[key]) for r in rows)
    assert rows[-1]["nonfinite_resets"] == config.num_envs  # each env poisoned once, each reset
    state = ckpt.restore(ckpt.latest_step(), jax.eval_shape(trainer.init, jax.random.PRNGKey(config.seed)))
    # policy.msgpack, the kB-sized export beside the logs, holds exactly the checkpoint's policy.
    policy, info = load_policy(str(run_dir), jax.tree_util.tree_map(np.zeros_like, state.sac))
    assert (info["env_steps"], info["chunk"]) == (int(state.env_steps), trainer.num_chunks)
    assert info["eval_return"] == pytest.approx(summary["eval_return"], rel=1e-6)
    for got, want in zip(jax.tree_util.tree_leaves((policy.actor_params, policy.obs_stats)),
                         jax.tree_util.tree_leaves((state.sac.actor_params, state.sac.obs_stats))):
        np.testing.assert_array_equal(got, want)
    data = jax.tree_util.tree_map(np.asarray, state.buffer.data)
    for leaf in jax.tree_util.tree_leaves(data):
        assert np.all(np.isfinite(leaf))
    written = data.valid[: int(state.buffer.size)]
    assert int(np.sum(written == 0)) == config.num_envs  # the quarantined transitions, weight 0
    for leaf in jax.tree_util.tree_leaves((state.sac.actor_params, state.sac.critic_params)):
        assert np.all(np.isfinite(np.asarray(leaf)))
