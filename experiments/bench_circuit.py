"""Benchmark the re-uploading circuit simulators (see experiments/NOTES_circuit.md).

Times forward and forward+backward (grad of the output sum w.r.t. x, theta, lam) of
  (a) n=17, L=2, B in {1, 32, 256, 1024}: statevector, gate_by_gate, pennylane, lightcone, heisenberg
      (and heisenberg_kernel, its Pallas kernels, and heisenberg_fused, one kernel each way, on a GPU)
  (b) n=17, L=2, B=4096: lightcone, statevector (pennylane if it ran at B=1024)
  (c) lightcone and heisenberg at n in {17, 64, 244}, B in {256, 4096}
  (sweep) n=17, L=2, B=256: statevector chunk sizes, lightcone group sizes
  (lanes) n=17, L=2, B in {256, 4096}: lightcone_kernel with --kernel-lanes cones per program
  (fused_lanes) n=17, L=2, B=256: heisenberg_fused with --fused-lanes samples per program (GPU)
          (the default 128 only where section a or b has not timed it already)
with lightcone_kernel (the Pallas light cone) beside lightcone on a GPU (--kernel on|off|auto),
and prints each median time beside its bandwidth floor (NOTES_circuit.md counts the passes)
measured against this device's copy bandwidth.

    python experiments/bench_circuit.py [--quick] [--out PATH.json] [--no-pennylane] [--sections a,b,c,sweep,lanes,fused_lanes]
        [--in-program K]   # time per evaluation with K of them in one program, as inside the SAC step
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
from hlo_kernels import kernel_count  # noqa: E402  (experiments/, the script's own folder)
from qdrl_jax.circuit_diagram import qnode  # noqa: E402
from qdrl_jax.quantum import heisenberg as heis  # noqa: E402
from qdrl_jax.quantum import lightcone as lc  # noqa: E402
from qdrl_jax.quantum import lightcone_kernel as lc_kernel  # noqa: E402
from qdrl_jax.quantum import statevector as sv  # noqa: E402

warnings.filterwarnings("ignore", message="Explicitly requested dtype")  # PennyLane's complex128 casts
CONE_METHODS = ("lightcone", "heisenberg")  # name prefixes of the methods that hold no full state
ROTATE = 4  # distinct input batches cycled through, so no call sees the previous inputs


def block(tree):
    return jax.block_until_ready(tree)


AUTOGRAD_SAMPLES = 4  # per timed call of the host-CPU PennyLane fallback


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
    the one-line definition jax 0.10 had, so that its rows can run on the GPU machine too."""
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


def method_fn(name, n, L, **kw):
    if name == "statevector":
        return functools.partial(sv.expvals, **kw)
    if name == "gate_by_gate":
        return sv.expvals_gate_by_gate
    if name == "lightcone":
        return functools.partial(lc.expvals, **kw)
    if name == "heisenberg":
        return functools.partial(heis.expvals, **kw)
    if name == "heisenberg_kernel":
        return functools.partial(heis.expvals, impl="pallas", **kw)
    if name == "heisenberg_fused":
        return functools.partial(heis.expvals, impl="pallas_fused", **kw)
    if name == "lightcone_kernel":
        return functools.partial(lc_kernel.expvals, **kw)
    if name == "pennylane":
        return pennylane_fn(n, L)
    raise KeyError(name)


def saved_states(name, n, L):
    """Rough count of full states autodiff keeps (for skipping runs that cannot fit)."""
    gates = (L + 1) * 3 * n + L * n  # parametrised gates, each saves its input state
    return {"gate_by_gate": gates, "pennylane": gates}.get(name, 0)


# ----------------------------------------------------------------------------- floors
def floor_bytes(name, n, L, B, backward):
    """Minimum bytes moved (NOTES_circuit.md): state passes for state-vector methods,
    input/output traffic for the light cone (its cone states can live on chip)."""
    if name.startswith(CONE_METHODS):
        return (16 if backward else 8) * B * n
    passes = 5 * L if backward else 2 * L
    return passes * B * 2**n * 8


