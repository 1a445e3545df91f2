"""The one frozen training configuration, its per-env defaults and their sources."""

from __future__ import annotations

import dataclasses
import json
from typing import Any

# Hyper-parameters that a sweep may vmap over (they enter the compiled program as arrays).
def _f(default, help_text: str):
    if isinstance(default, (list, tuple, dict)):
        return dataclasses.field(default_factory=lambda: default, metadata={"help": help_text})
    return dataclasses.field(default=default, metadata={"help": help_text})


VMAPPABLE = (
    "actor_lr", "critic_lr", "alpha_lr", "circuit_lr", "input_scale_lr", "head_lr",
    "tau", "gamma", "reward_scale", "init_alpha",
)


@dataclasses.dataclass(frozen=True)
class Config:
    # What to train.
    env: str = _f("walker2d", "environment: walker2d | humanoid | point (tiny CPU test task)")
    quantum: bool = _f(False, "quantum actor (re-uploading circuit + linear head)")
    quantum_critic: bool = _f(False, "quantum twin critics")
    n_qubits: int = _f(0, "0: one qubit per observation dim when obs_dim <= 32, else 17 with an encoder")
    n_layers: int = _f(2, "re-uploading layers L of the circuit")
    qubits_per_obs: bool = _f(False, "force n_qubits = obs_dim (e.g. 244 for humanoid), no encoder")
    circuit_method: str = _f("auto", "expvals method: auto | statevector | lightcone | heisenberg | heisenberg_kernel | heisenberg_fused | lightcone_kernel")
    seed: int = _f(0, "random seed (params, envs, exploration)")
    # Budget. Env steps count transitions summed over all envs (brax's convention).
    total_steps: int = _f(1_000_000, "env steps to train for, summed over envs (random prefill included)")
    num_envs: int = _f(128, "parallel MJX environments")
    steps_per_chunk: int = _f(64, "compiled steps per lax.scan chunk; host work happens between chunks")
    # SAC. Walker2d defaults follow brax's training-notebook SAC config (128 envs, batch 128,
    # 32 updates per env step, lr 6e-4, gamma 0.997, reward scaling 5, min replay 8192);
    # tau and the initial alpha of 1 follow brax's sac.train and CleanRL's sac_continuous_action.
    batch_size: int = _f(128, "replay minibatch size per gradient update")
    updates_per_step: int = _f(32, "gradient updates per vectorised env step")
    update_unroll: int = _f(1, "gradient updates unrolled per loop iteration (16: no faster on an H100, BENCHMARKS.md)")
    gpu_graphs: bool = _f(True, "on a GPU, compile to concurrent CUDA graphs (qdrl_jax/graphs.py); off: XLA's defaults")
    buffer_size: int = _f(1_000_000, "replay capacity in transitions")
    learning_starts: int = _f(8192, "random-action transitions collected before the first update")
    gamma: float = _f(0.997, "discount")
    tau: float = _f(0.005, "Polyak rate of the target critics")
    reward_scale: float = _f(5.0, "reward multiplier in the critic target")
    init_alpha: float = _f(1.0, "initial entropy temperature (auto-tuned to target entropy -|A|)")
    actor_uses_updated_critics: bool = _f(True, "actor loss against the critics after this update's critic step "
                                                "(CleanRL, SB3); off: those before it, as brax's sac.train (on an "
                                                "H200 its step took 8%% longer, though the two could overlap; BENCHMARKS.md)")
    overlap_env_step: bool = _f(False, "each step's updates sample the replay and observation statistics from before "
                                       "that step's transitions, so the env step and the updates are independent "
                                       "and concurrent GPU graphs may overlap them (data one env step staler)")
    merged_twin_critics: bool = _f(False, "classical twin critics as one module whose first-layer weight is stored "
                                          "[in, 2, width]: the same function, without the per-update weight "
                                          "transpose XLA adds on the GPU (untimed; BENCHMARKS.md)")
    # How MJX computes walker2d's and humanoid's step: the same physics to float32 rounding
    # (qdrl_jax/envs.py's options table and its tests), not the same speed. The class defaults
    # are MJX's own; ENV_DEFAULTS below gives walker2d's.
    solver_loop: str = _f("while", "MJX's Newton loop: while | fixed (a loop of solver_iterations trips) | unrolled "
                                   "(those trips and their line searches inlined)")
    cholesky: str = _f("library", "MJX's dense factorisations: library (jax.scipy) | inline (written out as "
                                  "scalar arithmetic XLA can fuse; walker2d only; under the GPU graphs only "
                                  "with --solver-loop fixed or unrolled, as with the while loop XLA fails "
                                  "(BENCHMARKS.md), and not with --env-loops scan)")
    substeps: str = _f("scan", "the physics substeps of an env step: scan (a loop, as brax) | unrolled")
    env_loops: str = _f("auto", "the loops over env steps (prefill, a chunk's steps, evaluation, a run's or "
                                "a sweep segment's chunks): scan (of known "
                                "length, which the GPU graphs unroll) | device (length hidden from XLA, so a "
                                "graph records the loop once) | auto (device where the env step records "
                                "whole: GPU graphs, --cholesky inline, --solver-loop fixed or unrolled)")
    actor_lr: float = _f(6e-4, "classical actor learning rate")
    critic_lr: float = _f(6e-4, "critic learning rate")
    alpha_lr: float = _f(6e-4, "entropy temperature learning rate")
    # Quantum actor parameter groups get their own rates (RL with circuits is fragile).
    circuit_lr: float = _f(3e-3, "variational angles theta")
    input_scale_lr: float = _f(3e-3, "re-uploading input scales lam")
    head_lr: float = _f(6e-4, "classical head (and encoder, when present)")
    hidden: tuple[int, ...] = _f((256, 256), "hidden widths of the classical MLPs, comma separated")
    log_std_min: float = _f(-5.0, "CleanRL's clamp of the tanh-Gaussian's log-std")
    log_std_max: float = _f(2.0, "upper clamp of the log-std")
    normalize_observations: bool = _f(True, "brax's default for SAC; needed for the circuit's angle map")
    # Episodes and evaluation.
    episode_length: int = _f(1000, "time limit (truncation, bootstrapped through)")
    eval_every: int = _f(0, "chunks between deterministic evaluations (0: only at the end)")
    eval_episodes: int = _f(16, "deterministic evaluation episodes, on separate envs")
    # Output.
    out: str = _f("", "run directory (default runs/<env>-<kind>-<seed>-<time>)")
    checkpoint_every: int = _f(20, "chunks between checkpoints (and one at the end)")
    max_checkpoints: int = _f(3, "checkpoints kept on disk")

    @property
    def kind(self) -> str:
        return "quantum" if self.quantum else "classical"

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Config":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown config keys: {', '.join(unknown)}")
        data = dict(data)
        if "hidden" in data:
            data["hidden"] = tuple(data["hidden"])
        return cls(**data)


