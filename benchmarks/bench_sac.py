"""SAC throughput and learning: ours against brax's own SAC, quantum SAC, and where a step's time goes.

  python benchmarks/bench_sac.py brax      # classical walker2d, ours vs brax.training's sac, same config
  python benchmarks/bench_sac.py quantum   # quantum walker2d for --steps (or --seconds), eval return curve
  python benchmarks/bench_sac.py profile   # per-part time of the training step, classical and quantum
  python benchmarks/bench_sac.py profile --overrides '{"buffer_size": 20000, "learning_starts": 1024}'  # CPU
  python benchmarks/bench_sac.py profile --kinds quantum,shots,depolarizing,parameter-shift   # a QPU's costs
  python benchmarks/bench_sac.py eval --kinds classical,quantum,quantum-xla   # where an evaluation's time goes
  python benchmarks/bench_sac.py compile --variants cli,no-unroll,xla   # each program's compile against its speed

Every mode trains brax's training-notebook SAC settings on walker2d (BRAX_CONFIG), which are
also the product's walker2d defaults (--overrides may name another env, but not in brax mode),
and compiles as `qdrl-train` does (on a GPU, the training as concurrent CUDA graphs, and an MLP
policy's evaluation too where the env step records whole; at its float32 matmul precision). SPS
counts env transitions, summed over envs, per second of training; compilation, the random prefill
and evaluation are excluded. --overrides (a JSON dict of Config fields, e.g. '{"mjx_step": true}')
apply to our trainer only. brax mode saves its JSON after our run and again at each of brax's
evaluations, so a time limit that cuts brax's run still leaves the ratio at the steps it reached
("complete": false); --baseline first trains ours at the product's defaults too ("ours_baseline",
"baseline_speedup"). profile times, per vectorised env step: the whole training step (a chunk
divided by its steps), the env step alone, the step's updates_per_step SAC updates, and one actor
and one critic forward+backward pass per update, with the kernels each launches (work-launching
ops of the compiled program) and, of an update's, those on its longest dependency chain. eval
times the CLI's evaluation program per env step, and its env steps and policy alone, compiled as
it is. compile traces the CLI's three programs, then compiles them side by side, and times each
program's compile, init, and a chunk and an evaluation per env step, with the CLI's compile
options and others (--variants).

Each mode prints a table and writes JSON to --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from optax.tree_utils import tree_sum

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from hlo import entry_ops, kernel_count, longest_chain  # noqa: E402  (benchmarks/, the script's own folder)
from qdrl_jax import cuda_graphs, envs, replay  # noqa: E402
from qdrl_jax.compile_cache import compile_all  # noqa: E402
from qdrl_jax.config import Config  # noqa: E402
from qdrl_jax.flags import Parser, field_default, output_file, positive_int  # noqa: E402
from qdrl_jax.precision import use_training_precision  # noqa: E402
from qdrl_jax.runlog import Phases  # noqa: E402
from qdrl_jax.train import make_train, with_env_defaults  # noqa: E402
from qdrl_jax.validate import ConfigError, validate  # noqa: E402

# brax's training-notebook SAC settings (issue 4), shared by both trainers.
BRAX_CONFIG = dict(num_envs=128, batch_size=128, updates_per_step=32, actor_lr=6e-4, critic_lr=6e-4,
                   alpha_lr=6e-4, gamma=0.997, reward_scale=5.0, learning_starts=8192, buffer_size=1_000_000)


def device_name() -> str:
    return jax.devices()[0].device_kind


def jit(fn, **kw):
    """jax.jit with the compiler options the CLI compiles the training programs with."""
    return jax.jit(fn, compiler_options=cuda_graphs.compiler_options(), **kw)


def jit_evaluation(trainer, fn):
    """jax.jit with the compiler options the CLI compiles the trainer's evaluation with."""
    return jax.jit(fn, compiler_options=trainer.evaluation_options)


