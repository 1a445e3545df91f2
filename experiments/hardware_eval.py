"""A trained quantum policy under hardware conditions: finite shots and depolarizing gate noise.

  python experiments/hardware_eval.py RUN_DIR                     # shots {exact, 1e4, 1e3, 1e2} x p {0, 1e-3, 1e-2}
  python experiments/hardware_eval.py RUN_DIR --shots 0,1000 --depolarizing 0,0.01 --episodes 32

Runs the run's deterministic evaluation (tanh of the actor's mean, on separate eval envs) with the
actor's readout taken as N-shot estimates (shots 0: exact expectations) and every gate of its
circuit followed by a depolarizing channel of probability p (`--shots` and `--depolarizing` of
qdrl-train, applied to a policy trained without them or with them). Each grid point is its own
compiled evaluation, compiled side by side. Writes hardware_eval.json and hardware_eval.png (a
heat map of the mean return) into the run directory, or --out, and prints the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import jax
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from qdrl_jax import compile_cache  # noqa: E402
from qdrl_jax.config import Config  # noqa: E402
from qdrl_jax.flags import Parser, UsageError, add_policy_flag, positive_int, refuse, seed, writable_parent  # noqa: E402
from qdrl_jax.runlog import json_safe  # noqa: E402
from qdrl_jax.train import make_train  # noqa: E402
from qdrl_jax.trained import load_config, load_run  # noqa: E402
from qdrl_jax.validate import ConfigError, validate  # noqa: E402


def _numbers(text: str, kind):
    """A non-empty comma list of numbers of `kind` (int: whole numbers only)."""
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
        if kind is int and any(v != int(v) for v in values):
            raise ValueError
        values = [kind(v) for v in values]
    except (ValueError, OverflowError):
        raise argparse.ArgumentTypeError(f"a comma list of {'whole numbers' if kind is int else 'numbers'}, "
                                         f"got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("an empty list")
    return values


def grid_configs(config: Config, shots: list[int], ps: list[float], episodes: int) -> dict:
    """(shots, p) -> the run's config with that readout and gate noise, checked as qdrl-train would.
    A circuit method picked by hand goes back to "auto", which picks the noisy light cone where
    p > 0 (the closed forms and the state vector are noiseless)."""
    out = {}
    for n in shots:
        for p in ps:
            cfg = dataclasses.replace(config, shots=n, depolarizing=p, eval_episodes=episodes,
                                      circuit_method="auto" if p else config.circuit_method)
            validate(cfg)
            out[(n, p)] = cfg
    return out


def evaluate_grid(run_dir: str, shots: list[int], ps: list[float], episodes: int, seed: int, which: str,
                  out: str | None = None) -> dict:
    """The grid's evaluations of the run's `which` policy. `out`, the directory its files will go
    to, is checked with the run and the grid: before the grid's compiles, not after them."""
    config = load_config(run_dir)
    if not config.quantum:
        raise ConfigError(f"{run_dir} trained a classical actor: hardware conditions act on a quantum one")
    configs = grid_configs(config, shots, ps, episodes)
    if out and (problem := writable_parent(os.path.join(out, "hardware_eval.json"))) is not None:
        raise UsageError(f"--out {out}: {problem}")  # checked, not made: the run may still be refused
    run = load_run(run_dir, config, which, log=print)
    sac_state, info = run.state, run.info
    key = jax.random.PRNGKey(seed)
    print(f"compiling {len(configs)} evaluations", flush=True)
    trainers = {point: make_train(cfg) for point, cfg in configs.items()}
    lowered = {point: jax.jit(t.evaluate_policy, compiler_options=t.evaluation_options).lower(sac_state, key)
               for point, t in trainers.items()}
    compiled = compile_cache.compile_all(lowered)
    cells = []
    for (n, p), program in compiled.items():
        # One key for every point. The evaluation draws its shots' key from it first, so the exact
        # row starts from other initial states than the rows with shots, which share theirs.
        result = jax.device_get(program(sac_state, key))
        returns = np.asarray(result["return"], np.float64)
        cells.append({"shots": n, "depolarizing": p, "return_mean": float(returns.mean()),
                      "return_std": float(returns.std()), "returns": returns.tolist(),
                      "lengths": np.asarray(result["length"]).tolist()})
        print(f"shots {'exact' if not n else n:>6}  p {p:<7g} return {returns.mean():9.1f} ± {returns.std():.1f}",
              flush=True)
    return {"run_dir": run_dir, "policy": info["policy"], "env_steps": info.get("env_steps"),
            "episodes": episodes, "seed": seed, "cells": cells}


