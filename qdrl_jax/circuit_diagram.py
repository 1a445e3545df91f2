"""`python -m qdrl_jax.circuit_diagram`: text drawing of the actor's circuit, and a PennyLane export.

Both come from one gate list (``gates``), written from the circuit's definition in
``qdrl_jax.quantum`` and not from its simulator, so that ``to_qnode`` checks the simulator
against an independent implementation: PennyLane's default.qubit.

    python -m qdrl_jax.circuit_diagram --n-qubits 4 --n-layers 2
    python -m qdrl_jax.circuit_diagram --run RUN_DIR      # the trained circuit and its angles
"""

from __future__ import annotations

import os
import sys
from typing import NamedTuple

import numpy as np

from qdrl_jax.networks import full_theta, upgrade_circuit_params
from qdrl_jax.quantum import READOUTS

ENTANGLERS = ("cz", "cnot", "none")


class Gate(NamedTuple):
    name: str  # RX | RY | RZ | CZ | CNOT
    wires: tuple[int, ...]  # CNOT: (control, target)
    param: str  # "theta[l,i,k]", "lam[l,i]*x[i]" or "" (entanglers)
    block: str  # the drawing's column group: "var l", "ring l" or "enc l"
    index: tuple[int, ...] = ()  # into theta (l, i, k) or lam (l, i)


def ring(n: int) -> list[tuple[int, int]]:
    """(i, i+1 mod n) for i = 0..n-1; n=2 has one edge (both would be the same pair), n=1 none."""
    return [] if n < 2 else [(0, 1)] if n == 2 else [(i, (i + 1) % n) for i in range(n)]


def gates(n: int, L: int, entangler: str = "cz") -> list[Gate]:
    """The circuit in application order (see qdrl_jax.quantum's docstring)."""
    if entangler not in ENTANGLERS:
        raise ValueError(f"entangler must be one of {ENTANGLERS}, got {entangler!r}")
    out = []
    for l in range(L + 1):
        # The last layer has no RZ: it would commute with the Z readout (networks.Circuit).
        rotations = ("RX", "RY", "RZ") if l < L else ("RX", "RY")
        for i in range(n):
            out += [Gate(r, (i,), f"theta[{l},{i},{k}]", f"var {l}", (l, i, k)) for k, r in enumerate(rotations)]
        if l == L:
            break
        out += [Gate(entangler.upper(), edge, "", f"ring {l}") for edge in (ring(n) if entangler != "none" else [])]
        out += [Gate("RX", (i,), f"lam[{l},{i}]*x[{i}]", f"enc {l}", (l, i)) for i in range(n)]
    return out


def param_counts(n: int, L: int) -> dict[str, int]:
    theta, lam = L * n * 3 + n * 2, L * n
    return {"theta": theta, "lam": lam, "total": theta + lam}


def _columns(block: list[Gate]) -> list[list[Gate]]:
    """Packs a block's gates into columns whose vertical spans don't overlap.

    Single-qubit gates of a block act on distinct wires and CZs commute, so any packing is
    the same circuit; a CNOT may only join the last column (disjoint from all gates there).
    """
    commute = all(g.name != "CNOT" for g in block)
    cols: list[list[Gate]] = []
    for g in block:
        lo, hi = min(g.wires), max(g.wires)
        fits = [c for c, col in enumerate(cols) if all(max(h.wires) < lo or min(h.wires) > hi for h in col)]
        if not commute:
            fits = [c for c in fits if c == len(cols) - 1]
        if fits:
            cols[fits[0]].append(g)
        else:
            cols.append([g])
    return cols


