"""S seeds x H hyper-parameter settings trained as ONE compiled program (`qdrl-sweep`'s core).

Static fields of Config (env, actor kind, qubits, layers, envs, batch, ...) select the program;
the vmappable ones (``config.VMAPPABLE``: learning rates, tau, gamma, reward scale, initial
alpha, the averaged actor's rate) live in the training state, so every member of the grid
shares a single ``jax.vmap`` of the trainer. ``make_sweep`` builds the jitted init, segment
(``segment_chunks`` chunks per call) and evaluation; qdrl_jax/sweep_cli.py drives them from
the host.

Each member is keyed exactly like ``qdrl-train --seed S`` (``PRNGKey(S)`` split into train and
eval keys, evaluation key folded with the chunk number), so a member equals its run alone.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from qdrl_jax import compile_cache, cuda_graphs, quantum, sharding
from qdrl_jax.config import VMAPPABLE, Config
from qdrl_jax.sac import default_hparams
from qdrl_jax.train import make_train, schedule
from qdrl_jax.validate import SEEDS, ConfigError, circuit_method, named_circuit_qubits, validate


class SweepError(Exception):
    """Bad sweep input: reported as one line on stderr with exit code 2."""


@dataclasses.dataclass(frozen=True)
class Member:
    index: int
    config_index: int
    seed: int
    swept: dict  # the grid values of this member (name -> float)
    config: Config  # the full config of the equivalent single run

    @property
    def name(self) -> str:
        return f"c{self.config_index}-s{self.seed}"

    @property
    def label(self) -> str:
        return config_label(self.swept)


class Sweep(NamedTuple):
    config: Config
    members: list
    trainer: Any
    segment_chunks: int
    num_segments: int
    init: Any  # jitted (train keys [M], hparams {name: [M]}) -> batched TrainState
    segment: Any  # jitted (state, n_active) -> (state, outputs [M, segment_chunks, ...]); donates state
    evaluate: Any  # jitted (state, eval keys [M], chunk) -> {name: [M, eval_episodes]}
    train_keys: jax.Array
    eval_keys: jax.Array
    hparams: dict
    masked: bool  # whether the segment skips chunks past n_active (a shorter last segment)
    compiler_options: dict  # jax.jit's options: "programs" (init, segment), "evaluation"


def config_label(swept: dict) -> str:
    return ", ".join(f"{k}={v:g}" for k, v in swept.items()) or "default"


def plan(config: Config, grid: dict[str, list[float]], seeds: list[int]) -> list[Member]:
    """Members in config-major order: every seed of grid point 0, then of grid point 1, ..."""
    static = sorted(set(grid) - set(VMAPPABLE))
    if static:
        raise SweepError(f"cannot sweep {', '.join(static)}: only {', '.join(VMAPPABLE)} can share one "
                         "compiled program; run one sweep per value of a static field")
    if len(set(seeds)) != len(seeds) or not seeds:
        raise SweepError(f"seeds must be distinct and non-empty, got {seeds}")
    if not all(s in SEEDS for s in seeds):  # plan validates one member per grid point, not each seed
        raise SweepError(f"seeds must lie in [0, 2^32), got {seeds[0]}..{seeds[-1]}" if len(seeds) > 3
                         else f"seeds must lie in [0, 2^32), got {seeds}")
    if "actor_ema" in grid and 0 in grid["actor_ema"] and any(grid["actor_ema"]):
        # Whether the averaged actor exists at all is static; rate 1 keeps it equal to the latest actor.
        raise SweepError("--actor-ema 0 (no averaged actor) cannot share a program with other rates: "
                         "use 1 as the control")
    names = [n for n in VMAPPABLE if n in grid]
    members = []
    for h, values in enumerate(itertools.product(*(grid[n] for n in names))):
        swept = {n: float(v) for n, v in zip(names, values)}
        for seed in seeds:
            cfg = dataclasses.replace(config, seed=int(seed), **swept)
            members.append(Member(len(members), h, int(seed), swept, cfg))
    for m in members[::len(seeds)]:  # a seed changes nothing else validate checks
        try:
            validate(m.config)
        except ConfigError as err:
            raise SweepError(f"{m.label}: {err}" if m.swept else str(err)) from None  # a grid point, if any
    return members


def segment_fn(trainer, length: int, masked: bool = True):
    """``length`` chunks as one loop (the trainer's env_loop: a scan, or one of hidden length). With
    ``masked``, chunks at index >= n_active are skipped, so a shorter last segment reuses the same
    compiled program (n_active is not vmapped, so the cond stays a branch); without it n_active is
    ignored and XLA sees the plain loop of chunks."""

    def segment(state, n_active):
        if not masked:
            return trainer.env_loop(lambda s, _: trainer.chunk(s), state, length)
        _, out_shape = jax.eval_shape(trainer.chunk, state)

        def skip(s):
            return s, jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), out_shape)

        def body(s, i):
            return jax.lax.cond(i < n_active, trainer.chunk, skip, s)

        return trainer.env_loop(body, state, length, jnp.arange(length))

    return segment


def segment_length(config: Config, segment_chunks: int | None = None) -> int:
    """Chunks per compiled call: --segment-chunks, else --eval-every, else about 20 segments per
    run; SweepError where evaluations would fall inside a segment (they run between segments)."""
    n = schedule(config)[1]
    if segment_chunks is None:  # then evaluations fall between segments
        return max(1, min(config.eval_every if config.eval_every else math.ceil(n / 20), n))
    length = max(1, min(segment_chunks, n))
    ends = set(range(length, n + 1, length)) | {n}
    if config.eval_every and not set(range(config.eval_every, n + 1, config.eval_every)) <= ends:
        raise SweepError(f"--segment-chunks {segment_chunks} must divide --eval-every {config.eval_every}: "
                         "evaluations run between segments")
    return length


def make_sweep(config: Config, grid: dict | None = None, seeds=(0,), segment_chunks: int | None = None,
               compiler_options: dict | None = None) -> Sweep:
    """The members' compiled functions; ``compiler_options`` go to every jax.jit after the options
    of its kind of program (cuda_graphs.compiler_options, the trainer's evaluation_options)."""
    extra = compiler_options or {}
    compiler_options = {**cuda_graphs.compiler_options(), **extra}
    members = plan(config, dict(grid or {}), list(seeds))
    # The trainer of grid point 0: where the grid turns an averaged actor on, its state holds one.
    trainer = make_train(dataclasses.replace(config, **members[0].swept))
    n = trainer.num_chunks
    segment_chunks = segment_length(config, segment_chunks)
    masked = n % segment_chunks != 0
    evaluation_options = {**trainer.evaluation_options, **extra}
    keys = jnp.stack([jnp.stack(jax.random.split(jax.random.PRNGKey(m.seed))) for m in members])
    per_member = [default_hparams(m.config) for m in members]
    hparams = {k: jnp.stack([hp[k] for hp in per_member]) for k in per_member[0]}

    def evaluate(state, key, chunk):
        return trainer.evaluate(state, jax.random.fold_in(key, chunk))

    return Sweep(
        config=config, members=members, trainer=trainer, segment_chunks=segment_chunks,
        num_segments=math.ceil(n / segment_chunks),
        init=jax.jit(jax.vmap(trainer.init), compiler_options=compiler_options),
        segment=jax.jit(jax.vmap(segment_fn(trainer, segment_chunks, masked=masked), in_axes=(0, None)),
                        donate_argnums=0, compiler_options=compiler_options),
        evaluate=jax.jit(jax.vmap(evaluate, in_axes=(0, 0, None)), compiler_options=evaluation_options),
        train_keys=keys[:, 0], eval_keys=keys[:, 1], hparams=hparams, masked=masked,
        compiler_options={"programs": compiler_options, "evaluation": evaluation_options},
    )


def programs_config(sweep: Sweep) -> Config:
    """The config that decides what the sweep's programs compute: grid point 0's, with every
    vmappable field zeroed, as the programs take those values as arguments (hparams), and
    whether an averaged actor exists kept, as it is static (tests/test_sweep.py compares the
    lowered programs)."""
    config = sweep.members[0].config
    values = {name: 0.0 for name in VMAPPABLE if name != "actor_ema"}
    return dataclasses.replace(config, **values, actor_ema=float(bool(config.actor_ema)))


def programs_keys(sweep: Sweep, devices) -> dict[str, str]:
    """Each program's key for compile_cache's stored programs: its config and compile options, the
    members and the devices; the segment's also its loop (its length, and whether it masks
    chunks), on which init and the evaluation do not depend."""
    config, shapes = programs_config(sweep), {"members": len(sweep.members), "devices": [d.id for d in devices]}
    programs = compile_cache.programs_key(config, sweep.compiler_options, shapes)
    segment = compile_cache.programs_key(config, sweep.compiler_options,
                                         {**shapes, "segment_chunks": sweep.segment_chunks, "masked": sweep.masked})
    return {"init": programs, "segment": segment, "evaluation": programs}


def member_slice(tree, i: int):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def shardable_circuits(config: Config, member_count: int, devices=None, log=print) -> Config:
    """config, with "auto" resolved to the light cone where members are sharded over several devices
    and it would otherwise pick a Pallas kernel: XLA's SPMD partitioner cannot split a kernel (one
    opaque custom call), so it would gather the kernel's inputs and run every member's circuits
    on every device. The light cone is plain XLA and partitions. An explicit Pallas method is
    kept, with a warning."""
    n_devices = len(sharding.usable_devices(member_count, devices))
    methods = {circuit_method(config, n) for _, n in named_circuit_qubits(config)}
    if n_devices < 2 or not methods & quantum.PALLAS_METHODS:
        return config
    if config.circuit_method == "auto" and methods <= quantum.PALLAS_METHODS | {"lightcone"}:
        log(f"circuit simulator: lightcone instead of {', '.join(sorted(methods & quantum.PALLAS_METHODS))}, since "
            f"the members are sharded over {n_devices} devices and a Pallas kernel does not partition")
        return dataclasses.replace(config, circuit_method="lightcone")
    log(f"warning: --circuit-method {config.circuit_method} runs Pallas kernels, which XLA does not partition "
        f"over the {n_devices} devices: each runs every member's circuits (--circuit-method lightcone shards)")
    return config


if __name__ == "__main__":  # python -m qdrl_jax.sweep: the host driver, as qdrl-sweep
    from qdrl_jax.sweep_cli import main

    raise SystemExit(main())
