"""`qdrl-export RUN_DIR` (`python -m qdrl_jax.export`): a quantum run's trained circuit as OpenQASM.

    qdrl-export RUN_DIR                                   # OpenQASM 3, the env's first observation
    qdrl-export RUN_DIR --format qasm2 --obs 0.1,0.2,...  # OpenQASM 2, a given observation

The circuit is the actor's (circuit_diagram.gates) with the trained angles of the run's policy
(best by default) and the data-encoding angles RX(lam * x) of one observation, x = tanh of the
observation normalised with the run's statistics (through the linear encoder where the actor has
one), then Z measured on every qubit. A QPU estimates <Z_i> (with readout zz also <Z_i Z_i+1>)
from its bit strings; the linear head in the .json beside the .qasm maps them to the action,
tanh(head(expvals))[:act_dim]. The .json also holds this simulator's exact expectations and
action for that observation, to check a QPU's run against.
"""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from qdrl_jax import circuit_diagram, normalization, quantum
from qdrl_jax.config import ENVS
from qdrl_jax.flags import output_stem
from qdrl_jax.networks import full_theta
from qdrl_jax.trained import load_config, load_run

FORMATS = ("qasm3", "qasm2")


def circuit_of(actor_params, obs_stats, obs) -> dict:
    """The actor's circuit for one observation: theta [L+1, n, 3] (the final RZ at 0), lam [L, n],
    x [n] (what lam scales), the head's kernel and bias; float64 numpy."""
    p = actor_params["params"]
    z = np.asarray(normalization.normalize(obs_stats, jnp.asarray(obs, jnp.float32)), np.float64)
    if "encoder" in p:
        z = z @ np.asarray(p["encoder"]["kernel"], np.float64) + np.asarray(p["encoder"]["bias"], np.float64)
    c = p["circuit"]
    return {"theta": np.asarray(full_theta(np.asarray(c["theta"], np.float64), np.asarray(c["theta_final"], np.float64))),
            "lam": np.asarray(c["lam"], np.float64), "x": np.tanh(z),
            "head_kernel": np.asarray(p["head"]["kernel"], np.float64), "head_bias": np.asarray(p["head"]["bias"], np.float64)}


def to_qasm(theta, lam, x, fmt: str = "qasm3", header: str = "", entangler: str = "cz") -> str:
    """OpenQASM text of the circuit with these angles: every gate of circuit_diagram.gates (the
    actor's ring), encoding angles lam[l, i] * x[i] evaluated, then Z measured on every qubit.
    Angles are written positionally with the fewest digits that read back as the same float64
    (OpenQASM 2's reals need a decimal point)."""
    L, n = np.shape(lam)
    lines = ["OPENQASM 3.0;", 'include "stdgates.inc";'] if fmt == "qasm3" else ["OPENQASM 2.0;", 'include "qelib1.inc";']
    lines += [f"// {line}" for line in header.splitlines()]
    lines += [f"qubit[{n}] q;", f"bit[{n}] c;"] if fmt == "qasm3" else [f"qreg q[{n}];", f"creg c[{n}];"]
    for g in circuit_diagram.gates(n, L, entangler):
        if g.param:
            angle = float(theta[g.index]) if len(g.index) == 3 else float(lam[g.index] * x[g.index[1]])
            if not np.isfinite(angle):
                raise ValueError(f"the circuit's angle of {g.param} is {angle}: the policy holds non-finite parameters")
            lines.append(f"{g.name.lower()}({np.format_float_positional(angle, unique=True, trim='0')}) q[{g.wires[0]}];")
        else:
            lines.append(f"{g.name.lower()} " + ", ".join(f"q[{w}]" for w in g.wires) + ";")
    lines.append("c = measure q;" if fmt == "qasm3" else "measure q -> c;")
    return "\n".join(lines) + "\n"


