"""What a run's quantum actor would cost on a quantum processor: circuits, shots and hours.

  python experiments/qpu_cost.py RUN_DIR                  # the run's --shots, 10^4 shots per second
  python experiments/qpu_cost.py RUN_DIR --shots 1000 --shot-rate 2e3

Counted from the run's config.json alone, for a quantum actor beside classical critics:
- acting: one circuit per env step of training (the prefill acts at random, with none);
- the updates' forward: two per batch row (its obs and its next_obs);
- the updates' gradient on a QPU: the parameter-shift rule's 2K circuits per batch row, K the
  angles it shifts (qdrl_jax.quantum.parameter_shift). A run trained with --shots-gradient
  exact (the default) took its gradient from the simulator, which no QPU gives, so the table
  shows the training as it ran and as a QPU would have to run it;
- evaluation: one circuit per step of each evaluation episode, at most (episode_length steps).
Each circuit is measured with N shots (the run's --shots, or --shots for a run trained on exact
expectations); one shot measures every qubit. Hours are shots / rate: a lower bound, without each
circuit's compilation, upload and queue.
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from qdrl_jax.config import ENVS, Config  # noqa: E402
from qdrl_jax.flags import Parser, UsageError, positive_float, positive_int, refuse  # noqa: E402
from qdrl_jax.quantum.parameter_shift import evaluations_per_sample  # noqa: E402
from qdrl_jax.trained import load_config  # noqa: E402


def cost(config: Config, shots: int | None = None) -> dict:
    """Circuit executions per part of the run, the env steps they serve and the shots per circuit."""
    from qdrl_jax.sac import resolve_qubits
    from qdrl_jax.train import evaluation_count, schedule

    prefill, num_chunks = schedule(config)
    acting_steps = num_chunks * config.steps_per_chunk  # vectorised steps after the prefill
    updates = acting_steps * config.updates_per_step
    n = resolve_qubits(config, ENVS[config.env].obs_dim)[0]
    circuits = {
        "acting": acting_steps * config.num_envs,
        "updates: forward": updates * 2 * config.batch_size,
        "updates: parameter-shift gradient": updates * evaluations_per_sample(n, config.n_layers) * config.batch_size,
        "evaluation (at most)": evaluation_count(config, num_chunks) * config.eval_episodes * config.episode_length,
    }
    return {"circuits": circuits, "env_steps": (prefill + acting_steps) * config.num_envs, "updates": updates,
            "qubits": n, "shots": config.shots if shots is None else shots,
            "trained_gradient": config.shots_gradient}


def table(c: dict, rate: float) -> list[str]:
    shots, parts = c["shots"], c["circuits"]
    as_trained = [k for k in parts if c["trained_gradient"] == "parameter-shift" or "gradient" not in k]
    rows = list(parts.items()) + [("total, as trained", sum(parts[k] for k in as_trained)),
                                  ("total on a QPU", sum(parts.values()))]
    lines = [f"{c['qubits']} qubits, {c['env_steps']:,} env steps, {c['updates']:,} updates, {shots:,} shots per circuit, "
             f"{rate:,.0f} shots/s", "",
             "| part | circuits | per env step | shots | hours |", "| --- | ---: | ---: | ---: | ---: |"]
    for name, count in rows:
        lines.append(f"| {name} | {count:,} | {count / c['env_steps']:,.1f} | {count * shots:.3g} | "
                     f"{count * shots / rate / 3600:,.1f} |")
    return lines


def main(argv=None) -> int:
    parser = Parser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run directories (config.json) of quantum runs")
    parser.add_argument("--shots", type=positive_int, default=None, help="shots per circuit (default: the run's --shots)")
    parser.add_argument("--shot-rate", type=positive_float, default=1e4,
                        help="shots per second of the QPU (default: 1e4)")
    args = parser.parse_args(argv)
    costs = {}
    for run in args.runs:  # all checked before any table is printed
        try:
            config = load_config(run)
        except UsageError as err:
            return refuse(parser.prog, err)
        if config.quantum_critic:
            return refuse(parser.prog, f"{run} trains quantum critics: this counts an actor's circuits only")
        if not config.quantum:
            return refuse(parser.prog, f"{run} trains a classical actor: no circuits to count")
        costs[run] = cost(config, args.shots)
        if not costs[run]["shots"]:
            return refuse(parser.prog, f"{run} trained on exact expectations: give --shots N")
    for run, c in costs.items():
        print(f"## {run}\n")
        print("\n".join(table(c, args.shot_rate)) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
