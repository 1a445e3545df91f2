"""Where the training step's GPU time goes, kernel by kernel, from a jax.profiler trace.

  python experiments/trace_step.py [--variant graphs] [--env walker2d] [--steps 8] [--out bench_out/trace]
  python experiments/trace_step.py --from-events bench_out/trace/events.json.gz --steps 8   # re-read, no GPU

Builds one of bench_step_flags.py's variants (its XLA flags are not set here: run the script under
them), compiles three programs and traces one run of each: a chunk of --steps training steps, the
env step alone (--steps vectorised steps) and the 32 updates alone (--steps times). For each it
prints, per training step: the summed length of its kernels, GPU busy time (the union of kernel
intervals over all of the trace's lines, so overlapping kernels count once), kernels launched and
their median length, the kernel time by kind, then the largest kernels by total time. It writes the
summary as JSON, every kernel event (stream, name, start, length) as gzipped JSON, and each
program's optimised HLO, so that kernel names can be traced back to the jax code.

Tracing slows the launches down: on an H200 a chunk's traced wall time was 4.4x its untraced
one (BENCHMARKS.md), so only the kernels' own lengths, not the gaps between them, are read here
(whether tracing lengthens the kernels too is not measured). "Kernels" include the copies.
"""

from __future__ import annotations

import argparse
import bisect
import glob
import gzip
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_step_flags import VARIANTS, build  # noqa: E402  (experiments/, the script's own folder)


def gpu_events(trace_dir: str) -> list[dict]:
    """Kernel and copy events of every GPU plane in the trace (empty on a CPU)."""
    from jax.profiler import ProfileData

    files = glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True)
    if not files:
        raise RuntimeError(f"no xplane.pb under {trace_dir}")
    events = []
    for plane in ProfileData.from_file(files[0]).planes:
        if not plane.name.startswith("/device:GPU"):
            continue
        for line in plane.lines:
            # XLA's own lines ("XLA Modules", "XLA Ops", ...) repeat the stream's kernels by op.
            if not line.name.startswith("Stream"):
                continue
            for i, e in enumerate(line.events):
                event = {"stream": line.name, "name": e.name, "start_ns": float(e.start_ns), "dur_ns": float(e.duration_ns)}
                if i < 20:  # what the profiler records besides timings, for a few events per stream
                    event["stats"] = {str(k): str(v)[:300] for k, v in e.stats}
                events.append(event)
    return events


def busy_ns(events: list[dict]) -> float:
    """Length of the union of the events' intervals: time when at least one kernel ran."""
    total, end = 0.0, -float("inf")
    for s, d in sorted((e["start_ns"], e["dur_ns"]) for e in events):
        if s + d <= end:
            continue
        total += s + d - max(s, end)
        end = s + d
    return total


def d2h_waits_us(events: list[dict]) -> list[float]:
    """For each device-to-host copy, the time until the next event (kernel or copy) starts on any
    line after the copy ends: the host reading the copy back before it launches more work (in a
    trace, where launches are slower; work that started during the copy is not counted)."""
    starts = sorted(e["start_ns"] for e in events)
    waits = []
    for e in events:
        if e["name"] == "MemcpyD2H":
            end = e["start_ns"] + e["dur_ns"]
            following = bisect.bisect_left(starts, end)
            if following < len(starts):
                waits.append((starts[following] - end) / 1e3)
    return waits


def kind(name: str) -> str:
    """A kernel's kind, from the names XLA and the CUDA libraries give kernels."""
    if name.startswith("gemm_fusion") or name.startswith("triton"):
        return "Triton gemm"
    if any(k in name for k in ("potrf", "trsm", "xmma", "gemv", "gemm", "MakeBatchPointers", "cublas", "cusolver")):
        return "cuBLAS/cuSOLVER"
    if "memcpy" in name.lower() or "memset" in name.lower():
        return "copy/memset"
    if "_fusion" in name:  # e.g. loop_add_fusion_3, input_reduce_fusion: XLA's fusion kinds
        return name.split("_fusion")[0] + "_fusion"
    return "other"