def train_ours(config: Config, eval_every_steps: int, seconds: float = float("inf"), name: str = "ours") -> dict:
    trainer = make_train(config)
    key = jax.random.PRNGKey(config.seed)
    t0 = time.perf_counter()
    state = jax.block_until_ready(jit(trainer.init)(key))
    prefill_s = time.perf_counter() - t0
    print(f"  {name} {config.kind}: init and prefill {prefill_s:.1f} s", flush=True)  # where a cut came
    chunk = jit(trainer.chunk, donate_argnums=0).lower(state).compile()
    evaluate = jit_evaluation(trainer, trainer.evaluate)
    compile_s = time.perf_counter() - t0 - prefill_s
    print(f"  {name} {config.kind}: chunk compiled in {compile_s:.1f} s", flush=True)
    curve, train_s, next_eval = [], 0.0, eval_every_steps
    start_steps = int(state.env_steps)
    for c in range(trainer.num_chunks):
        t = time.perf_counter()
        state, out = chunk(state)
        jax.block_until_ready(out)
        train_s += time.perf_counter() - t
        steps = int(out["env_steps"])
        if steps >= next_eval or c + 1 == trainer.num_chunks or train_s > seconds:
            ret = float(np.mean(evaluate(state, jax.random.PRNGKey(c))["return"]))
            curve.append({"env_steps": steps, "eval_return": ret, "train_s": train_s})
            print(f"  {name} {config.kind}: {steps:>9,d} steps  eval return {ret:8.1f}  "
                  f"{(steps - start_steps) / train_s:9,.0f} sps", flush=True)
            next_eval += eval_every_steps
        if train_s > seconds:
            break
    return {"sps": (int(state.env_steps) - start_steps) / train_s, "compile_s": compile_s,
            "prefill_s": prefill_s, "train_s": train_s, "curve": curve, "env_steps": int(state.env_steps)}


def brax_env():
    """brax's own walker2d (its observation, reward and pipeline step) with our walker2d's
    physics settings (solver and line-search iterations, damping, reset noise)."""
    return envs.make("walker2d")._brax


def train_brax(total_steps: int, num_evals: int, on_eval=lambda result: None) -> dict:
    if not hasattr(jax, "device_put_replicated"):  # removed in jax 0.11; brax 0.14.2 still calls it
        def device_put_replicated(x, devices):
            return jax.tree_util.tree_map(lambda a: jax.device_put(jnp.stack([a] * len(devices)), devices[0]), x)
        jax.device_put_replicated = device_put_replicated
    from brax.training.agents.sac import train as brax_sac

    curve, t0 = [], time.perf_counter()

    def progress(step, metrics):
        if "eval/episode_reward" in metrics:
            curve.append({"env_steps": int(step), "eval_return": float(metrics["eval/episode_reward"]),
                          "wall_s": time.perf_counter() - t0,
                          "train_sps": float(metrics.get("training/sps", float("nan")))})
            print(f"  brax: {int(step):>9,d} steps  eval return {curve[-1]['eval_return']:8.1f}  "
                  f"{curve[-1]['train_sps']:9,.0f} sps", flush=True)
            on_eval(brax_result(curve, t0))

    c = BRAX_CONFIG
    brax_sac.train(
        environment=brax_env(), num_timesteps=total_steps, episode_length=1000, num_envs=c["num_envs"],
        num_eval_envs=16, learning_rate=c["actor_lr"], discounting=c["gamma"], seed=0,
        batch_size=c["batch_size"], num_evals=num_evals, normalize_observations=True,
        reward_scaling=c["reward_scale"], min_replay_size=c["learning_starts"],
        max_replay_size=c["buffer_size"], grad_updates_per_step=c["updates_per_step"],
        deterministic_eval=True, max_devices_per_host=1, progress_fn=progress,
    )
    return brax_result(curve, t0)


def brax_result(curve: list, t0: float) -> dict:
    # Its first two evals are the initial policy (no sps) and the epoch that includes compile.
    sps = [p["train_sps"] for p in curve[2:]] or [p["train_sps"] for p in curve]
    return {"sps": float(np.median(sps)), "wall_s": time.perf_counter() - t0, "curve": list(curve),
            "complete": False}


def brax_mode_config(steps: int, overrides: dict) -> Config:
    return with_env_defaults(Config(), {"env": "walker2d", **BRAX_CONFIG, "total_steps": steps,
                                        "eval_episodes": 16, **overrides})


def speedups(result: dict, theirs: dict) -> dict:
    """The ratios against brax's run: "speedup" for ours as configured, "baseline_speedup" for the
    product's defaults where --baseline ran them too."""
    ratios = {"speedup": result["ours"]["sps"] / theirs["sps"]}
    if result.get("ours_baseline"):
        ratios["baseline_speedup"] = result["ours_baseline"]["sps"] / theirs["sps"]
    return ratios


