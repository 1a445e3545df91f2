"""Evaluate a trained walker2d policy in Gymnasium's Walker2d-v4 (CPU MuJoCo), beside its MJX return.

  python experiments/eval_gymnasium.py RUN_DIR [--episodes 10]       # a train run or a sweep member
  python experiments/eval_gymnasium.py SWEEP_DIR                     # every member of a sweep

Loads the run's best-evaluated policy (policy_best.msgpack), or with --policy latest its latest
checkpoint (or, without one, its policy.msgpack), and runs its deterministic policy (tanh of the
actor's mean, with the run's observation normalisation) for K episodes in Walker2d-v4, whose
observation is ours (qpos[1:], clip(qvel, -10, 10)), and in our MJX env on separate eval envs.
The physics differ (brax's walker XML with Euler vs Gymnasium's RK4 model with all geoms
colliding), so this measures how far the MJX-trained policy transfers. A run trained with
--shots acts on exact expectations in Gymnasium and on sampled ones in MJX. Writes
gymnasium_eval.json into the run directory, which experiments/report.py picks up.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from qdrl_jax.checkpoint import missing_policy  # noqa: E402
from qdrl_jax.config import Config  # noqa: E402
from qdrl_jax.flags import Parser, UsageError, add_policy_flag, count, positive_int, refuse, seed  # noqa: E402
from qdrl_jax.runlog import read_jsonl  # noqa: E402
from qdrl_jax.train import make_train  # noqa: E402
from qdrl_jax.trained import load_config, load_run  # noqa: E402


def check_run(run_dir: str, which: str = "best") -> Config:
    """The Config of a walker2d run with a policy to evaluate and a readable log, or UsageError;
    before anything is restored or printed, so that a sweep's bad member is refused before the
    first member's evaluation."""
    config = load_config(run_dir)
    if config.env != "walker2d":
        raise UsageError(f"{run_dir}: env {config.env!r}; Gymnasium evaluation is for walker2d runs only")
    if (missing := missing_policy(run_dir, which)) is not None:
        raise UsageError(f"{missing}: nothing to evaluate")
    logged_evals(run_dir)
    return config


def logged_evals(run_dir: str) -> dict[int, float]:
    """The run's logged evaluation returns by chunk; none where it has no metrics.jsonl (a run
    copied without it)."""
    try:
        rows = read_jsonl(os.path.join(run_dir, "metrics.jsonl"))
    except ValueError as err:  # a damaged line
        raise UsageError(err) from None
    return {row["chunk"]: row["eval_return"] for row in rows if row.get("eval_return") is not None}


def restore(run_dir: str, which: str = "best"):
    """The run's `which` policy (trained.load_run's TrainedRun), for a walker2d run."""
    config = check_run(run_dir, which)
    try:
        return load_run(run_dir, config, which, log=print)
    except FileNotFoundError as err:
        raise UsageError(f"{err}: nothing to evaluate") from None


def gymnasium_returns(run, episodes: int, seed: int) -> list[dict]:
    import gymnasium as gym

    policy = jax.jit(lambda obs: run.sac.deterministic_policy(run.state, obs[None])[0])
    env = gym.make("Walker2d-v4", max_episode_steps=run.config.episode_length)
    out = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        total, length, done = 0.0, 0, False
        x0 = float(env.unwrapped.data.qpos[0])
        while not done:
            action = np.asarray(policy(np.asarray(obs, np.float32)), np.float64)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            length += 1
            done = terminated or truncated
        speed = (float(env.unwrapped.data.qpos[0]) - x0) / (length * env.unwrapped.dt)
        out.append({"return": total, "length": length, "terminated": bool(terminated), "forward_velocity": speed})
    env.close()
    return out


def mjx_returns(run, episodes: int, seed: int) -> dict:
    # eval_episodes only sizes the evaluation, not the state, so the restored state fits this trainer.
    evaluator = make_train(dataclasses.replace(run.config, eval_episodes=episodes))
    evaluate = jax.jit(evaluator.evaluate_policy, compiler_options=evaluator.evaluation_options)
    return jax.device_get(evaluate(run.state, jax.random.PRNGKey(seed)))


def evaluate_run(run_dir: str, episodes: int, mjx_episodes: int, seed: int, which: str = "best") -> dict:
    run = restore(run_dir, which)
    step, env_steps = run.info["chunk"], run.info["env_steps"]
    logged = logged_evals(run_dir).get(step)  # the policy's own evaluation
    gym_eps = gymnasium_returns(run, episodes, seed)
    rets = np.array([e["return"] for e in gym_eps])
    result = {
        "run_dir": run_dir, "policy": run.info["policy"], "chunk": step, "env_steps": env_steps, "episodes": episodes,
        "gymnasium_return_mean": float(rets.mean()), "gymnasium_return_std": float(rets.std()),
        "gymnasium_episodes": gym_eps, "logged_eval_return": logged,
    }
    if mjx_episodes:
        mjx = mjx_returns(run, mjx_episodes, seed)
        result.update(mjx_episodes=mjx_episodes, mjx_return_mean=float(mjx["return"].mean()),
                      mjx_return_std=float(mjx["return"].std()), mjx_returns=[float(r) for r in mjx["return"]],
                      mjx_lengths=[int(n) for n in mjx["length"]])
    with open(os.path.join(run_dir, "gymnasium_eval.json"), "w") as f:
        json.dump(result, f, indent=2)
    return result


def main(argv=None) -> int:
    parser = Parser(description=__doc__.split("\n\n")[0])
    parser.add_argument("path", help="run directory, sweep member directory, or sweep directory (all members)")
    parser.add_argument("--episodes", type=positive_int, default=10, help="Gymnasium episodes (default: 10)")
    parser.add_argument("--mjx-episodes", type=count, default=None,
                        help="fresh MJX evaluation episodes (default: --episodes; 0 to skip and use the logged one)")
    parser.add_argument("--seed", type=seed, default=0, help="Gymnasium reset seeds are seed, seed+1, ...")
    add_policy_flag(parser)
    args = parser.parse_args(argv)
    members = os.path.join(args.path, "members")
    run_dirs = [os.path.join(members, d) for d in sorted(os.listdir(members))] if os.path.isdir(members) else [args.path]
    mjx_episodes = args.episodes if args.mjx_episodes is None else args.mjx_episodes
    try:
        if not run_dirs:
            raise UsageError(f"{members} holds no member: nothing to evaluate")
        for run_dir in run_dirs:
            check_run(run_dir, args.policy)
        print(f"{'run':<48} {'Gymnasium return':>18} {'MJX return':>12} {'logged MJX eval':>16}")
        for run_dir in run_dirs:
            r = evaluate_run(run_dir, args.episodes, mjx_episodes, args.seed, args.policy)
            mjx = f"{r['mjx_return_mean']:.1f}" if "mjx_return_mean" in r else "n/a"
            logged = "n/a" if r["logged_eval_return"] is None else f"{r['logged_eval_return']:.1f}"
            name = run_dir if len(run_dir) <= 48 else "..." + run_dir[-45:]
            print(f"{name:<48} {r['gymnasium_return_mean']:>9.1f} ± {r['gymnasium_return_std']:<6.1f} "
                  f"{mjx:>12} {logged:>16}", flush=True)
    except UsageError as err:
        return refuse(parser.prog, err)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
