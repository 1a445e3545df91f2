"""Aggregate env steps/s of S seeds in one vmapped program vs the same S runs one after another.

  python benchmarks/bench_sweep.py                       # walker2d classical, 8 seeds (GPU)
  python benchmarks/bench_sweep.py --quantum --seeds 8
  python benchmarks/bench_sweep.py --quick               # point task, CPU smoke run

Both sides run the same config and the same segment of --chunks chunks per host call (the
sequential side compiles it once and reuses it for every seed, as a fair best case for it).
Timings exclude compilation and the random prefill (init, whose time includes its own compile),
which are reported separately; one warm-up segment per side runs before timing. Prints a table
and writes JSON to --out (default bench_out/sweep-<env>-<kind>.json).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from qdrl_jax import cuda_graphs, sweep  # noqa: E402
from qdrl_jax.config import Config  # noqa: E402
from qdrl_jax.flags import Parser, output_file, positive_int  # noqa: E402
from qdrl_jax.precision import use_training_precision  # noqa: E402
from qdrl_jax.sac import default_hparams  # noqa: E402
from qdrl_jax.train import make_train, with_env_defaults  # noqa: E402
from qdrl_jax.validate import ConfigError, validate  # noqa: E402


def bench_sweep(config: Config, seeds: list[int], chunks: int, reps: int) -> dict:
    sw = sweep.make_sweep(config, {}, seeds, segment_chunks=chunks)
    t0 = time.perf_counter()
    state = jax.block_until_ready(sw.init(sw.train_keys, sw.hparams))
    init_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    segment = sw.segment.lower(state, jnp.int32(chunks)).compile()
    compile_s = time.perf_counter() - t0
    state, _ = segment(state, jnp.int32(chunks))  # warm-up
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    for _ in range(reps):
        state, out = segment(state, jnp.int32(chunks))
    jax.block_until_ready((state, out))
    seconds = time.perf_counter() - t0
    return _result("sweep (one program)", config, len(seeds), chunks * reps, seconds, compile_s, init_s)


def bench_sequential(config: Config, seeds: list[int], chunks: int, reps: int) -> dict:
    trainer = make_train(config)
    options = cuda_graphs.compiler_options()  # as make_sweep compiles the sweep's program
    init = jax.jit(trainer.init, compiler_options=options)
    segment_fn = jax.jit(sweep.segment_fn(trainer, chunks, masked=False), donate_argnums=0, compiler_options=options)
    compile_s = init_s = seconds = 0.0
    segment = None
    for seed in seeds:
        cfg = dataclasses.replace(config, seed=seed)
        t0 = time.perf_counter()
        state = jax.block_until_ready(init(jax.random.split(jax.random.PRNGKey(seed))[0], default_hparams(cfg)))
        init_s += time.perf_counter() - t0
        if segment is None:
            t0 = time.perf_counter()
            segment = segment_fn.lower(state, jnp.int32(chunks)).compile()
            compile_s = time.perf_counter() - t0
        state, _ = segment(state, jnp.int32(chunks))  # warm-up, as on the sweep side
        jax.block_until_ready(state)
        t0 = time.perf_counter()
        for _ in range(reps):
            state, out = segment(state, jnp.int32(chunks))
        jax.block_until_ready((state, out))
        seconds += time.perf_counter() - t0
        del state, out
    return _result("sequential single runs", config, len(seeds), chunks * reps, seconds, compile_s, init_s)


def _result(mode, config, members, chunks, seconds, compile_s, init_s) -> dict:
    steps = members * chunks * config.steps_per_chunk * config.num_envs
    return {"mode": mode, "members": members, "env_steps": steps, "train_s": seconds,
            "sps_total": steps / seconds, "sps_per_member": steps / seconds / members,
            "compile_s": compile_s, "init_s": init_s}


def main(argv=None) -> int:
    parser = Parser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="walker2d")
    parser.add_argument("--quantum", action="store_true")
    parser.add_argument("--seeds", type=positive_int, default=8)
    parser.add_argument("--chunks", type=positive_int, default=4, help="chunks per timed segment")
    parser.add_argument("--reps", type=positive_int, default=3, help="timed segments per side (after one warm-up)")
    parser.add_argument("--num-envs", type=positive_int, default=None)
    parser.add_argument("--buffer-size", type=positive_int, default=None, help="replay capacity per member")
    parser.add_argument("--quick", action="store_true", help="point task, 2 chunks, 1 timed segment: a CPU smoke test "
                                                                "(in place of --env, --chunks and --reps)")
    parser.add_argument("--out", type=output_file, default=None,
                        help="JSON path (default bench_out/sweep-<env>-<kind>.json)")
    args = parser.parse_args(argv)
    use_training_precision()  # the float32 matmul precision qdrl-sweep runs at
    overrides = {"env": "point" if args.quick else args.env, "quantum": args.quantum}
    if args.quick:
        args.chunks, args.reps = 2, 1
    for key in ("num_envs", "buffer_size"):
        if getattr(args, key) is not None:
            overrides[key] = getattr(args, key)
    try:
        config = with_env_defaults(Config(), overrides)
        # Enough budget for the timed and warm-up segments (the schedule only sizes the run).
        per_chunk = config.steps_per_chunk * config.num_envs
        config = dataclasses.replace(config, total_steps=config.learning_starts + (args.reps + 1) * args.chunks * per_chunk)
        validate(config)
    except (ConfigError, ValueError) as err:
        parser.error(str(err))
    seeds = list(range(args.seeds))
    device = jax.devices()[0].device_kind
    print(f"{config.env} {config.kind}, {args.seeds} seeds, {config.num_envs} envs x {config.steps_per_chunk} steps "
          f"x {config.updates_per_step} updates per chunk, batch {config.batch_size}, on {device}", flush=True)
    out = args.out or output_file(os.path.join("bench_out", f"sweep-{config.env}-{config.kind}.json"))
    print(f"\n{'mode':<24} {'members':>7} {'env steps':>11} {'train s':>8} {'sps total':>11} {'sps/member':>11} "
          f"{'compile s':>9} {'init s':>7}", flush=True)
    results, speedup = [], None
    # Each side is printed and saved as soon as it ends: a time limit that cuts the second
    # side (each compiles its own program) still leaves the first.
    for bench in (bench_sweep, bench_sequential):
        r = bench(config, seeds, args.chunks, args.reps)
        results.append(r)
        print(f"{r['mode']:<24} {r['members']:>7} {r['env_steps']:>11,} {r['train_s']:>8.2f} {r['sps_total']:>11,.0f} "
              f"{r['sps_per_member']:>11,.0f} {r['compile_s']:>9.1f} {r['init_s']:>7.1f}", flush=True)
        if len(results) == 2:
            speedup = results[0]["sps_total"] / results[1]["sps_total"]
            print(f"one program / sequential: {speedup:.2f}x aggregate env steps/s")
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        with open(out, "w") as f:
            json.dump({"device": device, "config": json.loads(config.to_json()), "seeds": args.seeds,
                       "chunks_per_segment": args.chunks, "timed_segments": args.reps, "results": results,
                       "speedup": speedup}, f, indent=2)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
