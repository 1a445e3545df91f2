"""`qdrl-train` (`python -m qdrl_jax.train`): flags, run directory, the host loop over compiled chunks, resume."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
import threading
import time

import jax
import numpy as np

from qdrl_jax import compile_cache, cuda_graphs, networks
from qdrl_jax.checkpoint import (POLICY_FILES, CheckpointError, Checkpointer, error_reason, policy_info, policy_of,
                                 save_policy)
from qdrl_jax.config import Config
from qdrl_jax.flags import (Parser, UsageError, add_config_flags, add_runtime_flags, explicit_flags,
                            file_in_the_way, prepare_runtime, refuse)
from qdrl_jax.precision import precision_line, use_training_precision
from qdrl_jax.runlog import Phases, Progress, RunLog, completed_episodes, json_safe, read_jsonl, rewrite
from qdrl_jax.sac import METRICS, resolve_qubits
from qdrl_jax.stats import eval_figures
from qdrl_jax.train import evaluates, evaluation_count, make_train, with_env_defaults
from qdrl_jax.trained import holds_sweep, load_config
from qdrl_jax.validate import ConfigError, circuit_method, named_circuit_qubits, validate, validate_given


class NonFiniteError(FloatingPointError):
    """Training produced NaN/inf: the run stops, its last good checkpoint stays loadable."""


class Interrupted(Exception):
    """Ctrl-C: the current chunk finished and a checkpoint was written."""


def interrupted(err: BaseException) -> int:
    """The exit of a Ctrl-C: what was kept (Interrupted), else none, as before training started
    (tracing, compiling) or after a second Ctrl-C (KeyboardInterrupt)."""
    print(f"interrupted: {err}" if isinstance(err, Interrupted) else "interrupted", file=sys.stderr)
    return 130


# summary.json: the run's end, its evaluations' three figures and where the best one came from.
SUMMARY_KEYS = ("env_steps", "episodes", "evaluations", "final_eval_return", "best_eval_return",
                "best_eval_env_steps", "last3_eval_return")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="qdrl-train", description="Train classical or quantum SAC on an MJX environment.")
    add_config_flags(parser)
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its newest checkpoint that restores (default: False)")
    add_runtime_flags(parser)
    return parser


# -- the run ----------------------------------------------------------------------------------
def default_run_dir(config: Config) -> str:
    return os.path.join("runs", f"{config.env}-{config.kind}-{config.seed}-{time.strftime('%Y%m%d-%H%M%S')}")


def circuit_methods(config: Config) -> str:
    """The simulator each circuit runs, as quantum.select_method resolves "auto" here."""
    parts = [f"{role} {circuit_method(config, n)}" for role, n in named_circuit_qubits(config)]
    return ", ".join(parts) + (" (auto)" if config.circuit_method == "auto" else "")


def param_counts(sac_state) -> dict:
    return {"actor": networks.count_params(sac_state.actor_params),
            "critic": networks.count_params(sac_state.critic_params)}


def run_holding(path: str) -> str | None:
    """The run directory (a config.json beside checkpoints/) that `path` lies inside, if any: a run
    written there could be moved aside or pruned with its holder's checkpoints."""
    parent = os.path.dirname(os.path.abspath(path))
    while parent != os.path.dirname(parent):
        if os.path.isfile(os.path.join(parent, "config.json")) and os.path.isdir(os.path.join(parent, "checkpoints")):
            return parent
        parent = os.path.dirname(parent)
    return None


def writable_dir(path: str, flag: str = "--out") -> None:
    """Create `path` and check that files can be written there, before anything compiles."""
    if (blocker := file_in_the_way(path)) == os.path.abspath(path):
        raise UsageError(f"{flag} {path} is a file; give a directory")
    if blocker is not None:
        raise UsageError(f"{flag} {path}: {blocker} is a file, not a directory")
    probe = os.path.join(path, f".write-check-{os.getpid()}")
    try:
        os.makedirs(path, exist_ok=True)
        with open(probe, "w") as f:
            f.write("ok")
        os.remove(probe)
    except OSError as err:
        raise UsageError(f"{flag} {path}: cannot write there ({err.strerror or err})") from None


