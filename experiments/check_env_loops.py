"""Whether a whole tiny run under --env-loops device equals the scans' run, leaf by leaf.

  python experiments/check_env_loops.py [--env walker2d] [--env-options '{"solver_loop": "fixed", "cholesky": "inline"}']

Trains a tiny config (4 envs, 32 steps, a 2-episode evaluation of 20 steps) once with each env
loop and prints every leaf of (final state, chunk outputs, evaluation) that differs, with its
largest absolute difference. tests/test_graphs.py checks the point env bit for bit; walker2d's
compile (about 2 minutes per run on a 2-core CPU) is too slow for CI, hence this script.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp

from qdrl_jax.config import Config
from qdrl_jax.train import make_train, with_env_defaults

TINY = dict(num_envs=4, batch_size=16, updates_per_step=1, learning_starts=16, buffer_size=512,
            steps_per_chunk=4, total_steps=32, hidden=(32, 32), eval_episodes=2, episode_length=20)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="walker2d", choices=["walker2d", "humanoid", "point"])
    parser.add_argument("--env-options", default='{"solver_loop": "fixed", "cholesky": "inline"}',
                        help="Config step options as JSON")
    args = parser.parse_args(argv)
    runs = {}
    for loops in ("scan", "device"):
        t0 = time.perf_counter()
        config = with_env_defaults(Config(), {**TINY, **json.loads(args.env_options), "env": args.env,
                                              "env_loops": loops})
        out = jax.jit(make_train(config).train)(jax.random.PRNGKey(0))
        runs[loops] = jax.tree_util.tree_flatten_with_path(out)[0]
        print(f"{loops}: {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    differing = 0
    for (path, a), (_, b) in zip(runs["scan"], runs["device"]):
        if not (a.shape == b.shape and jnp.array_equal(a, b, equal_nan=True)):
            differing += 1
            gap = jnp.abs(a.astype(jnp.float32) - b.astype(jnp.float32))  # bool leaves too (params_finite)
            print(f"{jax.tree_util.keystr(path)}  max |diff| {float(jnp.max(gap)):.3g}"
                  f"  scan {a.ravel()[:4]}  device {b.ravel()[:4]}")
    print(f"{differing} of {len(runs['scan'])} leaves differ ([0] final state, [1] chunk outputs, [2] evaluation)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