def grid_of(result: dict) -> tuple[list, list, dict]:
    """The grid's shots (rows) and probabilities (columns) in their order, and its cells by (shots, p)."""
    shots = list(dict.fromkeys(c["shots"] for c in result["cells"]))
    ps = list(dict.fromkeys(c["depolarizing"] for c in result["cells"]))
    return shots, ps, {(c["shots"], c["depolarizing"]): c for c in result["cells"]}


def shots_label(n: int) -> str:
    return "exact" if not n else f"{n:,}"


def table(result: dict) -> str:
    shots, ps, cell = grid_of(result)
    lines = ["| shots | " + " | ".join(f"p = {p:g}" for p in ps) + " |", "| --- |" + " ---: |" * len(ps)]
    for n in shots:
        lines.append(f"| {shots_label(n)} | "
                     + " | ".join(f"{cell[n, p]['return_mean']:,.1f} ± {cell[n, p]['return_std']:,.1f}" for p in ps) + " |")
    return "\n".join(lines)


def heat_map(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shots, ps, cell = grid_of(result)
    grid = np.array([[cell[n, p]["return_mean"] for p in ps] for n in shots])
    fig, ax = plt.subplots(figsize=(1.6 * len(ps) + 2.5, 0.8 * len(shots) + 1.8))
    image = ax.imshow(grid, cmap="viridis", aspect="auto")
    for i in range(len(shots)):
        for j in range(len(ps)):
            ax.text(j, i, f"{grid[i, j]:,.0f}", ha="center", va="center", color="w" if grid[i, j] < grid.mean() else "k")
    ax.set_xticks(range(len(ps)), [f"{p:g}" for p in ps])
    ax.set_yticks(range(len(shots)), [shots_label(n) for n in shots])
    ax.set_xlabel("depolarizing probability per gate")
    ax.set_ylabel("shots per expectation")
    ax.set_title(f"Deterministic eval return, {result['episodes']} episodes")
    fig.colorbar(image, ax=ax, label="return")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    parser = Parser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", help="a quantum run directory or sweep member (config.json, its policy files)")
    parser.add_argument("--shots", type=lambda t: _numbers(t, int), default=[0, 10_000, 1_000, 100],
                        help="comma list of shots per expectation, 0 for exact (default: 0,10000,1000,100)")
    parser.add_argument("--depolarizing", type=lambda t: _numbers(t, float), default=[0.0, 1e-3, 1e-2],
                        help="comma list of depolarizing probabilities per gate (default: 0,0.001,0.01)")
    parser.add_argument("--episodes", type=positive_int, default=16, help="evaluation episodes per grid point (default: 16)")
    parser.add_argument("--seed", type=seed, default=0, help="the episodes' initial states and the shots' key")
    parser.add_argument("--out", default=None, help="where to write hardware_eval.json and .png (default: the run)")
    add_policy_flag(parser)
    args = parser.parse_args(argv)
    out = args.out or args.run_dir
    try:
        result = evaluate_grid(args.run_dir, args.shots, args.depolarizing, args.episodes, args.seed, args.policy, out)
    except (ConfigError, UsageError, FileNotFoundError, ValueError) as err:
        return refuse(parser.prog, err)
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "hardware_eval.json"), "w") as f:
        json.dump(json_safe(result), f, indent=2)
    heat_map(result, os.path.join(out, "hardware_eval.png"))
    print(table(result))
    print(f"wrote {os.path.join(out, 'hardware_eval.json')} and hardware_eval.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
