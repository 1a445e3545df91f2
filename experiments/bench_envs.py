"""Env steps/s of qdrl_jax.envs with random actions, plus the cost of the auto-reset and of solver settings.

Each measurement jits a lax.scan of K vmapped steps, reports compile time
apart, and times the median of a few repeats after a warm-up.  Variants are
timed round-robin with the default they are compared to.

Parts (``--parts``):
  throughput  every env x every --num-envs, default options
  reset       largest num-envs: auto_reset "fast" (default) vs "full" vs "off"
  solver      walker2d, largest num-envs: the XML's solver settings vs tuned
  physics     walker2d: one-step error of each solver setting against the XML's
              settings from the same states along its own random-action
              rollout, and that rollout's statistics

  python experiments/bench_envs.py --out bench_envs.json            # GPU, ~15 compiles
  python experiments/bench_envs.py --parts throughput --envs walker2d --num-envs 4096
  python experiments/bench_envs.py --quick                          # CPU smoke run

The JSON is rewritten after every row, so a run cut short keeps what it measured.
"""

import argparse
import json
import time

import jax
import mujoco
import numpy as np

from qdrl_jax import envs

# brax's walker2d XML leaves MJX at these.
XML_SOLVER = dict(solver_iterations=4, ls_iterations=50, euler_damping=True)
SOLVER_VARIANTS = {
    "xml": XML_SOLVER,
    "tuned": {},
    "tuned_explicit_damping": dict(euler_damping=False),
    "tuned_ls3": dict(ls_iterations=3),  # one line-search step less: near, not equal (BENCHMARKS.md)
    # The trainer's walker2d step options (config.ENV_DEFAULTS): the same physics to f32 rounding.
    "tuned_fixed_inline": dict(solver_loop="fixed", cholesky="inline"),
}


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
    return dict(env=name, num_envs=num_envs, steps=steps, options=options, solver=env.solver,
                auto_reset=env.auto_reset, compile_s=compile_s, times_s=[], _run=run, _state=state)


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
    """Walker2d under `variant` (random actions); each step also re-stepped with the XML settings."""
    env = envs.make("walker2d", **SOLVER_VARIANTS[variant])
    ref = envs.make("walker2d", **XML_SOLVER)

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
    pos, vel = slice(0, 8), slice(8, 17)  # walker obs: qpos[1:], clipped qvel
    pos_err = np.abs(obs[..., pos] - ref_obs[..., pos]).max(-1)[ok]
    vel_err = np.abs(obs[..., vel] - ref_obs[..., vel]).max(-1)[ok]
    dvel = np.linalg.norm(ref_obs[..., vel] - obs0[..., vel], axis=-1)[ok]
    rel = np.linalg.norm(obs[..., vel] - ref_obs[..., vel], axis=-1)[ok] / np.maximum(dvel, 1e-3)
    rew_err = np.abs(rew - ref_rew)[ok]
    q = lambda x: {"median": float(np.median(x)), "p99": float(np.percentile(x, 99)), "max": float(x.max())}
    return dict(variant=variant, options=SOLVER_VARIANTS[variant], num_envs=num_envs, steps=steps,
                one_step_vs_xml=dict(qpos_abs=q(pos_err), qvel_abs=q(vel_err), qvel_change_rel=q(rel), reward_abs=q(rew_err)),
                rollout=dict(mean_reward=float(rew[ok].mean()), episodes_per_1k_steps=float(1e3 * done.sum() / ok.sum()),
                             mean_height=float(obs[..., 0][ok].mean()), mean_abs_qvel=float(np.abs(obs[..., vel])[ok].mean()),
                             invalid_fraction=float(1.0 - ok.mean())))