def run_case(rows, section, name, n, L, B, bw, args, label=None, **kw):
    label = label or name
    rng = np.random.default_rng(B + n)
    theta = jnp.asarray(rng.uniform(0, 2 * math.pi, (L + 1, n, 3)), jnp.float32)
    lam = jnp.ones((L, n), jnp.float32)
    xs = [jnp.asarray(rng.uniform(-2, 2, (B, n)), jnp.float32) for _ in range(ROTATE)]
    inputs = [(x, theta, lam) for x in xs]
    mem = device_memory() or args.mem_budget
    for backward in (False, True):
        row = dict(section=section, method=label, n=n, L=L, B=B, pass_="fwd+bwd" if backward else "fwd")
        state_vector = not name.startswith(CONE_METHODS)
        need = saved_states(name, n, L) * B * 2**n * 8 if backward else 3 * B * 2**n * 8 * state_vector
        try:
            if backward and args.quick and name == "pennylane":
                raise MemoryError("skipped in --quick: its gradient takes ~20 s to compile on CPU")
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
                f = method_fn(name, n, L, **kw)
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
        except Exception as e:  # e.g. PennyLane's jax interface on jax >= 0.11
            row.update(note=f"failed: {type(e).__name__}: {str(e).splitlines()[0][:160] if str(e) else ''}")
        rows.append(row)
        print_row(row)
        if args.out:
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
                python=platform.python_version(), copy_bandwidth_GBps=bw / 1e9, quick=args.quick)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(dict(meta=meta, results=rows), indent=1))


SPEEDUPS = [("pennylane", "statevector"), ("statevector", "lightcone"), ("statevector", "heisenberg"),
            ("statevector", "heisenberg_kernel"), ("statevector", "heisenberg_fused"), ("pennylane", "heisenberg"),
            ("pennylane", "heisenberg_kernel"), ("pennylane", "heisenberg_fused"), ("pennylane", "lightcone"),
            ("statevector", "lightcone_kernel")]  # (slower, faster) of section a


