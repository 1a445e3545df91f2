"""How XLA's command-buffer scheduling changes the training step's time.

  python experiments/bench_step_flags.py [--variants base,graphs,...] [--steps 64] [--repeats 3]

XLA runs a GPU program's kernels as CUDA graphs ("command buffers"). By default (scheduling
mode LHS) each command waits for the one before it, so independent kernels never overlap; mode
CONCURRENT builds the graph from the kernels' buffer dependencies instead (qdrl_jax/graphs.py).
Each variant runs in its own process (XLA_FLAGS is read once, at start-up), compiles one chunk
of training steps at brax's notebook config (128 envs, batch 128, 32 updates per step) and
times it (--env humanoid: its own defaults). Three results are compared bit for bit, with a
rerun in the same process and with the first variant of the same actor: the params after one
chunk, after 32 updates alone on fixed batches, and the observations after 8 env steps alone.
--no-bits skips those comparisons and their two compiles, for timing alone.
Variants that change the physics program (graphs-unrolled-solver, graphs-inline-cholesky,
graphs-unrolled-substeps: equal to f32 rounding only; graphs-ls3, graphs-no-reset), graphs-overlap
(updates on one env step staler data), graphs-merged-critics (the same function, another initial
draw of the critics; tests/test_sac.py checks the update from one converted state) and graphs-all
(the overlap, the merged critics and the unrolled substeps) differ from the first variant by design.
Every variant starts from MJX's own step (solver_loop "while", cholesky "library", substeps "scan"),
not from the trainer's walker2d defaults, which are graphs-fixed-inline's since 2026-12-22.
Prints a table and writes JSON; each variant's log (and with --save-hlo its chunk's HLO) goes to --log-dir.
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import subprocess
import sys
import tempfile
import time

CONCURRENT = "--xla_gpu_command_buffer_scheduling_mode=CONCURRENT"
WHILE_GRAPHS = "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"
UNROLL_GRAPHS = "--xla_gpu_command_buffer_unroll_loops=true"

# name: (XLA flags, Config overrides[, envs.make options]). gpu_graphs=False leaves the flags alone
# in charge; "graphs" variants are the product's path: qdrl_jax.graphs' options, passed to jax.jit.
OFF = {"gpu_graphs": False}
VARIANTS = {
    "base": ("", OFF),
    "graphs": ("", {"gpu_graphs": True}),
    "conc-while-unroll": (f"{CONCURRENT} {WHILE_GRAPHS} {UNROLL_GRAPHS}", OFF),
    "q-base": ("", {**OFF, "quantum": True}),
    "q-graphs": ("", {"gpu_graphs": True, "quantum": True}),
    # Split-K gemms add a reduction kernel each; without them the step took 13% longer (H200, BENCHMARKS.md).
    # (jaxlib 0.11.2 knows neither --xla_gpu_experimental_enable_split_k_rewrite nor
    # --xla_gpu_enable_split_k_autotuning, though its binary holds both names.)
    "graphs-split-k-1": ("--xla_gpu_experimental_force_split_k=1", {"gpu_graphs": True}),
    # brax's update order: the actor steps against the critics from before the critic step.
    "graphs-brax-order": ("", {"gpu_graphs": True, "actor_uses_updated_critics": False}),
    # Each step's updates learn from the replay as it was before that step's env step, so the env
    # step (~2.5 ms of GPU-busy time per step) and the 32 updates (~3.1 ms) may run side by side.
    "graphs-overlap": ("", {"gpu_graphs": True, "overlap_env_step": True}),
    "q-graphs-brax-order": ("", {"gpu_graphs": True, "quantum": True, "actor_uses_updated_critics": False}),
    "conc": (CONCURRENT, OFF),
    "regions": ("--xla_gpu_command_buffer_scheduling_mode=CONCURRENT_REGIONS", OFF),
    "conc-while": (f"{CONCURRENT} {WHILE_GRAPHS}", OFF),
    # The env's share: 3 line-search steps instead of 4 (near the XML's 50 on the CPU, not equal), and
    # no auto-reset at all (meant as a bound on the reset's cost; not a usable setting). On an H200
    # both made the step 24% longer, unexplained (BENCHMARKS.md).
    "graphs-ls3": ("", {"gpu_graphs": True}, {"ls_iterations": 3}),
    "graphs-no-reset": ("", {"gpu_graphs": True}, {"auto_reset": "off"}),
    # MJX's Newton while loop as a loop of fixed length (same physics), and inlined with each trip's
    # line search. The env step's ~500 copy kernels (trace_step.py) are its loops' carried buffers,
    # 6 per line-search trip and 2 per Newton trip (hlo_kernels.py on the saved HLO).
    "graphs-fixed-solver": ("", {"gpu_graphs": True}, {"solver_loop": "fixed"}),
    "graphs-unrolled-solver": ("", {"gpu_graphs": True}, {"solver_loop": "unrolled"}),
    # MJX's 28 Cholesky factorisations per walker2d step written out as scalar arithmetic: no
    # cuSOLVER call (196 kernels, 0.378 ms per env step in the H200's trace; qdrl_jax/cholesky.py).
    # With MJX's Newton while loop, under the graphs its init stopped with an XLA INTERNAL error on
    # an H100 (BENCHMARKS.md), so validate refuses the combination; this entry stays to reproduce it.
    "graphs-inline-cholesky": ("", {"gpu_graphs": True}, {"cholesky": "inline"}),
    "graphs-unrolled-inline": ("", {"gpu_graphs": True}, {"solver_loop": "unrolled", "cholesky": "inline"}),
    # Under the library Cholesky MJX's Newton loop stays on the host (XLA cannot record cuSOLVER's
    # potrf nor cuBLAS's triangular solve into a graph), reading its predicate back and waiting for
    # it at each trip: 20 device-to-host copies per env step in the H200's trace (trace_step.py).
    # Inline, the loop records, but as a while node inside the loops the graphs unroll: the XLA
    # error. With the Newton loop of fixed length, or no loop left in the env step, nothing stops
    # the env step from becoming graph nodes.
    "graphs-fixed-inline": ("", {"gpu_graphs": True}, {"solver_loop": "fixed", "cholesky": "inline"}),
    "q-graphs-fixed-inline": ("", {"gpu_graphs": True, "quantum": True}, {"solver_loop": "fixed", "cholesky": "inline"}),
    "graphs-loopfree-inline": ("", {"gpu_graphs": True},
                               {"solver_loop": "unrolled", "cholesky": "inline", "substeps": "unrolled"}),
    "graphs-all-fixed-inline": ("", {"gpu_graphs": True, "overlap_env_step": True, "merged_twin_critics": True},
                                {"solver_loop": "fixed", "cholesky": "inline", "substeps": "unrolled"}),
    # brax's 4 substeps per env step written out instead of scanned: the saved H200 HLO has 15 copies
    # in each substep trip, 60 per env step (hlo_kernels.py), and XLA may then fuse across substeps.
    "graphs-unrolled-substeps": ("", {"gpu_graphs": True}, {"substeps": "unrolled"}),
    # The twin critics' first layer stored as XLA's merged gemm reads it: no weight transpose in
    # each update's chain (2 of its 33 kernels in the saved H200 HLO; the same function).
    "graphs-merged-critics": ("", {"gpu_graphs": True, "merged_twin_critics": True}),
    # The step options that ran under the graphs, together (as all_brax ran them against brax).
    "graphs-all": ("", {"gpu_graphs": True, "overlap_env_step": True, "merged_twin_critics": True},
                   {"substeps": "unrolled"}),
}

FAIL_ON_GPU = ("graphs-inline-cholesky",)  # the XLA error above

PARTS = ("chunk", "updates", "env")


def env_options(name: str) -> dict:
    """The variant's envs.make options (none when its entry has two elements)."""
    return VARIANTS[name][2] if len(VARIANTS[name]) > 2 else {}
