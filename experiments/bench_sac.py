"""SAC throughput and learning on the GPU: ours vs brax's own SAC, quantum SAC, and where time goes.

  python experiments/bench_sac.py brax      # classical walker2d, ours vs brax.training sac, same config
  python experiments/bench_sac.py quantum   # quantum walker2d for --seconds, eval return curve
  python experiments/bench_sac.py profile   # per-part timings: env, critic update, actor update (both kinds)

Each mode prints a table and writes JSON to --out. SPS counts env transitions (summed over
envs) per second of training, compile and evaluation time excluded. brax mode saves its JSON
after our run and again at each of brax's evaluations, so a time limit that cuts brax's run
still leaves the ratio at the steps it reached ("complete": false). --env-options (JSON) passes
envs.make options to our trainer's envs only, e.g. '{"solver_loop": "fixed"}'; --baseline first
trains ours at the product's defaults too ("ours_baseline", "baseline_speedup").
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from optax.tree_utils import tree_sum

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from hlo_kernels import kernel_count  # noqa: E402  (experiments/, the script's own folder)
from qdrl_jax import envs, graphs, replay  # noqa: E402
from qdrl_jax.config import Config  # noqa: E402
from qdrl_jax.train import make_train, with_env_defaults  # noqa: E402
from qdrl_jax.validate import validate  # noqa: E402

# brax's training-notebook SAC settings (issue 4), shared by both trainers.
BRAX_CONFIG = dict(num_envs=128, batch_size=128, updates_per_step=32, actor_lr=6e-4, critic_lr=6e-4,
                   alpha_lr=6e-4, gamma=0.997, reward_scale=5.0, learning_starts=8192, buffer_size=1_000_000)


@contextlib.contextmanager
def env_options_for_ours(options: dict):
    """Within the block, every env our trainer builds gets `options` (train.make_env calls envs.make
    through the module); brax's trainer builds its env outside the block."""
    make = envs.make
    envs.make = lambda name, **kw: make(name, **{**kw, **options})
    try:
        yield
    finally:
        envs.make = make


def split_env_options(options: dict) -> tuple[dict, dict]:
    """(the step options, which are Config fields as the CLI's flags set them, so validate checks
    them and the JSON records them with the config; the rest, e.g. ls_iterations, which reach the
    envs through env_options_for_ours)."""
    step = {k: v for k, v in options.items() if k in envs.STEP_CHOICES}
    return step, {k: v for k, v in options.items() if k not in step}


def device_name() -> str:
    return jax.devices()[0].device_kind


def train_ours(config: Config, eval_every_steps: int, seconds: float = float("inf"), name: str = "ours") -> dict:
    trainer = make_train(config)
    key = jax.random.PRNGKey(config.seed)
    t0 = time.perf_counter()
    options = graphs.compiler_options(config.gpu_graphs)  # as the CLI compiles them
    state = jax.block_until_ready(jax.jit(trainer.init, compiler_options=options)(key))
    prefill_s = time.perf_counter() - t0
    print(f"  {name} {config.kind}: init and prefill {prefill_s:.1f} s", flush=True)  # where a cut came
    chunk = jax.jit(trainer.chunk, donate_argnums=0, compiler_options=options).lower(state).compile()
    evaluate = jax.jit(trainer.evaluate, compiler_options=options)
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


