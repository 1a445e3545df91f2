"""benchmarks/bench_eval_inside.py: its evaluation slots evaluate a frozen snapshot of the policy
exactly as the CLI's evaluation does, while training goes on beside them."""

from __future__ import annotations

import os
import sys

import jax
import numpy as np

from qdrl_jax.config import Config
from qdrl_jax.train import make_train, with_env_defaults

sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks"))
import bench_eval_inside  # noqa: E402  (benchmarks/)


def test_slots_evaluate_their_snapshot_as_evaluate_policy_does_while_training_goes_on():
    config = with_env_defaults(Config(), {"env": "point", "num_envs": 4, "batch_size": 16, "learning_starts": 64,
                                          "buffer_size": 1000, "updates_per_step": 2, "eval_episodes": 3,
                                          "episode_length": 20})
    trainer = make_train(config)
    state = jax.jit(trainer.init)(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    start, _ = bench_eval_inside.evaluation_slots(trainer, 2)
    run = jax.jit(bench_eval_inside.steps_with_slots(trainer, 2, config.episode_length))
    trained, ev = run(state, jax.jit(start)(state.sac, key))
    before, after = (jax.tree_util.tree_leaves(s.sac.actor_params) for s in (state, trained))
    assert not all(np.array_equal(a, b) for a, b in zip(before, after))  # the policy trained on
    for i in range(2):
        alone = jax.jit(trainer.evaluate_policy)(state.sac, jax.random.fold_in(key, i))["return"]
        np.testing.assert_allclose(ev["return"][3 * i:3 * (i + 1)], alone, rtol=1e-5, atol=1e-5)
    assert len(set(np.round(np.asarray(ev["return"]), 3))) > 1  # the episodes differ: a real comparison