def chunk_row(out: dict, chunk: int, episodes_before: int, config: Config) -> tuple[dict, list]:
    """One metrics.jsonl row and the episodes.csv rows of a chunk's (host) outputs."""
    steps_before = int(out["env_steps"]) - config.steps_per_chunk * config.num_envs
    rows = completed_episodes(out["episodes"], steps_before, episodes_before)
    returns = np.array([r[2] for r in rows])
    nan = float("nan")
    row = {
        "chunk": chunk, "env_steps": int(out["env_steps"]), "episodes": episodes_before + len(rows),
        "chunk_episodes": len(rows),
        "avg_return": float(returns.mean()) if rows else nan,
        "chunk_max_return": float(returns.max()) if rows else nan,
        "max_return": float(out["best_return"]),
        "avg_length": float(np.mean([r[3] for r in rows])) if rows else nan,
        "forward_velocity": float(np.mean([r[4] for r in rows])) if rows else nan,
        "nonfinite_resets": int(out["nonfinite_resets"]),
        **{k: float(out["losses"][k]) for k in METRICS},
    }
    return row, rows


def restore_newest(checkpoints: Checkpointer, like, log=print):
    """The newest checkpoint that restores, of at least one (run refuses a resume without any before
    tracing). Those newer than it, which do not, are moved aside as <step>.damaged (never deleted; a
    resumed run writes those steps anew), each named in one line. Where none restores, nothing is
    moved and the resume is refused."""
    steps = sorted(checkpoints.all_steps(), reverse=True)
    where = checkpoints.directory
    failed = []
    for step in steps:
        try:
            state = checkpoints.restore(step, like)
        except Exception as err:  # noqa: BLE001 - orbax raises many types for unreadable or mismatched data
            failed.append((step, error_reason(err, width=120)))
            continue
        for bad, reason in failed:
            try:
                moved = os.path.basename(checkpoints.move_aside(bad))
            except OSError as err:
                raise UsageError(f"--resume: checkpoint {bad} in {where} cannot be restored ({reason}) nor moved "
                                 f"aside ({err.strerror or err})") from None
            log(f"warning: checkpoint {bad} in {where} cannot be restored ({reason}); moved aside as {moved}; "
                f"resuming from checkpoint {step}")
        return state
    raise UsageError(f"--resume: no checkpoint in {where} restores (checkpoint {failed[0][0]}: {failed[0][1]}); "
                     "to start over, train into a new --out")


def nothing_to_resume(directory: str) -> UsageError:
    return UsageError(f"--resume: no checkpoint in {directory} to resume from; to start over, train into a new --out")


