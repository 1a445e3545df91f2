"""Env steps/s of qdrl_jax.envs with random actions, and walker2d's step variants: speed and physics.

Parts (--parts):
  throughput  every env x every --num-envs, each env's default step
  step        walker2d at the largest --num-envs: its default step against each variant,
              timed round-robin so that both see the same machine state
  physics     walker2d: the one-step error of each variant against MJX's own step at the
              XML's solver settings ("xml"), from the same states along the variant's own
              random-action rollout, and that rollout's statistics

Variants (--variants; envs.make options):
  xml               MJX's own step at brax's walker2d XML solver settings (50 line-search steps)
  mjx_step          MJX's own step (Newton while loop, jax.scipy Cholesky) at the env's settings
  default           the env's default step (Newton loop of fixed length, inlined Cholesky)
  explicit_damping  the default step with explicit joint damping (one factorisation less)
  ls3               the default step with 3 line-search steps instead of 4

Each timing jits a lax.scan of K vmapped steps, reports its compile time apart, and takes the
median of a few repeats after a warm-up.

  python benchmarks/bench_envs.py                                 # everything (GPU)
  python benchmarks/bench_envs.py --parts throughput --envs walker2d --num-envs 4096
  python benchmarks/bench_envs.py --parts physics --variants mjx_step,default
  python benchmarks/bench_envs.py --quick                         # CPU smoke run

Prints a table per part and writes JSON to --out, rewritten after every row, so a run cut short
keeps what it measured.
"""

import argparse
import json
import os
import sys
import time

import jax
import mujoco
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from qdrl_jax import envs  # noqa: E402
from qdrl_jax.flags import Parser, output_file, positive_int, positive_ints  # noqa: E402

VARIANTS = {
    "xml": dict(mjx_step=True, solver_iterations=4, ls_iterations=50, euler_damping=True),
    "mjx_step": dict(mjx_step=True),
    "default": {},
    "explicit_damping": dict(euler_damping=False),
    "ls3": dict(ls_iterations=3),
}
TIMED = ("mjx_step",)  # the step part's variants unless --variants says otherwise


def _random_rollout(env, num_envs, steps):
    def run(state, key):
        def body(s, k):
            a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            return jax.vmap(env.step)(s, a), None
        return jax.lax.scan(body, state, jax.random.split(key, steps))[0]
    return run


def prepare(name, num_envs, steps, **options):
    """Compiles (timed) and warms up one scan; returns a record that `time_rounds` fills in."""
    env = envs.make(name, **options)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), num_envs))
    t0 = time.perf_counter()
    run = jax.jit(_random_rollout(env, num_envs, steps)).lower(state, jax.random.PRNGKey(1)).compile()
    compile_s = time.perf_counter() - t0
    state = jax.block_until_ready(run(state, jax.random.PRNGKey(1)))
    return dict(env=name, num_envs=num_envs, steps=steps, options=options, compile_s=compile_s, times_s=[],
                _run=run, _state=state)


def time_rounds(records, repeats):
    """Round-robin repeats, so variants compared with each other see the same machine state."""
    for i in range(repeats):
        for r in records:
            t0 = time.perf_counter()
            r["_state"] = jax.block_until_ready(r["_run"](r["_state"], jax.random.PRNGKey(2 + i)))
            r["times_s"].append(time.perf_counter() - t0)
    for r in records:
        r["steps_per_s"] = r["num_envs"] * r["steps"] / float(np.median(r["times_s"][-repeats:]))
        r["nonfinite_resets"] = int(r["_state"].metrics.nonfinite_resets.sum())


def physics_check(variant, num_envs, steps):
    """Walker2d under `variant` (random actions); each step also re-stepped with "xml"."""
    env = envs.make("walker2d", **VARIANTS[variant])
    ref = envs.make("walker2d", **VARIANTS["xml"])

    def run(key):
        def body(s, k):
            a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0, maxval=1.0)
            s2 = jax.vmap(env.step)(s, a)
            r2 = s2 if variant == "xml" else jax.vmap(ref.step)(s, a)
            return s2, (s.obs, s2.final_obs, r2.final_obs, s2.reward, r2.reward, s2.done, s2.valid)
        s0 = jax.vmap(env.reset)(jax.random.split(key, num_envs))
        return jax.lax.scan(body, s0, jax.random.split(key, steps))[1]

    obs0, obs, ref_obs, rew, ref_rew, done, valid = (np.asarray(x, np.float64) for x in jax.jit(run)(jax.random.PRNGKey(3)))
    ok = valid > 0
    pos, vel = slice(0, 8), slice(8, 17)  # walker obs: torso height and qpos[2:], clipped qvel
    pos_err = np.abs(obs[..., pos] - ref_obs[..., pos]).max(-1)[ok]
    vel_err = np.abs(obs[..., vel] - ref_obs[..., vel]).max(-1)[ok]
    dvel = np.linalg.norm(ref_obs[..., vel] - obs0[..., vel], axis=-1)[ok]
    rel = np.linalg.norm(obs[..., vel] - ref_obs[..., vel], axis=-1)[ok] / np.maximum(dvel, 1e-3)
    rew_err = np.abs(rew - ref_rew)[ok]
    q = lambda x: {"median": float(np.median(x)), "p99": float(np.percentile(x, 99)), "max": float(x.max())}  # noqa: E731
    return dict(variant=variant, options=VARIANTS[variant], num_envs=num_envs, steps=steps,
                one_step_vs_xml=dict(qpos_abs=q(pos_err), qvel_abs=q(vel_err), qvel_change_rel=q(rel), reward_abs=q(rew_err)),
                rollout=dict(mean_reward=float(rew[ok].mean()), episodes_per_1k_steps=float(1e3 * done.sum() / ok.sum()),
                             mean_height=float(obs[..., 0][ok].mean()), mean_abs_qvel=float(np.abs(obs[..., vel])[ok].mean()),
                             invalid_fraction=float(1.0 - ok.mean())))