def draw(n: int, L: int, entangler: str = "cz") -> str:
    """Text drawing: one row per qubit; each single-qubit column is one variational rotation
    (RX, RY, RZ with angles theta[l, i, 0..2]) or the encoding RX(lam[l, i] * x_i)."""
    rows = [""] * (2 * n - 1)  # qubit rows interleaved with spacer rows (for vertical lines)
    head = ""
    all_gates = gates(n, L, entangler)
    for label in dict.fromkeys(g.block for g in all_gates):
        block = [g for g in all_gates if g.block == label]
        if label.startswith("var"):  # one column per rotation axis
            cols = [col for col in ([g for g in block if g.name == r] for r in ("RX", "RY", "RZ")) if col]
        else:
            cols = _columns(block)
        start = len(rows[0])
        for col in cols:
            rows = [r + c for r, c in zip(rows, _render_column(col, n))]
        pad = max(len(label) + 1 - (len(rows[0]) - start), 0)  # room for the header label
        rows = [r + ("-" if i % 2 == 0 else " ") * pad for i, r in enumerate(rows)]
        head = head.ljust(start) + label
    prefix = len(f"q{n - 1}: ")
    lines = [" " * prefix + head]
    for i, row in enumerate(rows):
        lines.append((f"q{i // 2}: " if i % 2 == 0 else "").rjust(prefix) + row + (" <Z>" if i % 2 == 0 else ""))
    return "\n".join(line.rstrip() for line in lines)


def _render_column(col: list[Gate], n: int) -> list[str]:
    """Cells of one column for all 2n-1 rows; all cells of a column share one width."""
    sym = {}
    for g in col:
        if len(g.wires) == 1:
            sym[2 * g.wires[0]] = "RX(x)" if g.param.startswith("lam") else g.name
            continue
        lo, hi = min(g.wires), max(g.wires)
        for r in range(2 * lo, 2 * hi + 1):
            sym[r] = "|"
        if g.name == "CZ":
            sym[2 * lo] = sym[2 * hi] = "*"
        else:
            sym[2 * g.wires[0]], sym[2 * g.wires[1]] = "@", "X"
    w = max(len(s) for s in sym.values()) + 2
    cells = []
    for r in range(2 * n - 1):
        fill = "-" if r % 2 == 0 else " "
        s = sym.get(r)
        cells.append(fill * w if s is None else s.center(w, fill))
    return cells


def describe(n: int, L: int, entangler: str = "cz", params: dict | None = None, readout: str = "z",
             values_of: str = "") -> str:
    """Drawing, gate order, parameter counts and (when given) the parameter values, with
    `values_of` saying whose they are."""
    counts = param_counts(n, L)
    ent = entangler.upper()
    pairs = ", ".join(f"{ent}({a},{b})" for a, b in ring(n)) or "none (1 qubit)"
    if entangler == "none":
        pairs = "none (no entangler: independent qubits)"
    text = [
        f"Actor circuit: {n} qubit(s), {L} re-uploading layer(s), "
        + ("no entangler" if entangler == "none" else f"{ent} ring entangler"),
        "",
        draw(n, L, entangler),
        "",
        "Gate order (|0...0> first):",
        f"  for l in 0..{L - 1}: RX(theta[l,i,0]) RY(theta[l,i,1]) RZ(theta[l,i,2]) on every qubit i;",
        f"                  ring {pairs};",
        "                  RX(lam[l,i] * x_i) on every qubit i",
        f"  then RX(theta[{L},i,0]) RY(theta[{L},i,1]) on every qubit; read out <Z_i> on every qubit"
        + (" and <Z_i Z_i+1> around the ring" if readout == "zz" else ""),
        "  (an RZ there would commute with the readout: it is not part of the circuit).",
        "  x = tanh(normalised observation) (or tanh(encoder(observation)) with an encoder).",
        "  RX(a) = exp(-i a X / 2) (PennyLane's convention); *-* is CZ, @-X is CNOT (control @).",
        "",
        f"Parameters: theta [{L}, {n}, 3] + final [{n}, 2] = {counts['theta']}, lam [{L}, {n}] = {counts['lam']}, "
        f"total {counts['total']}",
    ]
    if params is not None:
        theta, lam = (np.asarray(params[k], np.float64) for k in ("theta", "lam"))
        whose = f", {values_of}" if values_of else ""
        text += ["", f"Values (radians{whose}): per qubit, theta[l, i, :] (RX RY RZ) for l = 0..{L - 1}, "
                     "the final RX RY, then lam[l, i]:"]
        for i in range(n):
            angles = "  ".join(" ".join(f"{a:+.3f}" for a in theta[l, i, : 3 if l < L else 2]) for l in range(L + 1))
            scales = " ".join(f"{lam[l, i]:+.3f}" for l in range(L))
            text.append(f"  q{i}: {angles}   lam {scales}")
    return "\n".join(text) + "\n"


