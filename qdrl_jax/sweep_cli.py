"""`qdrl-sweep` (`python -m qdrl_jax.sweep`): the host driver of a sweep's compiled program.

It runs ``segment_chunks`` chunks per call and between calls logs each member, prints a progress
line and runs the vmapped deterministic evaluation. Each member's directory ``members/<name>/``
is a regular run directory (config.json, params.json, metrics.jsonl, episodes.csv, tb/,
checkpoints/, policy.msgpack, policy_best.msgpack, summary.json), so a member can be reported,
evaluated or resumed like any run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np

from qdrl_jax import compile_cache, networks, sharding, stats
from qdrl_jax.checkpoint import policy_of
from qdrl_jax.cli import SUMMARY_KEYS, Interrupted, StopFlag, chunk_row, circuit_methods, interrupted, writable_dir
from qdrl_jax.flags import (Parser, UsageError, add_config_flags, add_runtime_flags, explicit_flags, positive_int,
                            prepare_runtime, refuse)
from qdrl_jax.config import VMAPPABLE, Config
from qdrl_jax.precision import precision_line, use_training_precision
from qdrl_jax.runlog import RunLog, json_safe
from qdrl_jax.sac import METRICS
from qdrl_jax.sweep import (Member, Sweep, SweepError, make_sweep, member_slice, plan, programs_keys, segment_length,
                            shardable_circuits)
from qdrl_jax.train import evaluates, with_env_defaults
from qdrl_jax.trained import holds_sweep
from qdrl_jax.validate import ConfigError, validate_given

PROG = "qdrl-sweep"
SUMMARY_METRICS = ("final_eval_return", "best_eval_return", "last3_eval_return", "avg_return", "max_return",
                   "episodes", "forward_velocity")


class _MemberLog:
    """Host-side record of one member: its RunLog and running totals for the summary."""

    def __init__(self, member: Member, run_dir: str):
        self.member, self.dir = member, run_dir
        self.log = RunLog(run_dir)
        self.episodes = 0
        self.return_sum = self.velocity_sum = 0.0
        self.last: dict = {}
        self.evals: list = []
        self.best = None  # (policy on the host, env steps, chunk, eval return) of the best evaluation
        self.diverged_at = None

    def add(self, row: dict, rows: list, params_finite: bool = True) -> None:
        self.episodes = row["episodes"]
        self.return_sum += sum(r[2] for r in rows)
        self.velocity_sum += sum(r[4] for r in rows)
        finite = params_finite and all(np.isfinite(row[k]) for k in METRICS)
        if self.diverged_at is None and not finite:
            self.diverged_at = row["chunk"]
        self.log.write(row, rows)
        self.last = row

    def summary(self) -> dict:
        n = max(self.episodes, 1)
        return {
            "name": self.member.name, "seed": self.member.seed, "config_index": self.member.config_index,
            "label": self.member.label, "hparams": self.member.swept, "dir": self.dir,
            "env_steps": self.last.get("env_steps", 0), "episodes": self.episodes,
            "avg_return": self.return_sum / n if self.episodes else float("nan"),
            "max_return": self.last.get("max_return", float("nan")),
            "forward_velocity": self.velocity_sum / n if self.episodes else float("nan"),
            **stats.eval_figures([e["eval_return"] for e in self.evals]),
            "best_eval_env_steps": self.best[1] if self.best else None,
            "evals": self.evals, "diverged_at_chunk": self.diverged_at,
        }


def run_sweep(config: Config, grid: dict | None = None, seeds=(0,), segment_chunks: int | None = None,
              checkpoints: bool = True, command: list | None = None, log=print, progress=None,
              sweep: Sweep | None = None, devices=None, program_cache: bool = False) -> dict:
    """Train the whole grid into config.out; returns the summary also written to summary.json.

    ``sweep``: a ``make_sweep`` result to use instead of building one
    from config, grid, seeds and segment_chunks. ``devices``: where the members run, sharded along
    the member axis (default: every local device that divides the member count evenly).
    ``program_cache`` (the CLI's default): on one device, load the compiled programs stored under
    their keys, or store them (compile_cache.py); off for callers that may have patched what the
    programs trace, which the keys cannot see.
    """
    progress = progress or (lambda line: print(line, file=sys.stderr, flush=True))
    out_dir = config.out or os.path.join("runs", f"sweep-{config.env}-{config.kind}-{time.strftime('%Y%m%d-%H%M%S')}")
    if holds_sweep(out_dir):
        raise SweepError(f"{out_dir} already holds a sweep; choose another --out")
    if os.path.exists(os.path.join(out_dir, "config.json")):
        raise SweepError(f"{out_dir} already holds a qdrl-train run; choose another --out")
    if sweep is None:  # plan validates every grid point, before anything is written
        config = shardable_circuits(config, len(plan(config, dict(grid or {}), list(seeds))), devices, log)
    try:
        writable_dir(out_dir)
    except UsageError as err:
        raise SweepError(str(err)) from None
    if sweep is None:
        try:
            sweep = make_sweep(dataclasses.replace(config, out=out_dir), grid, seeds, segment_chunks)
        except SweepError:
            if not os.listdir(out_dir):  # refused: leave no empty --out behind
                os.rmdir(out_dir)
            raise
    log(precision_line())
    config = dataclasses.replace(sweep.config, out=out_dir)
    grid = {k: list(dict.fromkeys(m.swept[k] for m in sweep.members)) for k in sweep.members[0].swept}
    seeds = list(dict.fromkeys(m.seed for m in sweep.members))
    members, trainer, m_count = sweep.members, sweep.trainer, len(sweep.members)
    logs = []
    for m in members:
        run_dir = os.path.join(out_dir, "members", m.name)
        os.makedirs(run_dir, exist_ok=True)
        with open(os.path.join(run_dir, "config.json"), "w") as f:
            f.write(dataclasses.replace(m.config, out=run_dir).to_json())
        logs.append(_MemberLog(m, run_dir))

    mesh = sharding.mesh_for(m_count, devices)
    eval_keys = sharding.shard_leading(sweep.eval_keys, mesh)
    init_args = sharding.shard_leading((sweep.train_keys, sweep.hparams), mesh)
    log(f"sweep {out_dir}: {config.env} {config.kind}, {m_count} members "
        f"({len(members) // len(seeds)} configs x {len(seeds)} seeds), {trainer.num_chunks} chunks in "
        f"{sweep.num_segments} segments of {sweep.segment_chunks} on {mesh.devices.size} device(s)")
    if config.quantum or config.quantum_critic:  # "auto" depends on the backend (and the devices): say what runs
        log("circuit simulator: " + circuit_methods(config))
    t_start = time.perf_counter()
    # On one device the programs are stored whole, as qdrl-train stores its own (compile_cache.py),
    # each under the key of what shapes it (sweep.programs_keys).
    names = ("init", "segment", "evaluation")
    loads = program_cache and mesh.devices.size == 1 and compile_cache.stores_programs(compile_cache.SWEEP_LOADING_BACKENDS)
    keys = programs_keys(sweep, list(mesh.devices.flat)) if loads else None
    stored = None
    if keys and compile_cache.has_programs(keys, names):
        log(f"loading compiled programs ({', '.join(names)}) ...")
        stored = compile_cache.load_programs(keys, names)
    if stored:
        compiled = stored[0]
    else:
        log(f"compiling init ({trainer.prefill_steps} random-action steps), segment ({sweep.segment_chunks} chunks x "
            f"{config.steps_per_chunk} steps x {config.num_envs} envs x {m_count} members) and evaluation ...")
        # The three programs compile side by side before init runs, the segment and the evaluation
        # on the state's shapes. Each compiles from when it is traced, while the next one traces
        # (XLA releases the GIL while it compiles): the wait is the slowest of them.
        compiles = compile_cache.SideBySide()
        with compile_cache.CacheHits() as hits:
            init = sweep.init.trace(*init_args)
            compiles.start("init", init.lower().compile)
            like = sharding.leading_shapes(init.out_info, mesh)
            compiles.start("segment", sweep.segment.lower(like, jnp.int32(sweep.segment_chunks)).compile)
            compiles.start("evaluation", sweep.evaluate.lower(like, eval_keys, jnp.int32(0)).compile)
            compiled = compiles.results()
        if keys:  # those compiled here, not loaded from jax's cache (CacheHits)
            compile_cache.save_programs(keys, {n: c for n, c in compiled.items() if n not in hits.names})
    segment, evaluate = compiled["segment"], compiled["evaluation"]
    compile_s = time.perf_counter() - t_start
    state = jax.block_until_ready(sharding.shard_leading(compiled["init"](*init_args), mesh))
    init_s = time.perf_counter() - t_start - compile_s
    log(f"{'loaded' if stored else 'compiled'} in {compile_s:.1f} s; init+prefill {init_s:.1f} s")
    counts = {"actor": networks.count_params(member_slice(state.sac.actor_params, 0)),
              "critic": networks.count_params(member_slice(state.sac.critic_params, 0))}
    for ml in logs:
        with open(os.path.join(ml.dir, "params.json"), "w") as f:
            json.dump(counts, f, indent=2)
    meta = {
        "config": json.loads(config.to_json()), "grid": grid,
        "seeds": [int(s) for s in seeds], "segment_chunks": sweep.segment_chunks, "num_chunks": trainer.num_chunks,
        "members": [{"name": m.name, "seed": m.seed, "config_index": m.config_index, "label": m.label,
                     "hparams": m.swept} for m in members],
        "params": counts, "command": command, "device": jax.devices()[0].device_kind,
        "num_devices": int(mesh.devices.size),
    }
    with open(os.path.join(out_dir, "sweep.json"), "w") as f:
        json.dump(meta, f, indent=2)

    per_chunk = config.steps_per_chunk * config.num_envs
    total_steps = trainer.prefill_steps * config.num_envs + trainer.num_chunks * per_chunk
    train_s = eval_s = 0.0
    stopped_at = None
    stop = (StopFlag("finishing the current segment and writing the members' checkpoints")
            if threading.current_thread() is threading.main_thread() else None)
    try:
        if stop is not None:
            stop.install()
        for seg in range(sweep.num_segments):
            start = seg * sweep.segment_chunks
            n_active = min(sweep.segment_chunks, trainer.num_chunks - start)
            t0 = time.perf_counter()
            state, outs = segment(state, jnp.int32(n_active))
            outs = jax.device_get(outs)
            dt = time.perf_counter() - t0
            train_s += dt
            end = start + n_active
            evals = None
            if evaluates(config, end, trainer.num_chunks):
                t0 = time.perf_counter()
                evals = jax.device_get(evaluate(state, eval_keys, jnp.int32(end)))
                eval_s += time.perf_counter() - t0
            sps = n_active * per_chunk / dt
            for i, ml in enumerate(logs):
                for j in range(n_active):
                    out = member_slice(member_slice(outs, i), j)
                    row, rows = chunk_row(out, start + j + 1, ml.episodes, config)
                    row.update(sps=sps, wall_s=time.perf_counter() - t_start)
                    if evals is not None and j == n_active - 1:
                        row["eval_return"] = float(np.mean(evals["return"][i]))
                        row["eval_forward_velocity"] = float(np.mean(evals["forward_velocity"][i]))
                        ml.evals.append({"chunk": end, "env_steps": row["env_steps"],
                                         "eval_return": row["eval_return"],
                                         "eval_returns": [float(r) for r in evals["return"][i]]})
                        if row["eval_return"] > (ml.best[3] if ml.best else -np.inf):
                            # Before the next segment's call, which donates the state's buffers.
                            ml.best = (policy_of(member_slice(state.sac, i)), row["env_steps"], end,
                                       row["eval_return"])
                    ml.add(row, rows, bool(out["params_finite"]))
            progress(_progress_line(seg, sweep, end, logs, total_steps, sps * m_count))
            if stop is not None and stop.requested and end < trainer.num_chunks:
                stopped_at = end
                break
    finally:
        if stop is not None:
            stop.uninstall()
        for ml in logs:
            ml.log.close()
    if stopped_at is not None:  # each member's logs and state as a qdrl-train run interrupted there leaves them
        save_members(state, logs, stopped_at, checkpoints, log)
        then = (f"each member continues alone with qdrl-train --resume --out {out_dir}/members/<name>" if checkpoints
                else "without checkpoints (--no-checkpoints) no member can resume; their policy files are written")
        raise Interrupted(f"stopped after chunk {stopped_at} of {trainer.num_chunks}; {then}")

    member_summaries = [ml.summary() for ml in logs]
    for ml, ms in zip(logs, member_summaries):  # each member's, as qdrl-train writes a run's
        with open(os.path.join(ml.dir, "summary.json"), "w") as f:
            json.dump(json_safe({k: len(ms["evals"]) if k == "evaluations" else ms.get(k) for k in SUMMARY_KEYS}),
                      f, indent=2)
    summary = {
        "members": member_summaries,
        "configs": aggregate(member_summaries),
        "env_steps_per_member": member_summaries[0]["env_steps"],
        "init_s": init_s, "compile_s": compile_s, "programs_loaded": bool(stored), "train_s": train_s, "eval_s": eval_s,
        "sps_total": m_count * trainer.num_chunks * per_chunk / max(train_s, 1e-9),
        "device": meta["device"],
    }
    with open(os.path.join(out_dir, "summary.json"), "w") as f:
        json.dump(json_safe(summary), f, indent=2)
    for ml in logs:
        if ml.diverged_at is not None:
            log(f"warning: member {ml.member.name} had non-finite losses or parameters from chunk {ml.diverged_at}")
    log(format_table(summary))
    save_members(state, logs, trainer.num_chunks, checkpoints, log)
    return summary


def save_members(state, logs, step: int, checkpoints: bool, log) -> None:
    """Into each member's run dir, after the logs so that a failed save loses no results: its
    policy.msgpack and policy_best.msgpack (the evaluated actor's params, observation statistics;
    written even without checkpoints, and enough to render or evaluate the member on another
    machine) and, with `checkpoints`, its final TrainState, restorable like a train run's."""
    from qdrl_jax.checkpoint import Checkpointer, save_policy

    for i, ml in enumerate(logs):
        member = member_slice(state, i)  # once per member: it slices the replay buffer too
        try:
            last = ml.evals[-1] if ml.evals else {}
            save_policy(ml.dir, member.sac, int(member.env_steps), step,
                        eval_return=last["eval_return"] if last.get("chunk") == step else float("nan"))
            if ml.best is not None:
                save_policy(ml.dir, *ml.best[:3], which="best", eval_return=ml.best[3])
        except Exception as err:  # noqa: BLE001 - the training results are already on disk
            log(f"warning: no policy file for member {ml.member.name}: {type(err).__name__}: {err}")
        if not checkpoints:
            continue
        try:
            ckpt = Checkpointer(os.path.join(ml.dir, "checkpoints"))
            try:
                ckpt.save(step, member)
                ckpt.wait()
            finally:
                ckpt.close(raise_errors=False)
        except Exception as err:  # noqa: BLE001
            log(f"warning: no checkpoint for member {ml.member.name}: {type(err).__name__}: {err}")


def aggregate(member_summaries: list[dict]) -> list[dict]:
    """Per grid point, across its seeds: mean, IQM and 95% bootstrap CIs of each summary metric."""
    groups: dict[int, list] = {}
    for s in member_summaries:
        groups.setdefault(s["config_index"], []).append(s)
    result = []
    for index, group in sorted(groups.items()):
        entry = {"config_index": index, "label": group[0]["label"], "hparams": group[0]["hparams"],
                 "seeds": [s["seed"] for s in group]}
        for metric in SUMMARY_METRICS:
            entry[metric] = stats.summarize([s[metric] for s in group])
        result.append(entry)
    return result


def format_table(summary: dict) -> str:
    lines = [f"{'config':<32} {'seeds':>5} {'final eval (mean [95% CI])':>30} {'IQM':>9} {'best eval':>9} "
             f"{'last 3':>9} {'avg return':>10} {'max return':>10} {'episodes':>9}"]
    for c in summary["configs"]:
        ev = c["final_eval_return"]
        lines.append(f"{c['label'][:32]:<32} {ev['n']:>5} {ev['mean']:>10.1f} [{ev['mean_ci'][0]:>8.1f}, "
                     f"{ev['mean_ci'][1]:>8.1f}] {ev['iqm']:>9.1f} {c['best_eval_return']['mean']:>9.1f} "
                     f"{c['last3_eval_return']['mean']:>9.1f} {c['avg_return']['mean']:>10.1f} "
                     f"{c['max_return']['mean']:>10.1f} {c['episodes']['mean']:>9.0f}")
    lines.append(f"{summary['sps_total']:,.0f} env steps/s over all members (compile {summary['compile_s']:.0f} s, "
                 f"train {summary['train_s']:.0f} s, eval {summary['eval_s']:.0f} s)")
    return "\n".join(lines)


def _progress_line(seg, sweep, end, logs, total_steps, sps_total) -> str:
    steps = logs[0].last.get("env_steps", 0)
    per_sps = sps_total / len(logs)
    eta = (total_steps - steps) / per_sps if per_sps > 0 else float("inf")
    by_config: dict[str, list] = {}
    for ml in logs:
        by_config.setdefault(ml.member.label, []).append(ml)
    parts = []
    for label, group in by_config.items():
        avgs = [v for v in (ml.last.get("avg_return", np.nan) for ml in group) if np.isfinite(v)]
        avg = np.mean(avgs) if avgs else np.nan
        ev = [ml.evals[-1]["eval_return"] for ml in group if ml.evals and ml.evals[-1]["chunk"] == end]
        parts.append(f"{label}: train {avg:.1f}" + (f" eval {np.mean(ev):.1f}" if ev else ""))
    return (f"[segment {seg + 1}/{sweep.num_segments}] chunk {end}/{sweep.trainer.num_chunks} | "
            f"{steps:,}/{total_steps:,} steps per member | {sps_total:,.0f} sps total | "
            f"ETA {_duration(eta)} | " + "; ".join(parts))


def _duration(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "--:--"
    m, s = divmod(int(seconds), 60)
    return f"{m // 60}:{m % 60:02d}:{s:02d}"


# -- command line -----------------------------------------------------------------------------
def build_parser(prog: str = PROG) -> argparse.ArgumentParser:
    parser = Parser(
        prog=prog,
        description="Train S seeds x H hyper-parameter settings of classical or quantum SAC as one compiled "
                    "program. Vmappable fields (" + ", ".join(VMAPPABLE) + ") take comma lists; their "
                    "cartesian product is the grid. Other flags are those of qdrl-train.",
    )
    add_config_flags(parser, lists=VMAPPABLE, out_default="runs/sweep-<env>-<kind>-<time>")
    parser.add_argument("--seeds", default="5", help="number of seeds (from --seed on) or a comma list (default: 5)")
    parser.add_argument("--segment-chunks", type=positive_int, default=None,
                        help="chunks per compiled call; the host logs between calls (default: --eval-every, "
                             "else about 20 segments per run)")
    parser.add_argument("--devices", type=positive_int, default=None,
                        help="use the first N local devices, members sharded over them (default: all that "
                             "divide the member count)")
    parser.add_argument("--checkpoints", action=argparse.BooleanOptionalAction, default=True,
                        help="save each member's final training state (default: True; policy.msgpack, "
                             "the policy alone, is written either way)")
    add_runtime_flags(parser)
    return parser


def parse_args(argv=None, prog: str = PROG) -> tuple[Config, dict, list[int], argparse.Namespace]:
    """(base config, grid of vmappable lists, seeds, args); the base config holds each list's first
    value. SweepError for what the flags alone decide the sweep would refuse, every grid point
    validated (`plan`). `prog` names the command in argparse's refusals (a script that runs
    sweeps, say)."""
    args = build_parser(prog).parse_args(argv)
    overrides, grid = explicit_flags(args), {}
    for name in VMAPPABLE:
        if name in overrides:
            values = overrides[name]
            if len(values) > 1:
                grid[name] = values
            overrides[name] = values[0]
    if overrides.get("out") == "":
        raise SweepError("--out is empty; give a directory (without --out, sweeps go under runs/)")
    if "," in args.seeds and args.seed is not None:
        raise SweepError(f"--seed sets the first of --seeds N; with the list --seeds {args.seeds}, drop --seed")
    base = args.seed or 0
    try:
        seeds = [int(s) for s in args.seeds.split(",")] if "," in args.seeds else list(range(base, base + int(args.seeds)))
    except ValueError:
        raise SweepError(f"--seeds {args.seeds}: give a count or a comma list of integers") from None
    if not seeds:
        raise SweepError(f"--seeds {args.seeds}: give a positive count or a comma list of integers")
    config = with_env_defaults(Config(), overrides)
    try:
        validate_given(config, overrides)
    except ConfigError as err:
        raise SweepError(str(err)) from None
    plan(config, grid, seeds)  # validates each grid point: the schedule's counts are positive
    segment_length(config, args.segment_chunks)
    if args.devices and len(jax.devices()) < args.devices:
        raise SweepError(f"--devices {args.devices}: jax sees {len(jax.devices())} {jax.default_backend()} "
                         "device(s) here")
    return config, grid, seeds, args


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        config, grid, seeds, args = parse_args(argv)
        prepare_runtime(args)
        use_training_precision()
        run_sweep(config, grid, seeds, args.segment_chunks, args.checkpoints,
                  command=[PROG, *argv], devices=jax.devices()[:args.devices] if args.devices else None,
                  program_cache=not getattr(args, "no_compile_cache", False))
    except SweepError as err:
        return refuse(PROG, err)
    except (Interrupted, KeyboardInterrupt) as err:
        return interrupted(err)
    return 0