def main(argv=None) -> int:
    p = Parser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny sizes: a CPU smoke run of every part")
    p.add_argument("--out", type=output_file, default="bench_out/envs.json", help="JSON path")
    p.add_argument("--envs", default="walker2d,humanoid", help="throughput part: comma list of envs")
    p.add_argument("--num-envs", type=positive_ints, default="128,1024,4096", help="comma list of batch sizes")
    p.add_argument("--steps", type=positive_int, default=200, help="scan length K")
    p.add_argument("--repeats", type=positive_int, default=3)
    p.add_argument("--parts", default="throughput,step,physics")
    p.add_argument("--variants", help="comma list of walker2d variants for the step part (default: "
                                      f"{','.join(TIMED)}) and the physics part (default: all): {', '.join(VARIANTS)}")
    args = p.parse_args(argv)
    names = args.envs.split(",")
    if set(names) - set(envs.NAMES):  # the MJX envs make builds (config.ENVS also holds the point task)
        p.error(f"--envs takes a comma list of {', '.join(envs.NAMES)}")
    counts = args.num_envs
    steps, repeats, phys = args.steps, args.repeats, (256, 200)
    timed, checked = TIMED, tuple(VARIANTS)
    if args.variants:
        unknown = sorted(set(args.variants.split(",")) - set(VARIANTS))
        if unknown:
            p.error(f"unknown --variants {', '.join(unknown)}; choose from {', '.join(VARIANTS)}")
        timed = checked = tuple(args.variants.split(","))
    if args.quick:  # every part once, at toy sizes
        counts, steps, repeats, phys = [4], 4, 2, (4, 10)
        checked = checked if args.variants else ("mjx_step", "default")
    parts = set(args.parts.split(","))
    if parts - {"throughput", "step", "physics"}:
        p.error("--parts takes throughput, step, physics")
    dev = jax.devices()[0]
    report = dict(device_kind=dev.device_kind, platform=dev.platform, jax_version=jax.__version__,
                  mujoco_version=mujoco.__version__, args=vars(args), results=[], physics=[])

    def save():
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as f:
            json.dump(report, f, indent=2)

    def emit(record, part, label, baseline=None):
        row = {k: v for k, v in record.items() if not k.startswith("_")}
        row.update(part=part, label=label, times_s=list(row["times_s"]), baseline_steps_per_s=baseline and baseline["steps_per_s"])
        report["results"].append(row)
        save()
        ratio = f"{row['steps_per_s'] / baseline['steps_per_s']:10.2f}x" if baseline else ""
        print(f"{row['env']:9s} {row['num_envs']:6d}  {label:20s} {row['steps_per_s']:12,.0f} "
              f"{row['compile_s']:9.1f} {ratio}", flush=True)

    print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}, K={steps} steps, median of {repeats}")
    print(f"{'env':9s} {'envs':>6s}  {'variant':20s} {'env steps/s':>12s} {'compile s':>9s} {'vs default':>11s}")
    defaults = {}
    if "throughput" in parts:
        for name in names:
            for n in counts:
                defaults[name, n] = prepare(name, n, steps)
                time_rounds([defaults[name, n]], repeats)
                emit(defaults[name, n], "throughput", "default")
    todo = [v for v in timed if v != "default"]
    if "step" in parts and todo:
        largest = max(counts)
        base = defaults.get(("walker2d", largest)) or prepare("walker2d", largest, steps)
        records = [prepare("walker2d", largest, steps, **VARIANTS[v]) for v in todo]
        base = dict(base, times_s=[])  # re-timed alongside its variants
        time_rounds([base] + records, repeats)
        print(f"step: walker2d at {largest} envs, timed round-robin with the default")
        emit(base, "step", "default")
        for variant, record in zip(todo, records):
            emit(record, "step", variant, baseline=base)
    if "physics" in parts:
        print(f"\nwalker2d physics, {phys[0]} envs x {phys[1]} random-action steps, one step vs xml")
        print(f"{'variant':18s} {'qpos p99/max':>19s} {'qvel p99/max':>19s} {'rel dqvel p99':>13s} "
              f"{'reward/step':>11s} {'eps/1k steps':>12s} {'height':>7s}")
        for variant in checked:
            r = physics_check(variant, *phys)
            report["physics"].append(r)
            save()
            e, s = r["one_step_vs_xml"], r["rollout"]
            print(f"{variant:18s} {e['qpos_abs']['p99']:9.2e}/{e['qpos_abs']['max']:9.2e} "
                  f"{e['qvel_abs']['p99']:9.2e}/{e['qvel_abs']['max']:9.2e} {e['qvel_change_rel']['p99']:13.2e} "
                  f"{s['mean_reward']:11.3f} {s['episodes_per_1k_steps']:12.2f} {s['mean_height']:7.3f}", flush=True)
    save()
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