def run(config: Config, resume: bool = False, log=print, program_cache: bool = False) -> dict:
    """Train (or resume) into config.out; returns the last metrics row. `program_cache` (the CLI's
    default): load the compiled programs stored under their key, or store them (compile_cache.py);
    off for callers that may have patched what the programs trace, which the key cannot see."""
    run_dir = config.out or default_run_dir(config)
    config = dataclasses.replace(config, out=run_dir)
    config_path = os.path.join(run_dir, "config.json")
    if not resume and os.path.exists(config_path):
        raise UsageError(f"{run_dir} already holds a run; pass --resume to continue it or choose another --out")
    if holds_sweep(run_dir):
        raise UsageError(f"{run_dir} holds a sweep; choose another --out (its members/<name> resume as runs)")
    if not resume and (holder := run_holding(run_dir)):
        raise UsageError(f"--out {run_dir} lies inside the run in {holder}; choose a directory outside it")
    if resume and not os.path.isdir(os.path.join(run_dir, "checkpoints")):  # before Checkpointer makes it
        raise nothing_to_resume(os.path.join(run_dir, "checkpoints"))
    writable_dir(run_dir)
    try:
        checkpoints = Checkpointer(os.path.join(run_dir, "checkpoints"))
    except Exception as err:  # noqa: BLE001 - orbax's types, for a path it cannot use
        raise UsageError(f"{run_dir}/checkpoints cannot hold checkpoints ({type(err).__name__}: {err})") from None
    runlog = progress = stop = None
    try:  # every exit, refused or not, closes the checkpointer: no orbax thread outlives the run
        if resume and not checkpoints.all_steps():  # refused before tracing; one that none restores, after it
            raise nothing_to_resume(checkpoints.directory)
        log(precision_line())
        phases = Phases(sys.stdout if log is print else None)
        with phases("building envs and networks"):
            trainer = make_train(config)
        k_train, k_eval = jax.random.split(jax.random.PRNGKey(config.seed))
        t_start = time.perf_counter()
        options = {"init": cuda_graphs.compiler_options(), "chunk": cuda_graphs.compiler_options(),
                   "evaluation": trainer.evaluation_options}
        # Every program compiles before the first env step, so that what follows is training alone
        # and the progress bar's ETA holds from its first line. Tracing holds the GIL; XLA's
        # compiles do not: each program compiles on a thread of its own from when it is traced,
        # while the next one traces, and they run side by side (or load from the persistent cache);
        # a resume's compiles wait for its restore. The state's shapes come from tracing init,
        # whose env step the other programs then reuse. timings.json: "compiling <name>" from that
        # program's start, "compiling" the wait after the last trace.
        programs = {"init": (f"{trainer.prefill_steps} random-action steps x {config.num_envs} envs",
                             trainer.init, {}),
                    "chunk": (f"{config.steps_per_chunk} steps x {config.num_envs} envs, "
                              f"{config.updates_per_step} updates per step", trainer.chunk, {"donate_argnums": 0}),
                    # The policy's evaluation, compiled as eval_gymnasium.py and hardware_eval.py compile it.
                    "evaluation": (f"{config.eval_episodes} episodes", trainer.evaluate_policy, {})}
        if resume:
            del programs["init"]
        stores = program_cache and compile_cache.stores_programs()
        key = compile_cache.programs_key(config, options) if stores else None
        stored = None
        if key and compile_cache.has_programs(key, programs):
            with phases(f"loading compiled programs ({', '.join(programs)})"):
                stored = compile_cache.load_programs(key, programs)
        compiles, lowered = compile_cache.SideBySide(phases), {}
        with compile_cache.CacheHits() as hits:  # the compiles' threads, from the first to the last
            if stored:
                like = stored[1]
            else:
                with phases(f"tracing ({', '.join(programs)})"):
                    if resume:
                        with phases.time("tracing shapes"):
                            like = jax.eval_shape(trainer.init, k_train)
                    for name, (_, fn, jit_args) in programs.items():
                        # like: init's shapes, once init is traced
                        arguments = (k_train,) if name == "init" else (like,) if name == "chunk" else (like.sac, k_eval)
                        with phases.time(f"tracing {name}"):
                            traced = jax.jit(fn, compiler_options=options[name], **jit_args).trace(*arguments)
                            lowered[name] = traced.lower()
                        if name == "init":
                            like = traced.out_info
                        if not resume:  # a resume's compile waits for its restore, which may refuse it
                            compiles.start(name, lowered[name].compile)
            if resume:
                state = restore_newest(checkpoints, like, log)
                log(f"resumed {run_dir} at chunk {int(state.chunk)} ({int(state.env_steps):,} env steps)")
            finished = resume and int(state.chunk) >= trainer.num_chunks  # nothing to train: nothing to compile
            if stored:
                compiled = stored[0]
            elif finished:
                compiled = {}
            else:
                with phases("compiling (" + "; ".join(f"{name}: {p[0]}" for name, p in programs.items()) + ")"):
                    for name, program in lowered.items():
                        if not compiles.started(name):
                            compiles.start(name, program.compile)
                    compiled = compiles.results()
        if key and not stored and not finished:  # those compiled here, not loaded from jax's cache (CacheHits)
            with phases.time("storing compiled programs"):
                compile_cache.save_programs(key, {n: c for n, c in compiled.items() if n not in hits.names}, like)
        init_fn, chunk_fn, eval_fn = compiled.get("init"), compiled.get("chunk"), compiled.get("evaluation")
        if not resume:
            with phases("prefill"):
                state = jax.block_until_ready(init_fn(k_train))
        start_chunk, episodes_so_far = int(state.chunk), int(state.episodes)
        runlog = RunLog(run_dir, keep_chunks=start_chunk if resume else None,
                        keep_episodes=episodes_so_far if resume else None)
        counts = param_counts(state.sac)
        if resume and start_chunk < trainer.num_chunks:  # the budget it trains to now; every other key as saved
            with open(config_path) as f:
                saved = json.load(f)
            if saved.get("total_steps") != config.total_steps:
                rewrite(config_path, json.dumps({**saved, "total_steps": config.total_steps}, indent=2, sort_keys=True))
        if not resume:
            with open(config_path, "w") as f:
                f.write(config.to_json())
            with open(os.path.join(run_dir, "params.json"), "w") as f:
                json.dump(counts, f, indent=2)
            if config.quantum:
                from qdrl_jax.circuit_diagram import write_circuit_diagram

                n_qubits = resolve_qubits(config, trainer.env.observation_size)[0]
                write_circuit_diagram(run_dir, n_qubits, config.n_layers, params=state.sac.actor_params,
                                      entangler=config.entangler, readout=config.readout,
                                      values_of="as initialised; the trained ones: python -m "
                                                "qdrl_jax.circuit_diagram --run RUN_DIR")
        log(f"run dir {run_dir}: {config.env} {config.kind} actor, seed {config.seed}")
        per_chunk = config.steps_per_chunk * config.num_envs
        planned = trainer.prefill_steps * config.num_envs + trainer.num_chunks * per_chunk
        if planned != config.total_steps and start_chunk < trainer.num_chunks:
            log(f"--total-steps {config.total_steps:,} rounded up to whole chunks: {planned:,} env steps "
                f"({trainer.prefill_steps * config.num_envs:,} random, then {trainer.num_chunks} of {per_chunk:,})")
        if config.quantum or config.quantum_critic:  # "auto" depends on the backend: say what runs
            log("circuit simulator: " + circuit_methods(config))
        log("parameters: " + "; ".join(f"{m} " + ", ".join(f"{k}={v:,}" for k, v in c.items())
                                       for m, c in counts.items()))

        # Signal handlers can only be installed from the main thread (tests may call run() elsewhere).
        stop = StopFlag() if threading.current_thread() is threading.main_thread() else None
        progress = Progress(planned)
        logged = read_jsonl(runlog.metrics_path)
        summary = logged[-1] if logged else {}
        if resume and _policy_chunk(run_dir) != start_chunk:  # e.g. a damaged newer checkpoint was skipped
            save_policy(run_dir, state.sac, int(state.env_steps), start_chunk,
                        eval_return=summary.get("eval_return", np.nan))
        if start_chunk >= trainer.num_chunks:
            log(f"{run_dir} already holds {start_chunk} chunks ({int(state.env_steps):,} env steps), as many as "
                f"--total-steps {config.total_steps:,} asks or more; pass a larger --total-steps to train on")
        else:
            progress.update(int(state.env_steps), 0.0, summary.get("avg_return"))
        if stop is not None:
            stop.install()
        evals_left = evaluation_count(config, trainer.num_chunks, after=start_chunk)
        evals_done, eval_s, train_s = 0, 0.0, 0.0
        # The best-evaluated policy is kept on the host and written with each checkpoint, so the
        # policy_best.msgpack on disk never comes from past the run's newest checkpoint.
        evals = [r["eval_return"] for r in logged if r.get("eval_return") is not None]
        best = policy_info(run_dir, "best") if resume else None
        if best and best["chunk"] > start_chunk and not (
                best["chunk"] <= trainer.num_chunks and evaluates(config, best["chunk"], trainer.num_chunks)):
            best = _set_best_aside(run_dir, best["chunk"], log)  # None
        # A run from before best files were kept has none: a new one must beat its logged evaluations.
        best_return = best["eval_return"] if best else max(evals, default=-np.inf)
        best_pending = None
        for c in range(start_chunk, trainer.num_chunks):
            t0 = time.perf_counter()
            state, out = chunk_fn(state)
            out = jax.device_get(out)
            dt = time.perf_counter() - t0
            train_s += dt
            with phases.time("logging"):  # timings.json: the loop is training, evaluation, logging, checkpoints
                row, rows = chunk_row(out, c + 1, episodes_so_far, config)
            row.update(sps=per_chunk / dt, wall_s=time.perf_counter() - t_start)
            episodes_so_far = row["episodes"]
            last = c + 1 == trainer.num_chunks
            if evaluates(config, c + 1, trainer.num_chunks):
                t0 = time.perf_counter()
                ev = jax.device_get(eval_fn(state.sac, jax.random.fold_in(k_eval, c + 1)))
                eval_s += time.perf_counter() - t0
                evals_done, evals_left = evals_done + 1, evals_left - 1
                row["eval_return"] = float(np.mean(ev["return"]))
                row["eval_forward_velocity"] = float(np.mean(ev["forward_velocity"]))
                evals.append(row["eval_return"])
                if row["eval_return"] > best_return:  # the chunk's next call donates state's buffers
                    best_return = row["eval_return"]
                    best_pending = (policy_of(state.sac), row["env_steps"], c + 1, best_return)
            _check_finite(row, out, checkpoints)
            with phases.time("logging"):
                runlog.write(row, rows)
                progress.update(row["env_steps"], row["sps"], row["avg_return"],
                                pending_s=evals_left * eval_s / evals_done if evals_done else 0.0)
            interrupted = stop is not None and stop.requested
            if last or interrupted or (c + 1) % config.checkpoint_every == 0:
                with phases.time("checkpoints"):  # the policy files with them
                    checkpoints.save(c + 1, state)
                    save_policy(run_dir, state.sac, row["env_steps"], c + 1,
                                eval_return=row.get("eval_return", np.nan))
                    if best_pending is not None:
                        save_policy(run_dir, *best_pending[:3], which="best", eval_return=best_pending[3])
                        best = dict(zip(("env_steps", "chunk", "eval_return"), best_pending[1:]))
                        best_pending = None
            summary = row
            if interrupted and not last:
                checkpoints.wait()  # the checkpoint the message promises is complete
                raise Interrupted(f"stopped after chunk {c + 1} ({row['env_steps']:,} env steps); "
                                  f"continue with --resume --out {run_dir}")
        with phases.time("checkpoints"):
            checkpoints.wait()  # a failed background write surfaces here, before the run counts as done
        if start_chunk < trainer.num_chunks:  # the phases of this invocation (a resume's, after one)
            phases.write_json(os.path.join(run_dir, "timings.json"), train_s=train_s, eval_s=eval_s,
                              wall_s=time.perf_counter() - t_start)
        summary = {**summary, **eval_figures(evals), "evaluations": len(evals)}
        if best is not None:  # the policy users get: the file's, as written with the checkpoints
            summary.update(best_eval_return=best["eval_return"], best_eval_env_steps=best["env_steps"])
        with open(os.path.join(run_dir, "summary.json"), "w") as f:
            json.dump(json_safe({k: summary.get(k) for k in SUMMARY_KEYS}), f, indent=2)
    finally:
        if stop is not None:
            stop.uninstall()
        if progress is not None:
            progress.close()
        if runlog is not None:
            runlog.close()
        checkpoints.close(raise_errors=False)
    return summary


