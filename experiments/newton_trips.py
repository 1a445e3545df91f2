"""How many trips MJX's Newton while loop makes per walker2d substep when vmapped over N envs.

  python experiments/newton_trips.py [--num-envs 128] [--steps 200] [--options '{"ls_iterations": 3}']

Under vmap a while loop runs until every env's condition is false, so its trip count is the
largest per-env iteration count. That count decides whether solver_loop="fixed" (always
solver_iterations trips; qdrl_jax/solver_loop.py) does work the while loop would skip. Random
actions from fresh resets, as bench_envs.py steps them; prints the trip-count histogram.
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np

from qdrl_jax import envs
from qdrl_jax.solver_loop import solver_while_loop


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--num-envs", type=int, default=128)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--options", default="{}", help="envs.make options for walker2d, as JSON")
    args = parser.parse_args(argv)
    env = envs.make("walker2d", **json.loads(args.options))
    n = args.num_envs
    counts = []

    def recorded_while_loop(cond, body, init):  # the solve's per-env iteration counts, sent to the host
        out = jax.lax.while_loop(cond, body, init)
        jax.debug.callback(lambda k: counts.append(np.asarray(k)), out.solver_niter, ordered=True)
        return out

    def rollout(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (n, env.action_size), minval=-1.0, maxval=1.0)
            return jax.vmap(env.step)(s, a), None
        return jax.lax.scan(body, state, jax.random.split(key, args.steps))[0]

    state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(3), n))
    with solver_while_loop(recorded_while_loop):
        jax.block_until_ready(jax.jit(rollout)(state, jax.random.PRNGKey(4)))
    per_env = np.asarray(counts).reshape(-1, n)  # vmap calls it once per env; ordered keeps the order
    trips = per_env.max(axis=1)
    hist = np.bincount(trips, minlength=env.solver["solver_iterations"] + 1)
    print(f"walker2d {env.solver}, {n} envs x {args.steps} steps: {len(trips)} solves")
    print("trips of the vmapped loop (max over envs):", {i: int(c) for i, c in enumerate(hist) if c})
    print(f"mean iterations per env: {per_env.mean():.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