def mode_brax(args) -> dict:
    config = brax_mode_config(args.steps, dict(args.overrides))
    validate(config)  # the CLI's checks, before any training
    result = {"brax": None, "config": BRAX_CONFIG, "ours_config": dataclasses.asdict(config)}
    if args.baseline:  # the product's defaults first, so the overrides' gain is measured on this card too
        baseline = brax_mode_config(args.steps, {})
        result["ours_baseline_config"] = dataclasses.asdict(baseline)
        result["ours_baseline"] = train_ours(baseline, args.steps // args.evals, name="ours, defaults,")
        write_json(args, result)
    result["ours"] = train_ours(config, args.steps // args.evals)
    write_json(args, result)

    def partial(theirs):  # saved at every brax eval: a time limit then leaves a same-command ratio
        write_json(args, {**result, "brax": theirs, **speedups(result, theirs)})

    theirs = {**train_brax(args.steps, args.evals + 1, partial), "complete": True}
    ratios = speedups(result, theirs)
    runs = [("qdrl-jax", result["ours"], ratios["speedup"])]
    if "baseline_speedup" in ratios:
        runs.insert(0, ("qdrl-jax, defaults", result["ours_baseline"], ratios["baseline_speedup"]))
    print(f"\n{'trainer':<20}{'env steps/s':>14}{'final eval return':>20}{'speed-up':>10}  ({device_name()})")
    for name, r, ratio in runs + [("brax sac", theirs, 1.0)]:
        print(f"{name:<20}{r['sps']:>14,.0f}{r['curve'][-1]['eval_return']:>20.1f}{ratio:>9.2f}x")
    return {**result, "brax": theirs, **ratios}


def env_steps_alone(trainer, length: int, loop=None, jit_fn=jit):
    """(batched env state, actions) -> the state after `length` env steps of those actions, in
    `loop` (default: the trainer's loop over training env steps), compiled by `jit_fn` (default:
    as the training programs are)."""
    v_step, loop = jax.vmap(trainer.env.step), loop or trainer.env_loop
    return jit_fn(lambda es, a: loop(lambda e, _: (v_step(e, a), None), es, length)[0])


# eval's kinds: quantum-xla runs the circuit's closed form as XLA ops, not as the Pallas kernel that
# `auto` picks on a GPU, so that the kernel's share of a quantum evaluation shows.
EVAL_KINDS = {"classical": {"quantum": False}, "quantum": {"quantum": True},
              "quantum-xla": {"quantum": True, "circuit_method": "heisenberg"}}


def eval_config(kind: str, overrides: dict) -> Config:
    return profile_config(False, {**EVAL_KINDS[kind], **overrides})


def eval_programs(config: Config) -> dict:
    """name -> (jitted function, arguments): the CLI's evaluation program (one loop of
    episode_length steps of eval_episodes envs) and its halves alone, in the same loop and
    compile: the env steps (zero actions, as profile times them) and the deterministic policy
    (its actions fed back into its observation, so that no trip can be hoisted out of the loop)."""
    trainer = make_train(config)
    key, length, n = jax.random.PRNGKey(0), config.episode_length, config.eval_episodes
    sac_state = jax.jit(trainer.sac.init)(key)
    env_state = jax.jit(jax.vmap(trainer.env.reset))(jax.random.split(key, n))
    zeros = jnp.zeros((n, trainer.env.action_size))
    shot_key = jax.random.PRNGKey(1) if config.shots else None

    loop, jit_fn = trainer.eval_loop, lambda fn: jit_evaluation(trainer, fn)

    def policy_loop(state, obs):  # the state an argument, as in the evaluation: no constant folding
        def trip(obs, _):
            action = trainer.sac.deterministic_policy(state, obs, shot_key)
            return obs.at[:, :action.shape[1]].add(1e-3 * action), None
        return loop(trip, obs, length)[0]

    return {
        "evaluation": (jit_fn(trainer.evaluate_policy), (sac_state, key)),
        "env_steps": (env_steps_alone(trainer, length, loop, jit_fn), (env_state, zeros)),
        "policy": (jit_fn(policy_loop), (sac_state, env_state.obs)),
    }


def eval_parts(kind: str, overrides: dict) -> dict:
    """Milliseconds per env step of each of eval_programs, their compile seconds, and the entry
    ops of the CLI's program (on a GPU, a `while` there runs from the host, a trip at a time)."""
    config = eval_config(kind, overrides)
    validate(config)
    programs = eval_programs(config)
    timed = Phases()  # silent: compile_all's per-program seconds
    compiled = compile_all({name: fn.lower(*a) for name, (fn, a) in programs.items()}, timed)
    row = {"kind": kind, "env": config.env, "episode_length": config.episode_length,
           "eval_episodes": config.eval_episodes}
    for name, (_, a) in programs.items():
        row[f"{name}_ms"] = 1e3 * time_fn(compiled[name], *a, repeats=3) / config.episode_length
    row.update({f"compile_{name}_s": timed.seconds[f"compiling {name}"] for name in programs})
    row["evaluation_entry_ops"] = dict(entry_ops(compiled["evaluation"]))
    return row


def mode_eval(args) -> dict:
    overrides, kinds = dict(args.overrides), kind_list(args.kinds)
    rows = []
    for kind in kinds:  # saved per kind, so a time limit keeps the first
        rows.append(eval_parts(kind, overrides))
        write_json(args, {"eval": rows, "overrides": overrides})
    print(f"\nevaluation, ms per env step of {rows[0]['eval_episodes']} envs, {rows[0]['env']} ({device_name()})")
    print(f"{'part':<24}" + "".join(f"{r['kind']:>14}" for r in rows))
    for k in ["evaluation_ms", "env_steps_ms", "policy_ms", "compile_evaluation_s"]:
        print(f"{k:<24}" + "".join(f"{r[k]:>14.3f}" for r in rows))
    print(f"{'entry while loops':<24}" + "".join(f"{r['evaluation_entry_ops'].get('while', 0):>14d}"
                                                 for r in rows), flush=True)
    return {"eval": rows, "overrides": overrides}


# compile's variants: (hide the env loops, the training programs' options, the evaluation's) as
# make_train and the CLI compile them ("cli"), with loops of known length left as loops inside the
# graphs ("no-unroll"), and every program as plain scans under XLA's defaults ("xla").
NO_UNROLL = {**cuda_graphs.CONCURRENT_GRAPHS, "xla_gpu_command_buffer_unroll_loops": False}
COMPILE_VARIANTS = ("cli", "no-unroll", "xla")


def variant_programs(kind: str, variant: str, overrides: dict) -> tuple[Config, dict]:
    """(config, name -> (jitted function, arguments)): the CLI's three programs of `kind` (as eval
    mode's kinds) compiled as `variant` says; the chunk does not donate its state, so that it can
    be timed again."""
    config = eval_config(kind, overrides)
    validate(config)
    gpu = bool(cuda_graphs.compiler_options())
    trainer = make_train(config, hide_env_loops=None if variant != "xla" else False)
    training = {"cli": cuda_graphs.compiler_options(), "no-unroll": NO_UNROLL if gpu else {}, "xla": {}}[variant]
    evaluation = training if trainer.evaluation_options else {}
    key = jax.random.PRNGKey(0)
    like = jax.eval_shape(trainer.init, key)
    return config, {"init": (jax.jit(trainer.init, compiler_options=training), (key,)),
                    "chunk": (jax.jit(trainer.chunk, compiler_options=training), (like,)),
                    "evaluation": (jax.jit(trainer.evaluate_policy, compiler_options=evaluation), (like.sac, key))}


def compile_parts(kind: str, variant: str, overrides: dict) -> dict:
    """Seconds tracing the three programs, then compiling them side by side (the slowest, and each
    one's), init's seconds, and milliseconds per env step of the chunk and of the evaluation."""
    config, programs = variant_programs(kind, variant, overrides)
    timed = Phases()
    t0 = time.perf_counter()
    lowered = {name: fn.lower(*a) for name, (fn, a) in programs.items()}
    t1 = time.perf_counter()
    compiled = compile_all(lowered, timed)
    row = {"kind": kind, "variant": variant, "trace_s": t1 - t0, "compile_s": time.perf_counter() - t1,
           **{f"compile_{name}_s": timed.seconds[f"compiling {name}"] for name in programs}}
    key = jax.random.PRNGKey(0)
    row["init_s"] = time_fn(compiled["init"], key, repeats=1)
    state = compiled["init"](key)
    row["chunk_ms"] = 1e3 * time_fn(compiled["chunk"], state, repeats=3) / config.steps_per_chunk
    row["evaluation_ms"] = 1e3 * time_fn(compiled["evaluation"], state.sac, key, repeats=3) / config.episode_length
    return row


def mode_compile(args) -> dict:
    overrides, kinds, variants = dict(args.overrides), kind_list(args.kinds), kind_list(args.variants)
    rows = []
    for kind in kinds:
        for variant in variants:  # saved per row, so a time limit keeps those before
            rows.append(compile_parts(kind, variant, overrides))
            write_json(args, {"compile": rows, "overrides": overrides})
            print(f"  {kind} {variant}: " + ", ".join(f"{k} {v:.2f}" for k, v in rows[-1].items()
                                                   if isinstance(v, float)), flush=True)
    keys = [k for k in rows[0] if k not in ("kind", "variant")]
    print(f"\nthe CLI's programs: trace s (all three), compile s (side by side), init s, ms per env step "
          f"({device_name()})")
    print(f"{'':<22}" + "".join(f"{r['kind'] + ' ' + r['variant']:>22}" for r in rows))
    for k in keys:
        print(f"{k:<22}" + "".join(f"{r[k]:>22.3f}" for r in rows))
    return {"compile": rows, "overrides": overrides}


def mode_quantum(args) -> dict:
    overrides = {"env": "walker2d", "quantum": True, "total_steps": args.steps, "eval_episodes": 16,
                 **dict(args.overrides)}
    config = with_env_defaults(Config(), overrides)
    validate(config)
    result = train_ours(config, args.steps // args.evals, seconds=args.seconds)
    print(f"\nquantum SAC {config.env} ({device_name()}): {result['sps']:,.0f} env steps/s, "
          f"final eval return {result['curve'][-1]['eval_return']:.1f} at {result['env_steps']:,} steps")
    return {"quantum": result, "config": dataclasses.asdict(config)}


# ------------------------------------------------------------------ profile





def time_fn(fn, *args, repeats: int = 5) -> float:
    """Median seconds of a call, after one call that compiles and warms up."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def profile_config(quantum: bool, overrides: dict) -> Config:
    """The walker2d config profile times (brax's notebook settings), with the given overrides."""
    return with_env_defaults(Config(), {"env": "walker2d", **BRAX_CONFIG, "quantum": quantum,
                                        "total_steps": 10**6, **overrides})


# profile's kinds: the actor, and what a QPU would do to it (the quantum actor's hardware options).
KINDS = {"classical": {"quantum": False}, "quantum": {"quantum": True},
         "shots": {"quantum": True, "shots": 1000}, "depolarizing": {"quantum": True, "depolarizing": 1e-3},
         "parameter-shift": {"quantum": True, "shots": 1000, "shots_gradient": "parameter-shift"}}


def profile_kind(kind: str, overrides: dict) -> dict:
    """Seconds per vectorised env step spent in each part of the training step, and kernels."""
    options = {k: v for k, v in KINDS[kind].items() if k != "quantum"}
    config = profile_config(KINDS[kind]["quantum"], {**options, **overrides})
    validate(config)
    # Every part compiles as the CLI compiles the step, so that the parts add up to what users run.
    trainer = make_train(config)
    state = jit(trainer.init)(jax.random.PRNGKey(0))
    sac, g, steps = trainer.sac, config.updates_per_step, config.steps_per_chunk
    batches = replay.sample(state.buffer, jax.random.PRNGKey(1), (g, config.batch_size))
    one_batch = jax.tree_util.tree_map(lambda x: x[:1], batches)
    key = jax.random.PRNGKey(2)

    def actor_grad(s, batch):
        def loss(p):
            mean, log_std = sac.actor.apply(p, batch.obs, rngs={"shots": key})  # used by --shots only
            return jnp.sum(mean) + jnp.sum(log_std)
        return tree_sum(jax.grad(loss)(s.actor_params))  # every leaf: XLA may drop unused ones

    def critic_grad(s, batch):
        loss = lambda p: jnp.sum(sac.critic.apply(p, batch.obs, batch.action))  # noqa: E731
        return tree_sum(jax.grad(loss)(s.critic_params))

    def per_update(pass_of):
        """Seconds of one pass, from g of them in one program (as the step runs them)."""
        @jit
        def run(sac_state):
            return jax.lax.scan(lambda acc, b: (acc + pass_of(sac_state, b), None), 0.0, batches)[0]
        return time_fn(run, state.sac) / g

    def compiled(fn, *args):
        # XLA's default compile, whatever concurrent graphs would do to the optimised HLO.
        return jax.jit(fn).lower(*args).compile()

    first = jax.tree_util.tree_map(lambda x: x[0], batches)
    actions = jnp.zeros((config.num_envs, trainer.env.action_size))
    env_steps = env_steps_alone(trainer, steps)
    updates = jit(lambda s: sac.update_many(s, batches, key)[0])
    update = compiled(sac.update_many, state.sac, one_batch, key)
    return {
        "kind": kind,
        "full_step_s": time_fn(jit(trainer.chunk), state, repeats=3) / steps,
        "env_step_s": time_fn(env_steps, state.env_state, actions) / steps,
        "sac_updates_per_env_step_s": time_fn(updates, state.sac),
        "kernels_per_update": kernel_count(update),
        "chain_kernels_per_update": longest_chain(update),
        "actor_fwd_bwd_per_update_s": per_update(actor_grad),
        "critic_fwd_bwd_per_update_s": per_update(critic_grad),
        "actor_fwd_bwd_kernels": kernel_count(compiled(actor_grad, state.sac, first)),
        "critic_fwd_bwd_kernels": kernel_count(compiled(critic_grad, state.sac, first)),
    }


def mode_profile(args) -> dict:
    overrides, kinds = dict(args.overrides), kind_list(args.kinds)
    rows = []
    for kind in kinds:  # printed and saved per kind, so a time limit keeps the first
        rows.append(profile_kind(kind, overrides))
        print_profile(rows, overrides)
        write_json(args, {"profile": rows, "overrides": overrides})
    return {"profile": rows, "overrides": overrides}


def print_profile(rows: list, overrides: dict) -> None:
    keys = list(dict.fromkeys(k for r in rows for k in r if k != "kind"))
    graphs = "concurrent CUDA graphs" if cuda_graphs.compiler_options() else "XLA's defaults"
    print(f"\nper-part time per env step, {overrides.get('env', 'walker2d')}, brax config "
          f"{json.dumps(overrides) if overrides else ''} "
          f"({device_name()}, {graphs}), ms; kernels: work-launching ops of XLA's default compile")
    print(f"{'part':<30}" + "".join(f"{r['kind']:>16}" for r in rows))
    for k in keys:
        scale, fmt = (1, ">16d") if "kernels" in k else (1e3, ">16.3f")
        print(f"{k:<30}" + "".join(format(scale * r[k], fmt) if k in r else f"{'-':>16}" for r in rows), flush=True)


def kind_list(kinds: str) -> list[str]:
    return [k for k in kinds.split(",") if k]


def _overrides(text: str) -> dict:
    """--overrides: a JSON object of Config fields."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"not JSON ({err.msg})") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError("give a JSON object of Config fields, e.g. '{\"batch_size\": 256}'")
    fields = {f.name: f for f in dataclasses.fields(Config)}
    unknown = sorted(set(value) - set(fields))
    if unknown:
        raise argparse.ArgumentTypeError(f"no Config field {', '.join(unknown)}")
    # Typed here, as the CLI's flags are: validate compares numbers, and a string there is a TypeError.
    for name, v in value.items():
        default = field_default(fields[name])
        ok, what = _JSON_TYPES[next(t for t in _JSON_TYPES if isinstance(default, t))]
        if not ok(v):
            raise argparse.ArgumentTypeError(f"{name} takes {what}, got {json.dumps(v)}")
    # As the CLI's flags parse them: a float field's integer as a float, a list as a tuple.
    return {k: tuple(v) if isinstance(v, list) else float(v) if isinstance(field_default(fields[k]), float) else v
            for k, v in value.items()}


def _integer(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


# A Config field's JSON value by its default's type (bool before int: a bool is an int).
_JSON_TYPES = {bool: (lambda v: isinstance(v, bool), "true or false"),
               int: (_integer, "an integer"),
               float: (lambda v: _integer(v) or isinstance(v, float), "a number"),
               str: (lambda v: isinstance(v, str), "a string"),
               tuple: (lambda v: isinstance(v, list) and all(map(_integer, v)), "a list of integers")}


def _seconds(text: str) -> float:
    value = float(text)
    if not value > 0:  # nan too; inf is no budget
        raise argparse.ArgumentTypeError(f"must be positive, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("mode", choices=["brax", "quantum", "profile", "eval", "compile"])
    # None: not given, so that a mode which ignores a flag refuses it (MODE_FLAGS, DEFAULTS)
    parser.add_argument("--steps", type=positive_int, default=None,
                        help="env steps to train (brax, quantum; default: 1,000,000)")
    parser.add_argument("--evals", type=positive_int, default=None,
                        help="evaluations over the run (brax, quantum; default: 10)")
    parser.add_argument("--seconds", type=_seconds, default=None, help="training-time budget (quantum; default: none)")
    parser.add_argument("--overrides", type=_overrides, default={}, help="JSON dict of Config overrides for our trainer")
    parser.add_argument("--baseline", action="store_true",
                        help="brax mode: also train ours at the product's defaults first (no --overrides), "
                             "for both ratios from one command")
    parser.add_argument("--kinds", default=None,
                        help=f"profile: comma list of {', '.join(KINDS)} (shots: 1000; depolarizing: 1e-3 per gate; "
                             "parameter-shift: 1000 shots, gradients by the shift rule); eval and compile: of "
                             f"{', '.join(EVAL_KINDS)} (quantum-xla: the circuit as XLA ops, not the Pallas kernel); "
                             "default: classical,quantum")
    parser.add_argument("--variants", default=None,
                        help=f"compile: comma list of {', '.join(COMPILE_VARIANTS)} (cli: as qdrl-train compiles; "
                             "no-unroll: loops of known length left as loops in the CUDA graphs; xla: plain scans "
                             "under XLA's defaults); default: cli")
    parser.add_argument("--out", type=output_file, default="bench_out/sac.json", help="JSON path")
    return parser


# The modes that read each flag, and the defaults of those left unset.
MODE_FLAGS = {"steps": ("brax", "quantum"), "evals": ("brax", "quantum"), "seconds": ("quantum",),
              "baseline": ("brax",), "kinds": ("profile", "eval", "compile"), "variants": ("compile",)}
DEFAULTS = {"steps": 1_000_000, "evals": 10, "seconds": float("inf"), "kinds": "classical,quantum", "variants": "cli"}
# The comma-list flags: the names each mode takes.
LISTED = {"kinds": {"profile": KINDS, "eval": EVAL_KINDS, "compile": EVAL_KINDS},
          "variants": {"compile": COMPILE_VARIANTS}}


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name, modes in MODE_FLAGS.items():
        if getattr(args, name) not in (None, False) and args.mode not in modes:
            listed = " and ".join(modes) if len(modes) < 3 else f"{', '.join(modes[:-1])} and {modes[-1]}"
            parser.error(f"--{name} applies to {listed} mode{'s' if len(modes) > 1 else ''} only")
        if getattr(args, name) is None:
            setattr(args, name, DEFAULTS[name])
    if args.mode == "brax" and args.overrides.get("env", "walker2d") != "walker2d":
        parser.error("brax mode compares walker2d only: brax's SAC trains its own walker2d")
    for name, by_mode in LISTED.items():
        known, given = by_mode.get(args.mode), kind_list(getattr(args, name))
        if known is not None and (not given or set(given) - set(known)):
            parser.error(f"{args.mode}: --{name} takes a comma list of {', '.join(known)}")
    use_training_precision()  # the float32 matmul precision qdrl-train runs at
    modes = {"brax": mode_brax, "quantum": mode_quantum, "profile": mode_profile, "eval": mode_eval,
             "compile": mode_compile}
    try:
        result = modes[args.mode](args)
    except ConfigError as err:  # each mode validates its configs before training
        parser.error(str(err))
    write_json(args, result)
    print(f"wrote {args.out}")
    return 0


def write_json(args, result: dict) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"mode": args.mode, "device": device_name(), "jax": jax.__version__,
                   "matmul_precision": jax.config.jax_default_matmul_precision, **result}, f, indent=2)


if __name__ == "__main__":
    raise SystemExit(main())