def _policy_chunk(run_dir: str) -> int | None:
    """The chunk of the run's policy.msgpack; None where it is missing or cannot be read."""
    try:
        info = policy_info(run_dir)
    except Exception:  # noqa: BLE001 - msgpack's errors for a cut-off or foreign file
        return None
    return info["chunk"] if info else None


def _set_best_aside(run_dir: str, chunk: int, log) -> None:
    """A resume from before the best policy's chunk that will not evaluate that chunk again (a
    chunk trained again reproduces its evaluation bit for bit) cannot stand by it: its log ends
    before it. The file is moved aside, never deleted; the next best must beat the logged ones."""
    path = os.path.join(run_dir, POLICY_FILES["best"])
    aside = f"{path}.chunk-{chunk}.set-aside"
    try:
        os.replace(path, aside)
    except OSError as err:
        raise UsageError(f"--resume: cannot move {path} aside ({err.strerror or err})") from None
    log(f"warning: the best policy came from chunk {chunk}, which this resume does not evaluate again; "
        f"moved aside as {os.path.basename(aside)}")


class StopFlag:
    """First SIGINT asks the loop to stop after its current step (`after`: what it then does); a
    second one interrupts at once."""

    def __init__(self, after: str = "finishing the current chunk and writing a checkpoint"):
        self.requested, self.after = False, after

    def install(self) -> None:
        self._previous = signal.signal(signal.SIGINT, self._handle)

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print(f"\ninterrupt: {self.after} (Ctrl-C again to abort)", file=sys.stderr, flush=True)

    def uninstall(self) -> None:
        signal.signal(signal.SIGINT, self._previous)


