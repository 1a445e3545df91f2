"""`python -m qdrl_jax.train`: flags, run directory, the host loop over compiled chunks, resume."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import sys
import time

import jax
import numpy as np

from qdrl_jax import graphs, networks
from qdrl_jax.checkpoint import Checkpointer, save_policy
from qdrl_jax.config import ENV_DEFAULTS, Config
from qdrl_jax.precision import use_training_precision
from qdrl_jax.runlog import Progress, RunLog, completed_episodes, read_jsonl
from qdrl_jax.sac import resolve_qubits
from qdrl_jax.train import make_train, with_env_defaults
from qdrl_jax.validate import ConfigError, circuit_method, named_circuit_qubits, validate

LOSS_KEYS = ("critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean")


class UsageError(Exception):
    """Bad input: reported as one line on stderr with exit code 2."""


class NonFiniteError(FloatingPointError):
    """Training produced NaN/inf: the run stops, its last good checkpoint stays loadable."""


class Interrupted(Exception):
    """Ctrl-C: the current chunk finished and a checkpoint was written."""


class _StopFlag:
    """First SIGINT asks the loop to stop after the current chunk; a second one interrupts at once."""

    def __init__(self):
        self.requested = False

    def install(self) -> None:
        self._previous = signal.signal(signal.SIGINT, self._handle)

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        print("\ninterrupt: finishing the current chunk and writing a checkpoint (Ctrl-C again to abort)",
              file=sys.stderr, flush=True)

    def uninstall(self) -> None:
        signal.signal(signal.SIGINT, self._previous)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m qdrl_jax.train",
        description="Train classical or quantum SAC on an MJX environment.",
    )
    for field in dataclasses.fields(Config):
        flag = "--" + field.name.replace("_", "-")
        help_text = field.metadata.get("help", "")
        per_env = {env: d[field.name] for env, d in ENV_DEFAULTS.items() if field.name in d}
        if per_env:
            help_text += " [per-env default: " + ", ".join(f"{e}={v}" for e, v in per_env.items()) + "]"
        default = field.default if field.default is not dataclasses.MISSING else field.default_factory()
        if field.type == "bool" or isinstance(default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None,
                                help=f"{help_text} (default: {default})")
        elif isinstance(default, tuple):
            parser.add_argument(flag, type=_int_tuple, default=None, help=f"{help_text} (default: {','.join(map(str, default))})")
        else:
            parser.add_argument(flag, type=type(default), default=None, help=f"{help_text} (default: {default})")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its latest checkpoint (default: False)")
    return parser


def _int_tuple(text: str) -> tuple[int, ...]:
    return tuple(int(t) for t in text.split(",") if t)


def explicit_flags(args) -> dict:
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(Config) if getattr(args, f.name) is not None}


def default_run_dir(config: Config) -> str:
    return os.path.join("runs", f"{config.env}-{config.kind}-{config.seed}-{time.strftime('%Y%m%d-%H%M%S')}")


def circuit_methods(config: Config) -> str:
    """The simulator each circuit runs, as quantum.select_method resolves "auto" here."""
    parts = [f"{role} {circuit_method(config, n)}" for role, n in named_circuit_qubits(config)]
    return ", ".join(parts) + (" (auto)" if config.circuit_method == "auto" else "")


def param_counts(state) -> dict:
    return {"actor": networks.count_params(state.sac.actor_params),
            "critic": networks.count_params(state.sac.critic_params)}


def run(config: Config, resume: bool = False, log=print) -> dict:
    """Train (or resume) into config.out; returns the final summary."""
    run_dir = config.out or default_run_dir(config)
    config = dataclasses.replace(config, out=run_dir)
    config_path = os.path.join(run_dir, "config.json")
    if not resume and os.path.exists(config_path):
        raise UsageError(f"{run_dir} already holds a run; pass --resume to continue it or choose another --out")
    os.makedirs(run_dir, exist_ok=True)

    trainer = make_train(config)
    key = jax.random.PRNGKey(config.seed)
    k_train, k_eval = jax.random.split(key)
    t_start = time.perf_counter()
    options = graphs.compiler_options(config.gpu_graphs)
    init_fn = jax.jit(trainer.init, compiler_options=options)
    chunk_fn = jax.jit(trainer.chunk, donate_argnums=0, compiler_options=options)
    eval_fn = jax.jit(trainer.evaluate, compiler_options=options)
    checkpoints = Checkpointer(os.path.join(run_dir, "checkpoints"), config.max_checkpoints)

    if resume and checkpoints.latest_step() is not None:
        like = jax.eval_shape(trainer.init, k_train)
        step = checkpoints.latest_step()
        try:
            state = checkpoints.restore(step, like)
        except Exception as err:  # orbax raises many types for unreadable or mismatched data
            reason = str(err).strip().splitlines()[0][:200] if str(err).strip() else type(err).__name__
            raise UsageError(f"--resume: checkpoint {step} in {checkpoints.directory} cannot be restored "
                             f"({type(err).__name__}: {reason})") from None
        log(f"resumed {run_dir} at chunk {int(state.chunk)} ({int(state.env_steps):,} env steps)")
    else:
        state = init_fn(k_train)
    start_chunk = int(state.chunk)
    episodes_so_far = int(state.episodes)
    runlog = RunLog(run_dir, keep_chunks=start_chunk if resume else None,
                    keep_episodes=episodes_so_far if resume else None)

    counts = param_counts(state)
    if not resume:
        with open(config_path, "w") as f:
            f.write(config.to_json())
        with open(os.path.join(run_dir, "params.json"), "w") as f:
            json.dump(counts, f, indent=2)
        if config.quantum:
            from qdrl_jax.circuit_diagram import write_circuit_diagram

            n_qubits = resolve_qubits(config, trainer.env.observation_size)[0]
            write_circuit_diagram(run_dir, n_qubits, config.n_layers, params=state.sac.actor_params)
    log(f"run dir {run_dir}: {config.env} {config.kind} actor, seed {config.seed}")
    if config.quantum or config.quantum_critic:  # "auto" depends on the backend: say what runs
        log("circuit simulator: " + circuit_methods(config))
    log("parameters: " + "; ".join(f"{m} " + ", ".join(f"{k}={v:,}" for k, v in c.items()) for m, c in counts.items()))

    t0 = time.perf_counter()
    chunk_fn = chunk_fn.lower(state).compile()
    log(f"compiled chunk of {config.steps_per_chunk} steps x {config.num_envs} envs in {time.perf_counter() - t0:.1f} s")

    # Signal handlers can only be installed from the main thread (tests may call run() elsewhere).
    stop = _StopFlag() if _main_thread() else None
    progress = Progress(trainer.num_chunks * config.steps_per_chunk * config.num_envs + trainer.prefill_steps * config.num_envs)
    logged = read_jsonl(runlog.metrics_path)
    summary = logged[-1] if logged else {}
    if start_chunk >= trainer.num_chunks:
        log(f"{run_dir} already holds all {trainer.num_chunks} chunks; pass a larger --total-steps to train on")
    if stop is not None:
        stop.install()
    try:
        for c in range(start_chunk, trainer.num_chunks):
            steps_before = int(state.env_steps)
            t0 = time.perf_counter()
            state, out = chunk_fn(state)
            out = jax.device_get(out)
            dt = time.perf_counter() - t0
            rows = completed_episodes(out["episodes"], steps_before, episodes_so_far)
            episodes_so_far += len(rows)
            returns = np.array([r[2] for r in rows])
            row = {
                "chunk": c + 1, "env_steps": int(out["env_steps"]), "episodes": episodes_so_far,
                "chunk_episodes": len(rows),
                "avg_return": float(returns.mean()) if len(rows) else float("nan"),
                "chunk_max_return": float(returns.max()) if len(rows) else float("nan"),
                "max_return": float(out["best_return"]),
                "avg_length": float(np.mean([r[3] for r in rows])) if rows else float("nan"),
                "forward_velocity": float(np.mean([r[4] for r in rows])) if rows else float("nan"),
                "sps": (int(out["env_steps"]) - steps_before) / dt,
                "wall_s": time.perf_counter() - t_start,
                "nonfinite_resets": int(out["nonfinite_resets"]),
                **{k: float(out["losses"][k]) for k in LOSS_KEYS},
            }
            last = c + 1 == trainer.num_chunks
            if last or (config.eval_every and (c + 1) % config.eval_every == 0):
                ev = jax.device_get(eval_fn(state, jax.random.fold_in(k_eval, c + 1)))
                row["eval_return"] = float(np.mean(ev["return"]))
                row["eval_forward_velocity"] = float(np.mean(ev["forward_velocity"]))
            _check_finite(row, out, checkpoints)
            runlog.write(row, rows)
            progress.update(row["env_steps"], row["sps"], row["avg_return"])
            interrupted = stop is not None and stop.requested
            if last or interrupted or (c + 1) % config.checkpoint_every == 0:
                checkpoints.save(c + 1, state)
                save_policy(run_dir, state.sac, row["env_steps"], c + 1)
            summary = row
            if interrupted and not last:
                raise Interrupted(f"stopped after chunk {c + 1} ({row['env_steps']:,} env steps); "
                                  f"continue with --resume --out {run_dir}")
    finally:
        if stop is not None:
            stop.uninstall()
        progress.close()
        checkpoints.close()
        runlog.close()
    return summary


def _main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _check_finite(row: dict, out: dict, checkpoints: Checkpointer) -> None:
    """Stop before a NaN reaches the logs or a checkpoint, naming where it appeared."""
    bad = [key for key in LOSS_KEYS if not np.isfinite(row[key])]
    if not bool(out["params_finite"]):
        bad.append("parameters")
    if bad:
        checkpoints.wait()
        last = checkpoints.latest_step()
        kept = f"last good checkpoint: chunk {last}" if last is not None else "no checkpoint was written yet"
        raise NonFiniteError(f"non-finite {', '.join(bad)} at chunk {row['chunk']} (env step {row['env_steps']:,}); "
                             f"training stopped; {kept}")


def load_for_resume(run_dir: str, overrides: dict) -> Config:
    """The run's saved config; only the budget (--total-steps) may change on resume."""
    config_path = os.path.join(run_dir, "config.json")
    if not os.path.exists(config_path):
        raise UsageError(f"--resume: no run to resume in {run_dir} (no config.json)")
    try:
        saved = Config.from_dict(json.load(open(config_path)))
    except (ValueError, TypeError) as err:
        raise UsageError(f"--resume: {config_path} is not a qdrl-jax config ({err})") from None
    for name, value in overrides.items():
        if name not in ("total_steps", "out") and getattr(saved, name) != value:
            raise UsageError(f"--resume: the run in {run_dir} has {name}={getattr(saved, name)!r}, "
                             f"not {value!r}; only --total-steps may change on resume")
    if "total_steps" in overrides:
        saved = dataclasses.replace(saved, total_steps=overrides["total_steps"])
    return saved


def run_cli(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    overrides = explicit_flags(args)
    try:
        if args.resume:
            if "out" not in overrides:
                raise UsageError("--resume needs --out RUN_DIR, the run to continue")
            config = load_for_resume(overrides["out"], overrides)
        else:
            config = with_env_defaults(Config(), overrides)
        validate(config)
        print(f"float32 matmul precision: {use_training_precision()}")
        summary = run(config, resume=args.resume)
    except (UsageError, ConfigError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except NonFiniteError as err:
        print(f"error: {err}", file=sys.stderr)
        return 3
    except Interrupted as err:
        print(f"interrupted: {err}", file=sys.stderr)
        return 130
    ev = summary.get("eval_return")
    print(f"done: {summary.get('env_steps', 0):,} env steps, {summary.get('episodes', 0)} episodes, "
          f"eval return {ev if ev is None else round(ev, 1)}")
    return 0
