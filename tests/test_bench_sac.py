"""experiments/bench_sac.py's env options reach our trainer's envs and nothing built outside the block."""

from __future__ import annotations

import os
import sys

import pytest

from qdrl_jax import envs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "experiments"))
import bench_sac  # noqa: E402  (experiments/)


def test_env_options_apply_inside_the_block_only():
    real_make = envs.make
    default = envs.make("walker2d").solver_loop
    other = {"while": "fixed", "fixed": "while"}[default]
    with bench_sac.env_options_for_ours({"solver_loop": other}):
        inside = envs.make("walker2d", episode_length=7)
    assert (inside.solver_loop, inside.episode_length) == (other, 7)
    assert envs.make is real_make and envs.make("walker2d").solver_loop == default
    with pytest.raises(RuntimeError, match="boom"):
        with bench_sac.env_options_for_ours({"solver_loop": other}):
            raise RuntimeError("boom")
    assert envs.make is real_make
