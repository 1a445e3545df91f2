"""The re-uploading circuit's simulators against PennyLane: forward and forward+backward time.

Times `qdrl_jax.quantum.expvals` (forward) and the gradient of its output sum in x, theta and
lam (forward+backward) for each simulator, beside PennyLane's default.qubit on the same circuit:
  (a) n=17, L=2, B in {1, 32, 256, 1024}: statevector, pennylane, lightcone, heisenberg
      (and heisenberg_fused, its Pallas kernel, on a GPU)
  (b) n=17, L=2, B=4096: the same but PennyLane (which runs only if it ran at a's largest B)
  (c) lightcone and heisenberg at n in {17, 64, 244}, B in {256, 4096}
Each median time is printed beside its bandwidth floor (bytes the method cannot avoid moving,
divided by this device's measured copy bandwidth) and the kernels its compiled program
launches; the summary gives section a's speed-ups.

  python benchmarks/bench_circuit.py                     # GPU: every section
  python benchmarks/bench_circuit.py --sections a --no-pennylane
  python benchmarks/bench_circuit.py --in-program 32     # per evaluation, 32 in one program
  python benchmarks/bench_circuit.py --quick             # CPU smoke run at toy sizes

Prints a table and writes JSON to --out, rewritten after every row.
"""

import argparse
import functools
import json
import math
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from optax.tree_utils import tree_sum

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hlo import kernel_count  # noqa: E402  (benchmarks/, the script's own folder)
from qdrl_jax import quantum  # noqa: E402
from qdrl_jax.circuit_diagram import qnode  # noqa: E402
from qdrl_jax.flags import Parser, count, output_file, positive_ints  # noqa: E402

warnings.filterwarnings("ignore", message="Explicitly requested dtype")  # PennyLane's complex128 casts
CONE_METHODS = ("lightcone", "heisenberg", "heisenberg_fused")  # those that hold no full state
ROTATE = 4  # distinct input batches cycled through, so no call sees the previous inputs
AUTOGRAD_SAMPLES = 4  # per timed call of the host-CPU PennyLane fallback


def block(tree):
    return jax.block_until_ready(tree)


def time_calls(fn, inputs, min_repeats=5, max_repeats=50, budget_s=1.0):
    """(median seconds, compile+first-run seconds); inputs are rotated between calls."""
    t0 = time.perf_counter()
    block(fn(*inputs[0]))
    compile_s = time.perf_counter() - t0
    block(fn(*inputs[1 % len(inputs)]))  # warm-up apart from the measurement
    times, start = [], time.perf_counter()
    while len(times) < max_repeats and (len(times) < min_repeats or time.perf_counter() - start < budget_s):
        args = inputs[len(times) % len(inputs)]
        t = time.perf_counter()
        block(fn(*args))
        times.append(time.perf_counter() - t)
    return statistics.median(times), compile_s