def find_circuit_params(tree) -> dict | None:
    """{"theta" [L+1, n, 3], "lam"} of the first circuit in a nested params dict (e.g. actor
    params, whose final layer is networks.Circuit's theta_final)."""
    if isinstance(tree, dict) or hasattr(tree, "items"):
        if "theta" in tree and "lam" in tree:
            tree = upgrade_circuit_params(dict(tree))
            theta = np.asarray(full_theta(np.asarray(tree["theta"]), np.asarray(tree["theta_final"])))
            return {"theta": theta, "lam": np.asarray(tree["lam"])}
        for value in tree.values():
            found = find_circuit_params(value)
            if found is not None:
                return found
    return None


def write_circuit_diagram(run_dir: str, n_qubits: int, n_layers: int, params=None,
                          entangler: str = "cz", readout: str = "z", values_of: str = "") -> str:
    """Writes RUN_DIR/circuit.txt; `params` may be {"theta", "lam"} or a whole params tree."""
    if params is not None:
        params = find_circuit_params(params)
    path = os.path.join(run_dir, "circuit.txt")
    os.makedirs(run_dir, exist_ok=True)
    with open(path, "w") as f:
        f.write(describe(n_qubits, n_layers, entangler, params, readout, values_of))
    return path


def to_qnode(theta, lam, entangler: str = "cz"):
    """The circuit with these parameters as a PennyLane QNode x -> tuple of <Z_i>.

    default.qubit with the numpy/autograd interface (its jax interface breaks on jax>=0.11);
    x is [n] or [batch, n] (PennyLane parameter broadcasting).
    """
    import pennylane as qml

    theta, lam = np.asarray(theta, np.float64), np.asarray(lam, np.float64)
    L, n = lam.shape
    apply = _gate_applier(n, L, entangler)

    @qml.qnode(qml.device("default.qubit", wires=n), interface="autograd")
    def circuit(x):
        return apply(theta, lam, x)

    return circuit


def qnode(n: int, L: int, entangler: str = "cz", interface: str = "autograd"):
    """The circuit as a PennyLane default.qubit QNode (theta, lam, x) -> tuple of <Z_i>, its
    parameters as arguments, so PennyLane can differentiate in all three (as the circuit
    benchmark times it); x is [n] or [batch, n]."""
    import pennylane as qml

    return qml.qnode(qml.device("default.qubit", wires=n), interface=interface)(_gate_applier(n, L, entangler))


def _gate_applier(n: int, L: int, entangler: str):
    """The quantum function (theta, lam, x) -> tuple of <Z_i> that plays `gates` in PennyLane."""
    import pennylane as qml

    ops = {"RX": qml.RX, "RY": qml.RY, "RZ": qml.RZ, "CZ": qml.CZ, "CNOT": qml.CNOT}
    circuit_gates = gates(n, L, entangler)

    def apply(theta, lam, x):
        for g in circuit_gates:
            if g.param:
                angle = theta[g.index] if len(g.index) == 3 else lam[g.index] * x[..., g.index[1]]
                ops[g.name](angle, wires=g.wires[0])
            else:
                ops[g.name](wires=list(g.wires))
        return tuple(qml.expval(qml.PauliZ(i)) for i in range(n))

    return apply


def _run_params(run_dir: str, which: str = "best"):
    """(n, L, entangler, readout, {"theta", "lam"} or None, whose they are) of a run: the circuit
    of its `which` policy as checkpoint.restore_sac picks it (best: policy_best.msgpack, else the
    latest; latest: its newest checkpoint, else policy.msgpack), read alone; None before any."""
    from qdrl_jax.trained import load_config

    config = load_config(run_dir)
    if not config.quantum:
        raise ValueError(f"{run_dir} trained a classical actor (no circuit)")
    found = _policy_file_circuit(run_dir, "best") if which == "best" else None
    found = found or _checkpoint_circuit(os.path.join(run_dir, "checkpoints")) or _policy_file_circuit(run_dir, "latest")
    if found is not None and found[0] is not None:  # a file without a circuit draws none
        params, chunk, kind = found
        L, n = params["lam"].shape
        return n, L, config.entangler, config.readout, params, f"the run's {kind} policy, chunk {chunk}"
    from qdrl_jax.sac import resolve_qubits
    from qdrl_jax.train import make_env

    n, _ = resolve_qubits(config, make_env(config).observation_size)
    return n, config.n_layers, config.entangler, config.readout, None, ""