# Defaults that differ by env; the CLI applies them unless a flag overrides the value.
ENV_DEFAULTS: dict[str, dict[str, Any]] = {
    # MJX's Newton loop of fixed length and the factorisations written out: the same physics to
    # f32 rounding, which contacts amplify (one-step qvel up to 1.4e-3 apart on the CPU, rollout
    # statistics equal), and with them the GPU graphs record the whole env step. On an H100 80GB
    # HBM3 that took the training step from 5.90 to 4.80 ms and ran 1.69x brax's trainer in one
    # command (BENCHMARKS.md, "The env step recorded whole"). On the 2-core CPU machine the env
    # step alone ran 16% slower; --solver-loop while --cholesky library give MJX's own step.
    # Humanoid's factorisations are too large to write out.
    "walker2d": {"solver_loop": "fixed", "cholesky": "inline"},
    # Brax's humanoid SAC settings (brax/training/learner.py era configs): larger replay and
    # reward scale 1 since humanoid rewards are already large per step.
    "humanoid": {"reward_scale": 1.0, "num_envs": 256, "batch_size": 256, "updates_per_step": 32},
    # Tiny pure-JAX task for CPU tests: short episodes, learns in a few thousand steps.
    "point": {
        "num_envs": 16, "batch_size": 64, "updates_per_step": 4, "learning_starts": 512,
        "buffer_size": 20_000, "gamma": 0.95, "reward_scale": 1.0, "hidden": (64, 64),
        "episode_length": 50, "steps_per_chunk": 50, "actor_lr": 3e-3, "critic_lr": 3e-3,
        "alpha_lr": 3e-3, "head_lr": 3e-3, "circuit_lr": 1e-2, "input_scale_lr": 1e-2,
        "total_steps": 20_000, "init_alpha": 0.2,
    },
}