def summary(rows, n):
    t = {(r["method"], r["B"], r["pass_"]): r.get("time_ms") for r in rows if r["section"] == "a" and r["n"] == n}
    for B in sorted({r["B"] for r in rows if r["section"] == "a"}):
        for p in ("fwd", "fwd+bwd"):
            parts = [f"{slow}/{fast} = {t[slow, B, p] / t[fast, B, p]:7.1f}x" for slow, fast in SPEEDUPS
                     if t.get((slow, B, p)) and t.get((fast, B, p))]
            if parts:
                print(f"  B={B:5d} {p:8}: " + ",  ".join(parts))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny sizes for a CPU smoke run")
    ap.add_argument("--out", help="write results as JSON here")
    ap.add_argument("--no-pennylane", action="store_true")
    ap.add_argument("--no-gate-by-gate", action="store_true", help="skip the slow gate-by-gate reference")
    ap.add_argument("--sections", default="a,b,c,sweep,lanes")
    ap.add_argument("--kernel", choices=["auto", "on", "off"], default="auto",
                    help="time the Pallas light-cone kernel too (auto: off on a CPU, where Pallas interprets it)")
    ap.add_argument("--batches-a", default=None, help="comma list: section a's batch sizes (default 1,32,256,1024)")
    ap.add_argument("--kernel-lanes", default="32,64,128",
                    help="section 'lanes': the kernel at n=17, L=2 with these cones per program")
    ap.add_argument("--fused-lanes", default="32,64,128",
                    help="section 'fused_lanes': heisenberg_fused at n=17, L=2, B=256 with these samples per program")
    ap.add_argument("--pennylane-batches", default=None,
                    help="comma list of section-a batch sizes that also time PennyLane (default: all)")
    ap.add_argument("--in-program", type=int, default=0, metavar="K",
                    help="time K evaluations unrolled in one compiled program and report the time per "
                         "evaluation (not for PennyLane); default 0: one jitted call per evaluation")
    ap.add_argument("--cone-ns", default=None,
                    help="comma list: section c's register sizes (default 17,64,244, --quick 8,32; 17 repeats sections a and b)")
    ap.add_argument("--mem-budget", type=float, default=64 * 2**30, help="bytes, if the device does not report it")
    args = ap.parse_args()
    quick = args.quick
    sections = set(args.sections.split(","))
    have_pl = False
    if not args.no_pennylane:
        try:
            import pennylane  # noqa: F401

            have_pl = True
        except Exception as e:  # missing, or broken against this jax
            print(f"pennylane not importable ({type(e).__name__}: {e}): skipped")

    kernel = ["lightcone_kernel"] if args.kernel == "on" or (args.kernel == "auto" and jax.default_backend() != "cpu") else []
    # Pallas interprets kernels on a CPU: the heisenberg kernels only where they compile (seconds, unlike the light cone's)
    heis = ["heisenberg"] + (["heisenberg_kernel", "heisenberg_fused"] if jax.default_backend() != "cpu" else [])
    n, L = (6, 2) if quick else (17, 2)
    batches_a = [1, 8] if quick else [1, 32, 256, 1024]
    if args.batches_a:
        batches_a = [int(b) for b in args.batches_a.split(",")]
    big_b = 32 if quick else 4096
    cone_ns, cone_bs = ([8, 32], [8, 64]) if quick else ([17, 64, 244], [256, 4096])
    if args.cone_ns:
        cone_ns = [int(v) for v in args.cone_ns.split(",")]
    sweep_b = 8 if quick else 256

    dev = jax.devices()[0]
    bw = copy_bandwidth((64 if quick else 1024) << 20)
    print(f"device {dev.device_kind} ({dev.platform}), jax {jax.__version__}, copy bandwidth {bw / 1e9:.1f} GB/s")
    print("timing: " + (f"per evaluation, {args.in_program} unrolled in one program per call (PennyLane: per call)"
                        if args.in_program else "per jitted call"))
    print(f"{'sect':6} {'method':18} {'n':>4} {'L':>2} {'B':>5} {'pass':8} {'time_ms':>11} {'floor_ms':>10} "
          f"{'x_floor':>9} {'compile':>8} {'kernels':>7}")
    print("kernels: launching top-level ops of the compiled program on this backend, per evaluation")
    rows = []
    if "a" in sections:
        for B in batches_a:
            pl = have_pl and not (quick and B > 1)  # compiles are slow on CPU
            if args.pennylane_batches:
                pl = pl and B in {int(b) for b in args.pennylane_batches.split(",")}
            plain = [] if args.no_gate_by_gate else ["gate_by_gate"]
            for name in ["statevector"] + plain + (["pennylane"] if pl else []) + ["lightcone"] + heis + kernel:
                run_case(rows, "a", name, n, L, B, bw, args)
            jax_pl_failed = any(r["method"] == "pennylane" and "time_ms" not in r for r in rows)
            if pl and jax_pl_failed and B <= (8 if quick else 256):
                run_case(rows, "a", "pennylane_autograd", n, L, B, bw, args)
    if "b" in sections:
        pl_ok = not quick and any(r["method"] == "pennylane" and r["B"] == batches_a[-1] and "time_ms" in r
                                  for r in rows)
        for name in ["lightcone"] + heis + kernel + ["statevector"] + (["pennylane"] if pl_ok else []):
            run_case(rows, "b", name, n, L, big_b, bw, args)
    if "c" in sections:
        for cn in cone_ns:
            for B in cone_bs:
                for name in ["lightcone"] + heis + kernel:
                    run_case(rows, "c", name, cn, L, B, bw, args)
    if "lanes" in sections and kernel:
        for B in ([32] if quick else [256, 4096]):
            for lanes in (int(v) for v in args.kernel_lanes.split(",")):
                # the default width's row is sections a and b's lightcone_kernel row: do not
                # compile its (slow) backward twice
                if lanes == lc_kernel.LANES and (("a" in sections and B in batches_a) or ("b" in sections and B == big_b)):
                    continue
                run_case(rows, "lanes", "lightcone_kernel", n, L, B, bw, args, label=f"lightcone_kernel/l={lanes}",
                         lanes=lanes)
    if "fused_lanes" in sections and "heisenberg_fused" in heis:
        for lanes in (int(v) for v in args.fused_lanes.split(",")):
            run_case(rows, "fused_lanes", "heisenberg_fused", n, L, sweep_b, bw, args,
                     label=f"heisenberg_fused/l={lanes}", lanes=lanes)
    if "sweep" in sections:
        for k in ([3, 5] if quick else [3, 4, 5, 6, 7]):
            run_case(rows, "sweep", "statevector", n, L, sweep_b, bw, args, label=f"statevector/k={k}", chunk=k)
        for g in ([1, 3] if quick else [1, 2, 3]):
            run_case(rows, "sweep", "lightcone", n, L, sweep_b, bw, args, label=f"lightcone/g={g}", group=g)
    print("speedups (section a):")
    summary(rows, n)
    if args.out:
        write_json(args, rows, bw)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