def _policy_file_circuit(run_dir: str, which: str):
    """(circuit params, chunk, `which`) of the run's `which` policy file (checkpoint.POLICY_FILES), if any."""
    from qdrl_jax.checkpoint import POLICY_FILES, read_policy_file

    path = os.path.join(run_dir, POLICY_FILES[which])
    if not os.path.exists(path):
        return None
    stored = read_policy_file(path)
    return find_circuit_params(stored["policy"]["actor_params"]), int(stored["chunk"]), which


def _checkpoint_circuit(directory: str):
    """(find_circuit_params, chunk, "latest") of the latest checkpoint's evaluated actor circuit
    (the averaged one under --actor-ema), read alone: the checkpoint's metadata gives its shapes,
    so neither the env nor the replay buffer is needed."""
    if not os.path.isdir(directory):
        return None
    import jax

    from qdrl_jax.checkpoint import fields_manager, read_fields

    manager = fields_manager(os.path.abspath(directory))
    try:
        step = manager.latest_step()
        if step is None:
            return None
        meta = manager.item_metadata(step)
        meta = getattr(meta, "tree", meta)
        actor = "ema_actor_params" if meta["sac"].get("ema_actor_params") else "actor_params"
        circuit = meta["sac"][actor]["params"]["circuit"]
        cpu = jax.sharding.SingleDeviceSharding(jax.devices("cpu")[0])  # not the trainer's device
        item = {"sac": {actor: {"params": {"circuit": {
            k: jax.ShapeDtypeStruct(tuple(circuit[k].shape), circuit[k].dtype, sharding=cpu)
            for k in circuit}}}}}  # theta, lam and (since the final RZ went) theta_final
        restored = read_fields(manager, step, item)
        circuit = {k: np.asarray(v) for k, v in restored["sac"][actor]["params"]["circuit"].items()}
        return find_circuit_params(circuit), step, "latest"
    finally:
        manager.close()


def main(argv=None) -> int:
    from qdrl_jax.flags import Parser, UsageError, add_policy_flag, positive_int, refuse

    parser = Parser(prog="python -m qdrl_jax.circuit_diagram", description=__doc__.split("\n")[0])
    drawn = {"n_qubits": 4, "n_layers": 2, "entangler": "cz", "readout": "z"}  # without --run
    parser.add_argument("--n-qubits", type=positive_int, default=None, help="(default: 4)")
    parser.add_argument("--n-layers", type=positive_int, default=None, help="(default: 2)")
    parser.add_argument("--entangler", choices=ENTANGLERS, default=None, help="(default: cz)")
    parser.add_argument("--readout", choices=READOUTS, default=None, help="(default: z)")
    parser.add_argument("--run", default=None, help="run directory: draw its circuit and trained angles")
    add_policy_flag(parser)
    parser.set_defaults(policy=None)  # best, with --run; without it, refused
    args = parser.parse_args(argv)
    given = [name for name in drawn if getattr(args, name) is not None]
    if args.policy and not args.run:
        return refuse(parser.prog, "--policy picks a run's policy: give --run too")
    if args.run:
        if given:
            return refuse(parser.prog, f"--run draws the run's own circuit; drop "
                                       + ", ".join("--" + n.replace("_", "-") for n in given))
        try:
            n, L, entangler, readout, params, whose = _run_params(args.run, args.policy or "best")
        except (UsageError, FileNotFoundError, ValueError) as err:
            return refuse(parser.prog, err)
        if params is None:
            print(f"{args.run} has no policy yet: its circuit without angles", file=sys.stderr)
    else:
        n, L, entangler, readout = (drawn[k] if getattr(args, k) is None else getattr(args, k) for k in drawn)
        params, whose = None, ""
    print(describe(n, L, entangler, params, readout, whose), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
