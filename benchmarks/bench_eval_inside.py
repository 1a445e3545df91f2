"""Can evaluations ride inside the training step? A measurement for issue 48, not a product script.

  python benchmarks/bench_eval_inside.py --slots 0,1,2 --out bench_out/eval_inside.json

On a GPU an evaluation (1,000 sequential env steps of a few envs) costs the env step's latency
1,000 times over, while in training the env step runs beside the 32 updates. This times the
chunk's training steps (Trainer.step in the trainer's loop) with S evaluation slots stepped inside
each: eval_episodes envs per slot, each slot acting deterministically with its own snapshot of the
policy, frozen while training goes on. S = 0 is the training alone. At walker2d's defaults with
--eval-every 12, an evaluation (1,000 steps) outlasts the 768 steps between two, so two slots
would overlap. It prints ms per training step for each S, beside the CLI's chunk and evaluation,
and writes JSON. The programs compile side by side, as the CLI's do.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench_sac import _overrides, device_name, jit, jit_evaluation, profile_config, time_fn  # noqa: E402
from qdrl_jax.compile_cache import compile_all  # noqa: E402
from qdrl_jax.precision import use_training_precision  # noqa: E402
from qdrl_jax.runlog import Phases  # noqa: E402
from qdrl_jax.train import make_train  # noqa: E402
from qdrl_jax.validate import validate  # noqa: E402


def evaluation_slots(trainer, slots: int):
    """(start, step): `start(sac_state, key)` puts a snapshot of the policy in each of `slots`
    slots and resets their envs as evaluate_policy resets its own (slot i from fold_in(key, i));
    `step(ev)` advances every slot's envs one step, accumulating returns as evaluate_policy does."""
    config, sac = trainer.config, trainer.sac
    if config.shots:
        raise ValueError("evaluation slots do not sample shots")
    e = config.eval_episodes
    v_reset, v_step = jax.vmap(jax.jit(trainer.env.reset)), jax.vmap(jax.jit(trainer.env.step))

    def start(sac_state, key):
        keys = jnp.concatenate([jax.random.split(jax.random.fold_in(key, i), e) for i in range(slots)])
        # What deterministic_policy reads: the evaluated actor, the observation statistics, hparams.
        policy = sac_state.replace(critic_params=None, target_critic_params=None, actor_opt=None,
                                   critic_opt=None, alpha_opt=None)
        snapshot = jax.tree_util.tree_map(lambda x: jnp.stack([x] * slots), policy)
        return {"env": v_reset(keys), "alive": jnp.ones(slots * e), "return": jnp.zeros(slots * e),
                "policy": snapshot}

    def step(ev):
        obs = ev["env"].obs.reshape(slots, e, -1)
        action = jax.vmap(sac.deterministic_policy)(ev["policy"], obs).reshape(slots * e, -1)
        env = v_step(ev["env"], action)
        live = ev["alive"] * env.valid
        return {**ev, "env": env, "alive": ev["alive"] * (1.0 - env.done), "return": ev["return"] + live * env.reward}

    return start, step


def steps_with_slots(trainer, slots: int, length: int):
    """(state, ev) -> (state, ev) after `length` training steps, each stepping the slots' envs too
    (for slots = 0 none: ev is None), in the trainer's loop over env steps."""
    step = evaluation_slots(trainer, slots)[1] if slots else None

    def body(carry, _):
        state, ev = carry
        state, _ = trainer.step(state, None)
        return (state, step(ev) if slots else ev), None

    return lambda state, ev: trainer.env_loop(body, (state, ev), length)[0]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--slots", default="0,1,2", help="comma list of slot counts (0: training alone)")
    parser.add_argument("--overrides", type=_overrides, default={}, help="JSON dict of Config overrides (walker2d)")
    parser.add_argument("--out", default="bench_out/eval_inside.json", help="JSON path")
    args = parser.parse_args(argv)
    counts = [int(s) for s in args.slots.split(",")]
    use_training_precision()
    config = profile_config(False, args.overrides)  # the CLI's walker2d config, as profile mode trains it
    validate(config)
    trainer = make_train(config)
    key = jax.random.PRNGKey(0)
    like = jax.eval_shape(trainer.init, key)
    steps = config.steps_per_chunk
    starts = {s: evaluation_slots(trainer, s)[0] if s else (lambda sac_state, key: None) for s in counts}
    programs = {"init": jit(trainer.init).lower(key), "chunk": jit(trainer.chunk).lower(like),
                "evaluation": jit_evaluation(trainer, trainer.evaluate_policy).lower(like.sac, key)}
    for s in counts:
        ev = jax.eval_shape(starts[s], like.sac, key)
        programs[f"slots {s}"] = jit(steps_with_slots(trainer, s, steps)).lower(like, ev)
    timed = Phases()
    compiled = compile_all(programs, timed)
    state = compiled["init"](key)
    rows = {"chunk_ms": 1e3 * time_fn(compiled["chunk"], state, repeats=3) / steps,
            "evaluation_ms": 1e3 * time_fn(compiled["evaluation"], state.sac, key, repeats=3) / config.episode_length}
    for s in counts:
        ev = jax.jit(starts[s])(state.sac, key) if s else None
        rows[f"slots_{s}_ms"] = 1e3 * time_fn(compiled[f"slots {s}"], state, ev, repeats=3) / steps
    result = {"device": device_name(), "jax": jax.__version__, "config": {"env": config.env, **args.overrides},
              "steps_per_chunk": steps, "eval_episodes": config.eval_episodes, "ms_per_step": rows,
              "compile_s": {k.removeprefix("compiling "): v for k, v in timed.seconds.items()}}
    print(f"ms per training step ({device_name()}): " + ", ".join(f"{k} {v:.3f}" for k, v in rows.items()))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