def summarize(rows):
    """Speed of the default relative to each variant timed alongside it."""
    for r in rows:
        if r["label"] != "default" and r.get("baseline_steps_per_s"):
            print(f"{r['env']} @ {r['num_envs']}: default runs at "
                  f"{r['baseline_steps_per_s'] / r['steps_per_s']:.2f}x the speed of {r['label']}")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="tiny CPU smoke run")
    p.add_argument("--out", help="write results as JSON here")
    p.add_argument("--envs", default="walker2d,humanoid")
    p.add_argument("--num-envs", default="128,1024,4096")
    p.add_argument("--steps", type=int, default=200, help="scan length K")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--parts", default="throughput,reset,solver,physics")
    p.add_argument("--variants", help="comma list of solver variants to time and physics-check (default: "
                                      "xml,tuned_explicit_damping timed, all checked): " + ", ".join(SOLVER_VARIANTS))
    args = p.parse_args()
    names = args.envs.split(",")
    counts = [int(n) for n in args.num_envs.split(",")]
    steps, repeats, phys = args.steps, args.repeats, (256, 200)
    reset_envs, solver_variants, physics_variants = names, ("xml", "tuned_explicit_damping"), list(SOLVER_VARIANTS)
    if args.variants:
        unknown = sorted(set(args.variants.split(",")) - set(SOLVER_VARIANTS))
        if unknown:
            p.error(f"unknown --variants {', '.join(unknown)}; choose from {', '.join(SOLVER_VARIANTS)}")
        solver_variants = physics_variants = tuple(args.variants.split(","))
    if args.quick:  # every code path once, at toy sizes
        counts, steps, repeats, phys = [4], 4, 2, (4, 10)
        reset_envs, solver_variants, physics_variants = names[:1], ("xml",), ("xml", "tuned")
    parts = args.parts.split(",")
    dev = jax.devices()[0]
    report = dict(device_kind=dev.device_kind, platform=dev.platform, jax_version=jax.__version__,
                  mujoco_version=mujoco.__version__, args=vars(args), results=[], physics=[])

    def save():
        if args.out:
            with open(args.out, "w") as f:
                json.dump(report, f, indent=2)

    def emit(record, label, baseline=None):
        row = {k: v for k, v in record.items() if not k.startswith("_")}
        row.update(label=label, times_s=list(row["times_s"]), baseline_steps_per_s=baseline and baseline["steps_per_s"])
        report["results"].append(row)
        save()
        print(f"{row['env']:9s} {row['num_envs']:6d}  {label:30s} {row['steps_per_s']:12,.0f} {row['compile_s']:9.1f}", flush=True)

    print(f"device: {dev.device_kind} ({dev.platform}), jax {jax.__version__}, K={steps} steps, median of {repeats}")
    print(f"{'env':9s} {'envs':>6s}  {'variant':30s} {'env steps/s':>12s} {'compile s':>9s}")
    largest, defaults = max(counts), {}
    if "throughput" in parts:
        for name in names:
            for n in counts:
                defaults[name, n] = prepare(name, n, steps)
                time_rounds([defaults[name, n]], repeats)
                emit(defaults[name, n], "default")
    variants = {name: [] for name in names}
    if "reset" in parts:
        for name in reset_envs:
            variants[name] += [(f"auto_reset={m}", dict(auto_reset=m)) for m in ("full", "off")]
    if "solver" in parts and "walker2d" in names:
        variants["walker2d"] += [(f"solver={v}", SOLVER_VARIANTS[v]) for v in solver_variants]
    for name, todo in variants.items():
        if not todo:
            continue
        base = defaults.get((name, largest)) or prepare(name, largest, steps)
        records = [prepare(name, largest, steps, **opts) for _, opts in todo]
        time_rounds([base] + records, repeats)  # the default is re-timed alongside its variants
        for (label, _), record in zip(todo, records):
            emit(record, label, baseline=base)
    summarize(report["results"])
    if "physics" in parts and "walker2d" in names:
        print(f"\nwalker2d physics, {phys[0]} envs x {phys[1]} random-action steps, one step vs XML solver settings")
        print(f"{'variant':24s} {'qpos p99/max':>19s} {'qvel p99/max':>19s} {'rel dqvel p99':>13s} "
              f"{'reward/step':>11s} {'eps/1k steps':>12s} {'height':>7s}")
        for variant in physics_variants:
            r = physics_check(variant, *phys)
            report["physics"].append(r)
            save()
            e, s = r["one_step_vs_xml"], r["rollout"]
            print(f"{variant:24s} {e['qpos_abs']['p99']:9.2e}/{e['qpos_abs']['max']:9.2e} "
                  f"{e['qvel_abs']['p99']:9.2e}/{e['qvel_abs']['max']:9.2e} {e['qvel_change_rel']['p99']:13.2e} "
                  f"{s['mean_reward']:11.3f} {s['episodes_per_1k_steps']:12.2f} {s['mean_height']:7.3f}", flush=True)
    if args.out:
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