def _check_finite(row: dict, out: dict, checkpoints: Checkpointer) -> None:
    """Stop before a NaN reaches the logs or a checkpoint, naming where it appeared."""
    bad = [key for key in METRICS if not np.isfinite(row[key])]
    if not bool(out["params_finite"]):
        bad.append("parameters")
    if bad:
        checkpoints.wait()
        last = checkpoints.latest_step()
        kept = f"last good checkpoint: chunk {last}" if last is not None else "no checkpoint was written yet"
        raise NonFiniteError(f"non-finite {', '.join(bad)} at chunk {row['chunk']} (env step {row['env_steps']:,}); "
                             f"training stopped; {kept}")


def load_for_resume(run_dir: str, overrides: dict) -> Config:
    """The config saved in `run_dir`, with out=run_dir whatever it says; only the budget
    (--total-steps) may change on resume."""
    try:
        saved = load_config(run_dir)
    except UsageError as err:
        raise UsageError(f"--resume: {err}") from None
    for name, value in overrides.items():
        if name not in ("total_steps", "out") and getattr(saved, name) != value:
            raise UsageError(f"--resume: the run in {run_dir} has {name}={getattr(saved, name)!r}, "
                             f"not {value!r}; only --total-steps may change on resume")
    try:  # run() reads the log after tracing: a damaged line is refused here, before any compiling
        read_jsonl(os.path.join(run_dir, "metrics.jsonl"))
    except ValueError as err:
        raise UsageError(f"--resume: {err}; mend or delete that line to continue the run") from None
    return dataclasses.replace(saved, out=run_dir, total_steps=overrides.get("total_steps", saved.total_steps))


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    overrides = explicit_flags(args)
    try:
        if overrides.get("out") == "":
            raise UsageError("--out is empty; give a directory (without --out, runs go under runs/)")
        if args.resume:
            if "out" not in overrides:
                raise UsageError("--resume needs --out RUN_DIR, the run to continue")
            config = load_for_resume(overrides["out"], overrides)
        else:
            config = with_env_defaults(Config(), overrides)
        validate(config)
        validate_given(config, overrides)
        prepare_runtime(args)
        use_training_precision()
        summary = run(config, resume=args.resume, program_cache=not getattr(args, "no_compile_cache", False))
    except (UsageError, ConfigError) as err:
        return refuse(parser.prog, err)
    except NonFiniteError as err:
        return refuse(parser.prog, err, 3)
    except CheckpointError as err:
        return refuse(parser.prog, err, 1)
    except (Interrupted, KeyboardInterrupt) as err:
        return interrupted(err)
    print(f"done: {summary.get('env_steps', 0):,} env steps, {summary.get('episodes', 0)} episodes, "
          + eval_line(summary))
    return 0


def eval_line(summary: dict) -> str:
    """The evaluations' three figures, for the done line."""
    if not summary.get("evaluations"):
        return "no evaluation"
    best_at = summary.get("best_eval_env_steps")
    return (f"eval return: final {summary['final_eval_return']:.1f}, best {summary['best_eval_return']:.1f}"
            + (f" (at {best_at:,} env steps)" if best_at is not None else "")
            + f", mean of the last {min(summary['evaluations'], 3)} {summary['last3_eval_return']:.1f}")