def export_run(run_dir: str, fmt: str = "qasm3", obs=None, seed: int = 0, policy: str = "best", out: str | None = None,
               log=print) -> list[str]:
    """Writes <out>.qasm and <out>.json (default RUN_DIR/export/circuit-<policy>-<chunk>); returns both paths.
    `obs`: the observation (default: the env's first, reset with `seed`)."""
    config = load_config(run_dir)
    if not config.quantum:
        raise ValueError(f"{run_dir} trained a classical actor: there is no circuit to export")
    obs_dim = ENVS[config.env].obs_dim
    if obs is not None and np.shape(obs) != (obs_dim,):  # before the policy's restore, not after it
        raise ValueError(f"--obs has {np.size(obs)} values; {config.env} observations have {obs_dim}")
    if obs is not None and not np.all(np.isfinite(obs)):
        raise ValueError("--obs holds a non-finite value")
    if out:  # before the policy's restore; --out c.qasm writes c.qasm and c.json
        out = out[:-len(".qasm")] if out.endswith(".qasm") else out
        output_stem(out, (".qasm", ".json"), lambda record: {"run", "format", "n_qubits"} <= record.keys())
    _, env, _, sac_state, info = load_run(run_dir, config, policy, log)
    if obs is None:
        obs = np.asarray(env.reset(jax.random.PRNGKey(seed)).obs, np.float64)
    obs = np.asarray(obs, np.float64)
    circuit = circuit_of(sac_state.actor_params, sac_state.obs_stats, obs)
    with _x64():  # the exact <Z_i> a QPU's estimates converge to
        expvals = np.asarray(quantum.expvals(jnp.asarray(circuit["x"]), jnp.asarray(circuit["theta"]),
                                             jnp.asarray(circuit["lam"]), entangler=config.entangler,
                                             readout=config.readout), np.float64)
    action = np.tanh(expvals @ circuit["head_kernel"] + circuit["head_bias"])[: env.action_size]
    L, n = circuit["lam"].shape
    stem = out or os.path.join(run_dir, "export", f"circuit-{info['policy']}-{info['chunk']}")
    os.makedirs(os.path.dirname(os.path.abspath(stem)), exist_ok=True)
    header = (f"qdrl-jax {config.env} quantum actor, seed {config.seed}: {info['policy']} policy, chunk {info['chunk']} "
              f"({info['env_steps']:,} env steps)\n{n} qubits, {L} re-uploading layers, "
              f"{'no entangler' if config.entangler == 'none' else 'CZ ring'}; the encoding "
              f"angles are those of the observation in {os.path.basename(stem)}.json")
    with open(stem + ".qasm", "w") as f:
        f.write(to_qasm(circuit["theta"], circuit["lam"], circuit["x"], fmt, header, config.entangler))
    record = {"run": run_dir, "policy": info["policy"], "chunk": info["chunk"], "env_steps": info["env_steps"],
              "format": fmt, "n_qubits": n, "n_layers": L, "entangler": config.entangler, "readout": config.readout,
              # What the run simulated of a QPU's noise; expvals and action are the ideal circuit's.
              "trained_with": {"shots": config.shots, "readout_error": config.readout_error,
                               "depolarizing": config.depolarizing, "shots_gradient": config.shots_gradient},
              "observation": obs.tolist(),
              "circuit_input": circuit["x"].tolist(), "expvals": expvals.tolist(), "action": action.tolist(),
              "head": {"kernel": circuit["head_kernel"].tolist(), "bias": circuit["head_bias"].tolist(),
                       "action": f"tanh(expvals @ kernel + bias)[:{env.action_size}]"}}
    with open(stem + ".json", "w") as f:
        json.dump(record, f, indent=2)
    return [stem + ".qasm", stem + ".json"]


def _x64():
    """float64 for the enclosed computation only (jax.enable_x64; older jax: its experimental one)."""
    enable = getattr(jax, "enable_x64", None)
    if enable is None:
        from jax import experimental

        enable = experimental.enable_x64
    return enable(True)


def main(argv=None) -> int:
    from qdrl_jax.flags import (DefaultsHelp, Parser, UsageError, add_policy_flag, add_runtime_flags, prepare_runtime,
                                refuse, seed)

    parser = Parser(prog="qdrl-export", description=__doc__.split("\n")[0],
                    formatter_class=DefaultsHelp)
    parser.add_argument("run_dir", help="run directory of a quantum actor (config.json, a policy)")
    parser.add_argument("--format", choices=FORMATS, default="qasm3", help="OpenQASM version")
    parser.add_argument("--obs", default=None, help="the observation, comma separated [the env's first, from --seed]")
    parser.add_argument("--seed", type=seed, default=0, help="reset seed of the default observation")
    add_policy_flag(parser)
    parser.add_argument("--out", default=None, help="path stem of the .qasm and .json (a .qasm suffix is dropped) "
                        "[RUN_DIR/export/circuit-<policy>-<chunk>]")
    add_runtime_flags(parser)
    args = parser.parse_args(argv)
    try:
        obs = None if args.obs is None else [float(v) for v in args.obs.split(",")]
    except ValueError:
        return refuse(parser.prog, f"--obs {args.obs!r}: give the observation as comma-separated numbers")
    prepare_runtime(args)
    try:
        paths = export_run(args.run_dir, args.format, obs, args.seed, args.policy, args.out)
    except (UsageError, OSError, ValueError) as err:  # OSError: an --out that cannot be written, or no policy file
        return refuse(parser.prog, err)
    print("\n".join(paths))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