def summarize(events: list[dict], per: int, top: int) -> dict:
    if not events:
        return {"kernels": 0}
    start = min(e["start_ns"] for e in events)
    wall = max(e["start_ns"] + e["dur_ns"] for e in events) - start
    by_name: dict[str, list[float]] = {}
    by_kind: dict[str, list[float]] = {}
    for e in events:
        by_name.setdefault(e["name"], []).append(e["dur_ns"])
        by_kind.setdefault(kind(e["name"]), []).append(e["dur_ns"])
    largest = sorted(by_name.items(), key=lambda kv: -sum(kv[1]))[:top]
    durations = sorted(e["dur_ns"] for e in events)
    waits = d2h_waits_us(events)
    return {
        # Under CUDA graphs the profiler gives graph nodes lines of their own: not streams.
        "kernels": len(events), "kernels_per_step": len(events) / per, "trace_lines": len({e["stream"] for e in events}),
        "traced_wall_ms_per_step": wall / per / 1e6, "busy_ms_per_step": busy_ns(events) / per / 1e6,
        "kernel_sum_ms_per_step": sum(durations) / per / 1e6,
        "busy_fraction": busy_ns(events) / wall if wall else 0.0,
        # A while loop of unknown length that stays on the host reads its predicate back at each trip.
        "d2h_copies_per_step": sum(e["name"] == "MemcpyD2H" for e in events) / per,
        "d2h_wait_ms_per_step": sum(waits) / per / 1e3,
        "d2h_wait_us_median": sorted(waits)[len(waits) // 2] if waits else 0.0,
        "kernel_us": {"median": durations[len(durations) // 2] / 1e3, "p90": durations[int(0.9 * len(durations))] / 1e3,
                      "mean": sum(durations) / len(durations) / 1e3},
        "by_kind": {k: {"count_per_step": len(d) / per, "total_ms_per_step": sum(d) / per / 1e6}
                    for k, d in sorted(by_kind.items(), key=lambda kv: -sum(kv[1]))},
        "largest": [{"name": n, "count_per_step": len(d) / per, "total_ms_per_step": sum(d) / per / 1e6,
                     "mean_us": sum(d) / len(d) / 1e3} for n, d in largest],
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", default="graphs", choices=sorted(VARIANTS))
    parser.add_argument("--env", default="walker2d", choices=["walker2d", "humanoid"])
    parser.add_argument("--steps", type=int, default=8, help="training steps per traced run")
    parser.add_argument("--top", type=int, default=8, help="kernel kinds and largest kernels to print per program")
    parser.add_argument("--out", default="bench_out/trace")
    parser.add_argument("--from-events", default="", help="summarise this events.json.gz of an earlier run instead")
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error("--steps must be at least 1")
    if args.from_events:
        with gzip.open(args.from_events, "rt") as f:
            events = json.load(f)
        report = {"programs": {name: summarize(e, args.steps, args.top) for name, e in events.items()}}
        print_report(f"{args.from_events}, {args.steps} steps per program", report, args.top)
        return 0

    import jax
    import jax.numpy as jnp

    from qdrl_jax import replay

    os.makedirs(args.out, exist_ok=True)
    config, options, trainer = build(args.variant, args.env, args.steps)
    state = jax.block_until_ready(jax.jit(trainer.init, compiler_options=options)(jax.random.PRNGKey(0)))
    key = jax.random.PRNGKey(1)
    batches = replay.sample(state.buffer, key, (args.steps, config.updates_per_step, config.batch_size))
    zeros = jnp.zeros((config.num_envs, trainer.env.action_size))

    def updates(sac_state, batches, key):  # the chunk's updates, without its env steps
        return jax.lax.scan(lambda s, b: (trainer.sac.update_many(s, b, key)[0], None), sac_state, batches)[0]

    def env_steps(env_state, actions):
        return trainer.env_steps(env_state, actions, args.steps)

    # Arguments, not closures, so that the batches do not become constants of the program.
    programs = {"chunk": (trainer.chunk, (state,)), "env": (env_steps, (state.env_state, zeros)),
                "updates": (updates, (state.sac, batches, key))}
    report = {"variant": args.variant, "env": args.env, "steps": args.steps, "device": jax.devices()[0].device_kind,
              "jax": jax.__version__, "xla_flags": os.environ.get("XLA_FLAGS", ""), "programs": {}}
    all_events = {}
    for name, (fn, fn_args) in programs.items():
        t0 = time.perf_counter()
        compiled = jax.jit(fn, compiler_options=options).lower(*fn_args).compile()
        print(f"{name}: compiled in {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
        with gzip.open(os.path.join(args.out, f"{name}_hlo.txt.gz"), "wt") as f:
            f.write(compiled.as_text())
        jax.block_until_ready(compiled(*fn_args))  # warm: the first run also builds the CUDA graphs
        trace_dir = tempfile.mkdtemp(prefix=f"trace_{name}_")
        t0 = time.perf_counter()
        with jax.profiler.trace(trace_dir):
            jax.block_until_ready(compiled(*fn_args))
        host_ms = (time.perf_counter() - t0) * 1e3
        events = gpu_events(trace_dir)
        all_events[name] = events
        report["programs"][name] = {"host_ms_under_trace": host_ms, **summarize(events, args.steps, args.top)}
        with open(os.path.join(args.out, "trace.json"), "w") as f:  # after every program, so a cut keeps it
            json.dump(report, f, indent=1)
    with gzip.open(os.path.join(args.out, "events.json.gz"), "wt") as f:
        json.dump(all_events, f)

    print_report(f"{args.variant}, {args.env}, {report['device']}", report, args.top)
    print(f"wrote {args.out}/trace.json, events.json.gz and the programs' HLO")
    return 0


def print_report(title: str, report: dict, top: int) -> None:
    print(f"{title}: per training step, i.e. a chunk's step, its env step alone, its updates alone")
    print(f"{'program':<8} {'kernel ms':>9} {'busy ms':>8} {'kernels':>8} {'median µs':>10} {'traced wall ms':>15} "
          f"{'D2H copies':>10} {'wait after them ms':>18}")
    for name, r in report["programs"].items():
        if not r.get("kernels"):
            print(f"{name:<8} no GPU kernels in the trace")
            continue
        print(f"{name:<8} {r['kernel_sum_ms_per_step']:>9.3f} {r['busy_ms_per_step']:>8.3f} {r['kernels_per_step']:>8.0f} "
              f"{r['kernel_us']['median']:>10.2f} {r['traced_wall_ms_per_step']:>15.3f} "
              f"{r.get('d2h_copies_per_step', float('nan')):>10.1f} {r.get('d2h_wait_ms_per_step', float('nan')):>18.3f}")
    for name, r in report["programs"].items():
        kinds = list(r.get("by_kind", {}).items())
        for k, v in kinds[:top]:
            print(f"  {name:<8} {v['total_ms_per_step']:>7.3f} ms {v['count_per_step']:>7.1f}x  {k}")
        if kinds[top:]:
            rest = [v for _, v in kinds[top:]]
            print(f"  {name:<8} {sum(v['total_ms_per_step'] for v in rest):>7.3f} ms "
                  f"{sum(v['count_per_step'] for v in rest):>7.1f}x  {len(rest)} other kinds")
    for name, r in report["programs"].items():
        for k in r.get("largest", []):
            print(f"  {name:<8} {k['total_ms_per_step']:>7.3f} ms {k['count_per_step']:>7.1f}x {k['mean_us']:>7.2f} µs  {k['name'][:80]}")


if __name__ == "__main__":
    raise SystemExit(main())