SMALL_REPLAY = dict(buffer_size=20_000, learning_starts=1024)  # the update's work does not depend on either


def build(name: str, env_name: str, steps: int):
    """(config, jit compiler options, trainer) of a variant, its XLA flags aside (read at start-up)."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from bench_sac import BRAX_CONFIG, env_options_for_ours, split_env_options  # (experiments/, the script's own folder)
    from qdrl_jax import envs, graphs, train
    from qdrl_jax.config import Config

    # walker2d: brax's notebook config; other envs: their defaults. A small replay for both.
    settings = {**BRAX_CONFIG, **SMALL_REPLAY} if env_name == "walker2d" else SMALL_REPLAY
    step_options, other_options = split_env_options(env_options(name))  # env_loops' "auto" reads the first
    # Every variant starts from MJX's own step, whatever the trainer's per-env defaults, so that a
    # variant's name means the same program in every table (walker2d's defaults since 2026-12-22:
    # graphs-fixed-inline).
    mjx_step = {option: choices[0] for option, choices in envs.STEP_CHOICES.items()}
    config = train.with_env_defaults(Config(), {"env": env_name, "steps_per_chunk": steps, "total_steps": 10**9,
                                                **settings, **VARIANTS[name][1], **mjx_step, **step_options})
    with env_options_for_ours(other_options):  # make_train builds its envs
        trainer = train.make_train(config)
    return config, graphs.compiler_options(config.gpu_graphs), trainer


def child(name: str, env_name: str, steps: int, repeats: int, params_file: str, hlo_prefix: str,
          bits: bool = True) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from qdrl_jax import networks, replay

    config, options, trainer = build(name, env_name, steps)
    t0 = time.perf_counter()
    state = jax.block_until_ready(jax.jit(trainer.init, compiler_options=options)(jax.random.PRNGKey(0)))
    print(f"init and prefill {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)  # where a cut came
    t0 = time.perf_counter()
    chunk = jax.jit(trainer.chunk, compiler_options=options).lower(state).compile()
    compile_s = time.perf_counter() - t0
    print(f"chunk compiled in {compile_s:.1f} s", file=sys.stderr, flush=True)
    if hlo_prefix:  # --save-hlo, for hlo_kernels.py where a variant surprises
        with gzip.open(f"{hlo_prefix}_hlo.txt.gz", "wt") as f:
            f.write(chunk.as_text())
    first, _ = jax.block_until_ready(chunk(state))
    key = jax.random.PRNGKey(1)
    batches = replay.sample(state.buffer, key, (config.updates_per_step, config.batch_size))
    updates = jax.jit(lambda s: trainer.sac.update_many(s, batches, key)[0], compiler_options=options)
    env_steps = jax.jit(lambda e: trainer.env_steps(e, jnp.zeros((config.num_envs, trainer.env.action_size)), 8),
                        compiler_options=options)

    def params(s):
        critics = networks.twin_from_merged(s.critic_params) if config.merged_twin_critics else s.critic_params
        return [np.asarray(x) for x in jax.tree_util.tree_leaves((s.actor_params, critics))]

    results = {  # part: (first run, rerun); --no-bits skips the two extra compiles
        "chunk": (params(first.sac), params(chunk(state)[0].sac)),
        "updates": (params(updates(state.sac)), params(updates(state.sac))),
        "env": ([np.asarray(env_steps(state.env_state).obs)], [np.asarray(env_steps(state.env_state).obs)]),
    } if bits else {}
    times, s = [], first
    for _ in range(repeats):
        t = time.perf_counter()
        s, out = chunk(s)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t)
    rerun_diff = {}
    for part, (run, rerun) in results.items():
        np.savez(f"{params_file}.{part}.npz", *run)
        rerun_diff[part] = max(float(np.max(np.abs(a - b))) for a, b in zip(run, rerun))
    step_s = float(np.median(times)) / steps
    stats = jax.devices()[0].memory_stats() or {}
    return {"variant": name, "env": env_name, "flags": VARIANTS[name][0], "overrides": VARIANTS[name][1],
            "env_options": env_options(name), "step_ms": step_s * 1e3,
            "sps": config.num_envs / step_s, "compile_s": compile_s, "times_s": times,
            "rerun_max_abs_diff": rerun_diff, "peak_gib": stats.get("peak_bytes_in_use", 0) / 2**30, "device": jax.devices()[0].device_kind,
            "jax": jax.__version__}


def max_abs_diff(file_a: str, file_b: str) -> float:
    import numpy as np

    a, b = np.load(file_a), np.load(file_b)
    return max(float(np.max(np.abs(a[k] - b[k]))) for k in a.files)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", default=",".join(v for v in VARIANTS if v not in FAIL_ON_GPU),
                        help=f"from: {', '.join(VARIANTS)} (default: all but {', '.join(FAIL_ON_GPU)})")
    parser.add_argument("--env", default="walker2d", choices=["walker2d", "humanoid"],
                        help="walker2d at brax's notebook config; humanoid at its defaults (20k replay for both)")
    parser.add_argument("--steps", type=int, default=64, help="training steps per timed chunk")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--timeout", type=float, default=150, help="seconds per variant")
    parser.add_argument("--no-bits", action="store_true",
                        help="time only: skip the rerun and cross-variant comparisons (two compiles less per variant)")
    parser.add_argument("--save-hlo", action="store_true",
                        help="also write each variant's compiled chunk HLO, gzipped, beside its log")
    parser.add_argument("--log-dir", default="", help="where each variant's stderr log (and HLO) goes (default: --out's folder)")
    parser.add_argument("--out", default="bench_out/step_flags.json")
    parser.add_argument("--child", default="", help=argparse.SUPPRESS)
    parser.add_argument("--params-file", default="", help=argparse.SUPPRESS)
    parser.add_argument("--hlo-prefix", default="", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print("ROW " + json.dumps(child(args.child, args.env, args.steps, args.repeats, args.params_file,
                                           args.hlo_prefix, not args.no_bits)), flush=True)
        return 0
    names = [n for n in args.variants.split(",") if n]
    unknown = sorted(set(names) - set(VARIANTS))
    if unknown:
        parser.error(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    out_dir = os.path.dirname(os.path.abspath(args.out))
    log_dir = args.log_dir or out_dir
    os.makedirs(log_dir, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix="step_flags_")
    rows, first_of_actor = [], {}
    for name in names:
        flags, overrides = VARIANTS[name][:2]
        env = {**os.environ, "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} {flags}".strip()}
        params_file = os.path.join(tmp, name)
        cmd = [sys.executable, os.path.abspath(__file__), "--child", name, "--env", args.env, "--steps", str(args.steps),
               "--repeats", str(args.repeats), "--params-file", params_file] + ["--no-bits"] * args.no_bits
        log = os.path.join(log_dir, f"step_flags_{args.env}_{name}.log")
        cmd += ["--hlo-prefix", log[:-len(".log")]] * args.save_hlo
        t0 = time.perf_counter()
        try:
            with open(log, "w") as f:
                proc = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=f, text=True, timeout=args.timeout)
            lines = [line for line in proc.stdout.splitlines() if line.startswith("ROW ")]
            row = json.loads(lines[-1][4:]) if lines else {"variant": name, "error": f"exit {proc.returncode}, see {log}"}
        except subprocess.TimeoutExpired:
            row = {"variant": name, "error": f"cut at {args.timeout:.0f} s"}
        row["wall_s"] = time.perf_counter() - t0
        if "step_ms" in row:
            ref = first_of_actor.setdefault(bool(overrides.get("quantum")), name)
            if ref != name and row["rerun_max_abs_diff"]:
                row["vs"] = ref
                row["vs_max_abs_diff"] = {part: max_abs_diff(f"{params_file}.{part}.npz", os.path.join(tmp, f"{ref}.{part}.npz"))
                                          for part in PARTS}
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "times_s"}), flush=True)
        with open(args.out, "w") as f:  # after every variant, so a time limit keeps what finished
            json.dump({"rows": rows}, f, indent=1)
    base = next((r for r in rows if "step_ms" in r), None)
    width = max([20] + [len(r["variant"]) for r in rows])
    print(f"\n{'variant':<{width}} {'ms/step':>9} {'env steps/s':>12} {'vs first':>9} {'compile s':>10} {'peak GiB':>9}"
          "  max |diff| (chunk, updates, env): rerun; first variant of the actor")
    for r in rows:
        if "step_ms" not in r:
            print(f"{r['variant']:<{width}} {r['error']}")
            continue
        diffs = lambda d: ", ".join(f"{d[p]:.1e}" if d[p] else "0" for p in PARTS) if d else "-"  # noqa: E731
        versus = f"; {diffs(r['vs_max_abs_diff'])} vs {r['vs']}" if "vs" in r else ""
        print(f"{r['variant']:<{width}} {r['step_ms']:>9.3f} {r['sps']:>12,.0f} {r['sps'] / base['sps']:>8.2f}x "
              f"{r['compile_s']:>10.1f} {r['peak_gib']:>9.2f}  {diffs(r['rerun_max_abs_diff'])}{versus}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