def copy_bandwidth(nbytes):
    """Bytes read + written per second by a large elementwise device-to-device pass."""
    bufs = [jnp.full((nbytes // 4,), float(i + 1), jnp.float32) for i in range(2)]
    f = jax.jit(lambda a: a * 1.0001)  # a scale, so the copy cannot be elided
    t, _ = time_calls(f, [(b,) for b in bufs], min_repeats=10, budget_s=0.5)
    return 2 * nbytes / t


def device_memory():
    try:
        return jax.devices()[0].memory_stats().get("bytes_limit")
    except Exception:  # CPU backends may not report it
        return None




# ----------------------------------------------------------------------------- methods
def shim_jax_is_concrete():
    """PennyLane 0.45's jax interface calls jax.core.is_concrete, removed in jax 0.11; put back
    the one-line definition jax 0.10 had."""
    if not hasattr(jax.core, "is_concrete"):
        jax.core.is_concrete = lambda x: (x.to_concrete_value() if isinstance(x, jax.core.Tracer) else x) is not None


def pennylane_fn(n, L):
    """PennyLane default.qubit through its jax interface, vmapped over the samples; the QNode
    comes from the gate list the circuit drawing and the PennyLane export share."""
    shim_jax_is_concrete()
    circuit = qnode(n, L, "cz", "jax")
    return jax.vmap(lambda x, t, l: jnp.stack(circuit(t, l, x)), in_axes=(0, None, None))


def pennylane_autograd_fn(n, L, backward):
    """PennyLane default.qubit through its numpy/autograd interface (runs on the host CPU),
    one sample at a time: the fallback where its jax interface fails. (Parameter broadcasting
    fails inside PennyLane 0.45 from n=17 on: a tensordot shape mismatch in apply_rx.)"""
    import pennylane as qml
    from pennylane import numpy as pnp

    circuit = qnode(n, L, "cz", "autograd")

    def total(theta, lam, x):
        return pnp.sum(pnp.stack(circuit(theta, lam, x)))

    def one(x, theta, lam):
        args = [pnp.array(np.asarray(a, np.float64), requires_grad=True) for a in (theta, lam, x)]
        if backward:
            return qml.grad(total, argnums=[0, 1, 2])(*args)
        return np.stack(circuit(*args), -1)

    def run(x, theta, lam):
        return [one(xi, theta, lam) for xi in np.asarray(x)]

    return run


def method_fn(name, n, L):
    if name == "pennylane":
        return pennylane_fn(n, L)
    return functools.partial(quantum.expvals, method=name)


def floor_bytes(name, n, L, B, backward):
    """Bytes a method cannot avoid moving. A state pass reads or writes the batch of states once
    (B * 2^n complex64 amplitudes). The forward needs 2L of them: each single-qubit layer after
    the first mixes every amplitude, so it reads and writes the state, and the readout reads it;
    reverse mode adds, per layer, reading the stored input and the output cotangent and writing
    the input cotangent: 5L in all. A light cone's states fit on chip, leaving its I/O: x read
    and <Z> written (8 B per sample and qubit), twice that with the cotangent and x's gradient."""
    if name in CONE_METHODS:
        return (16 if backward else 8) * B * n
    return (5 * L if backward else 2 * L) * B * 2**n * 8


def run_case(rows, section, name, n, L, B, bw, args):
    rng = np.random.default_rng(B + n)
    theta = jnp.asarray(rng.uniform(0, 2 * math.pi, (L + 1, n, 3)), jnp.float32)
    lam = jnp.ones((L, n), jnp.float32)
    xs = [jnp.asarray(rng.uniform(-2, 2, (B, n)), jnp.float32) for _ in range(ROTATE)]
    inputs = [(x, theta, lam) for x in xs]
    mem = device_memory() or args.mem_budget
    for backward in (False, True):
        row = dict(section=section, method=name, n=n, L=L, B=B, pass_="fwd+bwd" if backward else "fwd")
        # Rough bytes, to skip what cannot fit: a forward's few full states; PennyLane's
        # autodiff keeps the input state of each parametrised gate.
        states = ((L + 1) * 3 * n + L * n if name == "pennylane" else 0) if backward else 3
        need = 0 if name in CONE_METHODS else states * B * 2**n * 8
        try:
            if backward and args.quick and name == "pennylane":
                raise MemoryError("skipped in --quick: its gradient compiles slowly on a CPU")
            if need > 0.8 * mem:
                raise MemoryError(f"skipped: needs ~{need / 2**30:.0f} GiB")
            note = ""
            if name == "pennylane_autograd":
                # Its cost is linear in B (a loop over samples): time a few and scale to B.
                k = min(B, AUTOGRAD_SAMPLES)
                t, c = time_calls(pennylane_autograd_fn(n, L, backward), [(x[:k], th, lm) for x, th, lm in inputs],
                                  min_repeats=2, max_repeats=3, budget_s=0.0)
                t *= B / k
                note = f"host CPU, not the device; {k} samples timed, scaled to B={B}"
            else:
                f = method_fn(name, n, L)
                if backward:
                    f = jax.grad(lambda x, t, l, f=f: f(x, t, l).sum(), argnums=(0, 1, 2))
                k = args.in_program if name != "pennylane" else 0
                if k:
                    inputs_k = [(stack_batches(xs, i, k), theta, lam) for i in range(ROTATE)]
                    fn, timing = jax.jit(in_program(f, k)), f"in one program, {k} per call"
                else:
                    inputs_k, fn, timing = inputs, jax.jit(f), "per call"
                t0 = time.perf_counter()
                compiled = fn.lower(*inputs_k[0]).compile()
                lower_s = time.perf_counter() - t0
                t, c = time_calls(compiled, inputs_k, budget_s=0.1 if args.quick else 1.0)
                t, c = t / max(k, 1), c + lower_s
                kernels = kernel_count(compiled)
                row.update(timing=timing, kernels=kernels, kernels_per_eval=kernels / max(k, 1))
            fl = floor_bytes(name, n, L, B, backward) / bw
            row.update(time_ms=1e3 * t, compile_s=c, floor_ms=1e3 * fl, x_floor=t / fl, note=note)
        except MemoryError as e:
            row.update(note=str(e))
        except Exception as e:  # e.g. PennyLane's jax interface on this jax
            row.update(note=f"failed: {type(e).__name__}: {str(e).splitlines()[0][:160] if str(e) else ''}")
        rows.append(row)
        print_row(row)
        write_json(args, rows, bw)
        if "time_ms" not in row:
            break  # no backward if the forward could not run


def in_program(f, k):
    """k evaluations of f, on k different batches, unrolled into one program: the time per
    evaluation then excludes the per-call dispatch and loop overheads that a jitted call pays
    once but a circuit fused into the SAC step does not."""
    def run(xs, theta, lam):
        return jax.lax.scan(lambda acc, x: (acc + tree_sum(f(x, theta, lam)), None), jnp.float32(0), xs,
                            unroll=True)[0]
    return run


def stack_batches(xs, first, k):
    return jnp.stack([xs[(first + j) % len(xs)] * (1 + 1e-3 * (j // len(xs))) for j in range(k)])


def print_row(r):
    if "time_ms" in r:
        cols = (f"{r['time_ms']:11.3f} {r['floor_ms']:10.4f} {r['x_floor']:9.1f} {r['compile_s']:8.1f} "
                f"{r.get('kernels_per_eval', float('nan')):7.1f}")
    else:
        cols = f"{'':11} {'':10} {'':9} {'':8}  {r['note']}"
    print(f"{r['section']:6} {r['method']:18} {r['n']:4d} {r['L']:2d} {r['B']:5d} {r['pass_']:8} {cols}", flush=True)


def write_json(args, rows, bw):
    meta = dict(device=jax.devices()[0].device_kind, platform=jax.devices()[0].platform, jax=jax.__version__,
                python=platform.python_version(), copy_bandwidth_GBps=bw / 1e9, quick=args.quick,
                in_program=args.in_program)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(dict(meta=meta, results=rows), indent=1))


SPEEDUPS = [("pennylane", "statevector"), ("pennylane", "lightcone"), ("pennylane", "heisenberg"),
            ("pennylane", "heisenberg_fused"), ("statevector", "lightcone"), ("statevector", "heisenberg"),
            ("statevector", "heisenberg_fused")]  # (slower, faster) of section a


def summary(rows, n):
    t = {(r["method"], r["B"], r["pass_"]): r.get("time_ms") for r in rows if r["section"] == "a" and r["n"] == n}
    for B in sorted({r["B"] for r in rows if r["section"] == "a"}):
        for p in ("fwd", "fwd+bwd"):
            parts = [f"{slow}/{fast} = {t[slow, B, p] / t[fast, B, p]:7.1f}x" for slow, fast in SPEEDUPS
                     if t.get((slow, B, p)) and t.get((fast, B, p))]
            if parts:
                print(f"  B={B:5d} {p:8}: " + ",  ".join(parts))


def main(argv=None) -> int:
    ap = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny sizes for a CPU smoke run")
    ap.add_argument("--out", type=output_file, default="bench_out/circuit.json", help="JSON path")
    ap.add_argument("--no-pennylane", action="store_true")
    ap.add_argument("--sections", default="a,b,c", help="comma list of a, b, c")
    ap.add_argument("--batches-a", type=positive_ints, default=None, help="comma list: section a's batch sizes (default 1,32,256,1024)")
    ap.add_argument("--pennylane-batches", type=positive_ints, default=None,
                    help="comma list of section-a batch sizes that also time PennyLane (default: all)")
    ap.add_argument("--in-program", type=count, default=0, metavar="K",
                    help="time K evaluations unrolled in one compiled program and report the time per "
                         "evaluation (not for PennyLane); default 0: one jitted call per evaluation")
    ap.add_argument("--cone-ns", type=positive_ints, default=None,
                    help="comma list: section c's register sizes (default 17,64,244; --quick 8,32)")
    ap.add_argument("--mem-budget", type=float, default=64 * 2**30, help="bytes, if the device does not report it")
    args = ap.parse_args(argv)
    quick = args.quick
    sections = set(args.sections.split(","))
    if sections - {"a", "b", "c"}:
        ap.error("--sections takes a, b, c")
    have_pl = False
    if not args.no_pennylane:
        try:
            import pennylane  # noqa: F401

            have_pl = True
        except Exception as e:  # missing, or broken against this jax
            print(f"pennylane not importable ({type(e).__name__}: {e}): skipped")

    # Pallas interprets kernels on a CPU: the fused kernel runs where it compiles.
    heis = ["heisenberg"] + (["heisenberg_fused"] if jax.default_backend() == "gpu" else [])
    n, L = (6, 2) if quick else (17, 2)
    batches_a = [1, 8] if quick else [1, 32, 256, 1024]
    if args.batches_a:
        batches_a = args.batches_a
    big_b = 32 if quick else 4096
    cone_ns, cone_bs = ([8, 32], [8, 64]) if quick else ([17, 64, 244], [256, 4096])
    if args.cone_ns:
        cone_ns = args.cone_ns

    dev = jax.devices()[0]
    bw = copy_bandwidth((64 if quick else 1024) << 20)
    print(f"device {dev.device_kind} ({dev.platform}), jax {jax.__version__}, copy bandwidth {bw / 1e9:.1f} GB/s")
    print("timing: " + (f"per evaluation, {args.in_program} unrolled in one program per call (PennyLane: per call)"
                        if args.in_program else "per jitted call"))
    print(f"{'sect':6} {'method':18} {'n':>4} {'L':>2} {'B':>5} {'pass':8} {'time_ms':>11} {'floor_ms':>10} "
          f"{'x_floor':>9} {'compile':>8} {'kernels':>7}")
    rows = []
    if "a" in sections:
        for B in batches_a:
            pl = have_pl and not (quick and B > 1)  # PennyLane compiles slowly on a CPU
            if args.pennylane_batches:
                pl = pl and B in set(args.pennylane_batches)
            for name in ["statevector"] + (["pennylane"] if pl else []) + ["lightcone"] + heis:
                run_case(rows, "a", name, n, L, B, bw, args)
            jax_pl_failed = any(r["method"] == "pennylane" and r.get("note", "").startswith("failed") for r in rows)
            if pl and jax_pl_failed and B <= (8 if quick else 256):
                run_case(rows, "a", "pennylane_autograd", n, L, B, bw, args)
    if "b" in sections:
        pl_ok = not quick and any(r["method"] == "pennylane" and r["B"] == batches_a[-1] and "time_ms" in r
                                  for r in rows)
        for name in ["lightcone"] + heis + ["statevector"] + (["pennylane"] if pl_ok else []):
            run_case(rows, "b", name, n, L, big_b, bw, args)
    if "c" in sections:
        for cn in cone_ns:
            for B in cone_bs:
                for name in ["lightcone"] + heis:
                    run_case(rows, "c", name, cn, L, B, bw, args)
    print("speed-ups (section a):")
    summary(rows, n)
    write_json(args, rows, bw)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