def train_brax(total_steps: int, num_evals: int, env_options: dict, on_eval=lambda result: None) -> dict:
    if not hasattr(jax, "device_put_replicated"):  # removed in jax 0.11; brax 0.14.2 still calls it
        def device_put_replicated(x, devices):
            return jax.tree_util.tree_map(lambda a: jax.device_put(jnp.stack([a] * len(devices)), devices[0]), x)
        jax.device_put_replicated = device_put_replicated
    from brax.training.agents.sac import train as brax_sac

    from qdrl_jax import envs

    env = envs.make("walker2d", **env_options)._brax  # the same physics and solver settings as ours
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
        environment=env, num_timesteps=total_steps, episode_length=1000, num_envs=c["num_envs"],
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
    # --overrides reach ours only, for implementation knobs such as update_unroll.
    env_options = json.loads(args.env_options)
    step_options, other_options = split_env_options(env_options)
    config = brax_mode_config(args.steps, {**json.loads(args.overrides), **step_options})
    validate(config)  # the CLI's checks, e.g. the inline Cholesky under GPU graphs
    result = {"brax": None, "config": BRAX_CONFIG, "ours_config": dataclasses.asdict(config),
              "ours_env_options": env_options}
    if args.baseline:  # the product's defaults first, so the options' gain is measured on this card too
        baseline = brax_mode_config(args.steps, {})
        result["ours_baseline_config"] = dataclasses.asdict(baseline)
        result["ours_baseline"] = train_ours(baseline, args.steps // args.evals, name="ours, defaults,")
        write_json(args, result)
    with env_options_for_ours(other_options):
        result["ours"] = train_ours(config, args.steps // args.evals)
    write_json(args, result)

    def partial(theirs):  # saved at every brax eval: a time limit then leaves a same-command ratio
        write_json(args, {**result, "brax": theirs, **speedups(result, theirs)})

    theirs = {**train_brax(args.steps, args.evals + 1, {}, partial), "complete": True}
    ratios = speedups(result, theirs)
    runs = [("qdrl-jax", result["ours"], ratios["speedup"])]
    if "baseline_speedup" in ratios:
        runs.insert(0, ("qdrl-jax, defaults", result["ours_baseline"], ratios["baseline_speedup"]))
    print(f"\n{'trainer':<20}{'env steps/s':>14}{'final eval return':>20}{'speed-up':>10}  ({device_name()})")
    for name, r, ratio in runs + [("brax sac", theirs, 1.0)]:
        print(f"{name:<20}{r['sps']:>14,.0f}{r['curve'][-1]['eval_return']:>20.1f}{ratio:>9.2f}x")
    return {**result, "brax": theirs, **ratios}


def mode_quantum(args) -> dict:
    overrides = {"env": "walker2d", "quantum": True, "total_steps": args.steps, "eval_episodes": 16,
                 **json.loads(args.overrides)}
    config = with_env_defaults(Config(), overrides)
    result = train_ours(config, args.steps // args.evals, seconds=args.seconds)
    print(f"\nquantum SAC walker2d ({device_name()}): {result['sps']:,.0f} env steps/s, "
          f"final eval return {result['curve'][-1]['eval_return']:.1f} at {result['env_steps']:,} steps")
    return {"quantum": result, "config": dataclasses.asdict(config)}


def time_fn(fn, *args, repeats: int = 5) -> float:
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


def profile_kind(quantum: bool, overrides: dict, unrolls=(1, 8, 32)) -> dict:
    """Seconds per vectorised env step spent in each part of the fused step."""
    config = profile_config(quantum, overrides)
    # Every timed part compiles as the CLI compiles the step (concurrent CUDA graphs on a GPU, unless
    # the overrides turn gpu_graphs off), so that the parts add up to the step users run.
    jit = functools.partial(jax.jit, compiler_options=graphs.compiler_options(config.gpu_graphs))
    trainer = make_train(config)
    state = jit(trainer.init)(jax.random.PRNGKey(0))
    sac, g, steps = trainer.sac, config.updates_per_step, config.steps_per_chunk
    batches = replay.sample(state.buffer, jax.random.PRNGKey(1), (g, config.batch_size))
    key = jax.random.PRNGKey(2)
    # The policy noise of every update, drawn up front as update_many draws it: [g, 2, B, A].
    noise = jax.random.normal(key, (g, 2) + batches.action.shape[1:], batches.action.dtype)

    @jit
    def updates(sac_state):
        return sac.update_many(sac_state, batches, key)[0]

    # Kernel counts come from XLA's default compile, comparable with the earlier ones whatever
    # the command buffers do to the optimised HLO.
    one_update = jax.jit(sac.update).lower(state.sac, jax.tree_util.tree_map(lambda x: x[0], batches), key)

    def one_loss(loss_of):
        @jit
        def run(sac_state):
            def body(carry, xs):
                return carry + loss_of(sac_state, *xs), None
            return jax.lax.scan(body, 0.0, (batches, noise))[0]
        return time_fn(run, state.sac) / g

    def actor_grad(s, batch, eps):
        def loss(p):
            mean, log_std = sac.actor.apply(p, batch.obs)
            return jnp.sum(mean) + jnp.sum(log_std)
        return tree_sum(jax.grad(loss)(s.actor_params))  # every leaf: XLA may drop unused ones

    def critic_grad(s, batch, eps):
        loss = lambda p: jnp.sum(sac.critic.apply(p, batch.obs, batch.action))  # noqa: E731
        return tree_sum(jax.grad(loss)(s.critic_params))

    def actor_update(s, batch, eps):  # the actor's share of an update, built from what sac.update runs
        # (on the raw batch: normalising it would not change the work)
        params, _, loss = sac.actor_update(s, batch, eps[0], eps[1])
        return tree_sum(params) + loss

    def pass_kernels(loss_of):
        batch, eps = jax.tree_util.tree_map(lambda x: x[0], (batches, noise))
        return kernel_count(jax.jit(loss_of).lower(state.sac, batch, eps).compile())

    env_step = jit(lambda es, a: trainer.env_steps(es, a, steps))
    actions = jnp.zeros((config.num_envs, trainer.env.action_size))
    chunk_times = {}
    for unroll in unrolls:
        variant = make_train(dataclasses.replace(config, update_unroll=unroll))
        chunk_times[f"full_step_unroll{unroll}_s"] = time_fn(jit(variant.chunk), state, repeats=3) / steps
    return {
        "kind": config.kind,
        "gpu_graphs": config.gpu_graphs,
        **chunk_times,
        "env_step_s": time_fn(env_step, state.env_state, actions) / steps,
        "sac_updates_per_env_step_s": time_fn(updates, state.sac),
        "kernels_per_update": kernel_count(one_update.compile()),
        "actor_fwd_bwd_per_update_s": one_loss(actor_grad),
        "critic_fwd_bwd_per_update_s": one_loss(critic_grad),
        "actor_update_per_update_s": one_loss(actor_update),
        "actor_fwd_bwd_kernels": pass_kernels(actor_grad),
        "critic_fwd_bwd_kernels": pass_kernels(critic_grad),
        "actor_update_kernels": pass_kernels(actor_update),
    }


def mode_profile(args) -> dict:
    overrides = json.loads(args.overrides)
    # Each unroll compiles a whole chunk (~1 min on a GPU): never the same one twice.
    unrolls = tuple(dict.fromkeys(int(u) for u in args.unrolls.split(",") if u))
    kinds = [k for k in args.kinds.split(",") if k]
    if set(kinds) - {"classical", "quantum"}:
        raise SystemExit("--kinds takes classical and/or quantum")
    rows = []
    for kind in kinds:  # printed and saved per kind, so a time limit keeps the first
        rows.append(profile_kind(kind == "quantum", overrides, unrolls))
        print_profile(rows, overrides)
        write_json(args, {"profile": rows})
    return {"profile": rows}


def print_profile(rows: list, overrides: dict) -> None:
    keys = list(dict.fromkeys(k for r in rows for k in r if k not in ("kind", "gpu_graphs")))
    graphs_on = ", ".join(f"{r['kind']} {'on' if r['gpu_graphs'] else 'off'}" for r in rows)
    print(f"\nper-part time per env step, walker2d, brax config {overrides or ''} ({device_name()}; "
          f"gpu_graphs: {graphs_on}, used on GPUs only), ms")
    print(f"{'part':<30}" + "".join(f"{r['kind']:>12}" for r in rows))
    for k in keys:
        scale, fmt = (1, ">12d") if "kernels" in k else (1e3, ">12.3f")
        print(f"{k:<30}" + "".join(format(scale * r[k], fmt) if k in r else f"{'-':>12}" for r in rows), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("mode", choices=["brax", "quantum", "profile"])
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--evals", type=int, default=10)
    parser.add_argument("--seconds", type=float, default=float("inf"), help="training-time budget (quantum)")
    parser.add_argument("--overrides", default="{}", help="JSON dict of Config overrides")
    parser.add_argument("--env-options", default="{}",
                        help="JSON dict of envs.make options for our trainer's envs (brax mode; brax's env keeps its own)")
    parser.add_argument("--baseline", action="store_true",
                        help="brax mode: also train ours at the product's defaults first (no --overrides or "
                             "--env-options), for both ratios from one command")
    parser.add_argument("--unrolls", default="1,8", help="update_unroll values whose full step profile times (empty: none)")
    parser.add_argument("--kinds", default="classical,quantum", help="actor kinds profiled, in this order")
    parser.add_argument("--out", default="bench_out/sac.json")
    args = parser.parse_args()
    if args.mode != "brax" and (json.loads(args.env_options) or args.baseline):
        parser.error("--env-options and --baseline apply to brax mode only")
    write_json(args, {"brax": mode_brax, "quantum": mode_quantum, "profile": mode_profile}[args.mode](args))


def write_json(args, result: dict) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump({"mode": args.mode, "device": device_name(), "jax": jax.__version__, **result}, f, indent=2)


if __name__ == "__main__":
    main()
