"""The one frozen training configuration and the per-env table its defaults come from."""

from __future__ import annotations

import dataclasses
import json
from typing import Any


def _f(default, help_text: str):
    if isinstance(default, (list, tuple, dict)):
        return dataclasses.field(default_factory=lambda: default, metadata={"help": help_text})
    return dataclasses.field(default=default, metadata={"help": help_text})


# Hyper-parameters that a sweep may vmap over (they enter the compiled program as arrays).
VMAPPABLE = (
    "actor_lr", "critic_lr", "alpha_lr", "circuit_lr", "input_scale_lr", "head_lr",
    "tau", "gamma", "reward_scale", "init_alpha", "actor_ema",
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
    entangler: str = _f("cz", "the circuits' entangling ring: cz | none (independent qubits: the no-entanglement control)")
    readout: str = _f("z", "circuit readout: z (<Z_i>) | zz (<Z_i>, then <Z_i Z_i+1> for each pair of the ring)")
    shots: int = _f(0, "the actor's readout as N-shot estimates, as a QPU gives them (0: exact expectations)")
    readout_error: float = _f(0.0, "probability that each measured bit of the actor's readout flips")
    shots_gradient: str = _f("exact", "the actor circuit's gradient: exact (the exact expectation's gradient under "
                                      "a sampled forward: the control) | parameter-shift (as on hardware: each "
                                      "shifted circuit sampled with the same --shots, costing 2 circuit "
                                      "evaluations per angle; with --shots 0 the rule on exact expectations)")
    depolarizing: float = _f(0.0, "depolarizing noise of this probability on every gate of the actor's circuit: "
                                  "a single-qubit channel after each rotation, a two-qubit one on each pair "
                                  "after each CZ ring (0: noiseless)")
    circuit_method: str = _f("auto", "circuit simulator: auto | statevector | lightcone | heisenberg | heisenberg_fused")
    seed: int = _f(0, "random seed (params, envs, exploration)")
    # Budget. Env steps count transitions summed over all envs (brax's convention).
    total_steps: int = _f(1_000_000, "env steps to train for, summed over envs (random prefill included)")
    num_envs: int = _f(128, "parallel MJX environments")
    steps_per_chunk: int = _f(64, "compiled steps per chunk; the host logs and checkpoints between chunks")
    # SAC. Walker2d defaults follow brax's training-notebook SAC config (128 envs, batch 128,
    # 32 updates per env step, lr 6e-4, gamma 0.997, reward scaling 5, min replay 8192);
    # tau and the initial alpha of 1 follow brax's sac.train and CleanRL's sac_continuous_action.
    batch_size: int = _f(128, "replay minibatch size per gradient update")
    updates_per_step: int = _f(32, "gradient updates per vectorised env step")
    buffer_size: int = _f(1_000_000, "replay capacity in transitions")
    learning_starts: int = _f(8192, "random-action transitions collected before the first update")
    gamma: float = _f(0.997, "discount")
    tau: float = _f(0.005, "Polyak rate of the target critics")
    actor_ema: float = _f(0.0, "Polyak rate, per vectorised env step, of an averaged copy of the actor that "
                               "evaluation, the saved policies and rendering use; training acts with the latest "
                               "actor (0: no copy; 1: a copy of the latest, the control of a sweep)")
    reward_scale: float = _f(5.0, "reward multiplier in the critic target")
    init_alpha: float = _f(1.0, "initial entropy temperature (auto-tuned to target entropy -|A|)")
    actor_lr: float = _f(6e-4, "classical actor learning rate")
    critic_lr: float = _f(6e-4, "critic learning rate")
    alpha_lr: float = _f(6e-4, "entropy temperature learning rate")
    # Quantum actor parameter groups get their own rates (RL with circuits is fragile).
    circuit_lr: float = _f(3e-3, "variational angles theta")
    input_scale_lr: float = _f(3e-3, "re-uploading input scales lam")
    head_lr: float = _f(6e-4, "classical head (and encoder, when present)")
    hidden: tuple[int, ...] = _f((256, 256), "hidden widths of the classical MLPs, comma separated")
    # Episodes and evaluation.
    episode_length: int = _f(1000, "time limit (truncation, bootstrapped through)")
    eval_every: int = _f(0, "chunks between deterministic evaluations (0: only at the end)")
    eval_episodes: int = _f(16, "deterministic evaluation episodes, on separate envs")
    mjx_step: bool = _f(False, "step walker2d with MJX's own solver (Newton while loop, jax.scipy Cholesky) "
                               "instead of its default (a Newton loop of fixed length, inlined factorisations; "
                               "the same physics to float32 rounding); humanoid always runs MJX's own")
    # Output.
    out: str = _f("", "run directory")
    checkpoint_every: int = _f(20, "chunks between checkpoints (and one at the end)")

    @property
    def kind(self) -> str:
        return "quantum" if self.quantum else "classical"

    def to_json(self) -> str:
        """Every field but `out`: a run directory is where its config.json lies, wherever it moves."""
        fields = {k: v for k, v in dataclasses.asdict(self).items() if k != "out"}
        return json.dumps(fields, indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Config":
        """The Config of a config.json, also one written before fields were retired (_retire)."""
        data = _retire(data)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown config keys: {', '.join(unknown)}")
        data = dict(data)
        if "hidden" in data:
            data["hidden"] = tuple(data["hidden"])
        return cls(**data)


# Fields of earlier versions: those that changed how a program was compiled or stepped, not what
# it computes beyond float32 rounding, go whatever their value (a resumed run of such a value is
# then equal to float32 rounding, not bit for bit); the others are accepted only at the value this
# version always runs.
_RETIRED_FREE = ("update_unroll", "gpu_graphs", "env_loops", "substeps", "max_checkpoints")
_RETIRED_FIXED = {"normalize_observations": True, "log_std_min": -5.0, "log_std_max": 2.0,
                  "overlap_env_step": False, "merged_twin_critics": False, "actor_uses_updated_critics": True}


def _retire(data: dict[str, Any]) -> dict[str, Any]:
    data = {k: v for k, v in data.items() if k not in _RETIRED_FREE}
    for name, value in _RETIRED_FIXED.items():
        old = data.pop(name, value)
        if old != value:
            raise ValueError(f"{name}={old!r} is no longer supported (this version runs {value!r})")
    solver = (data.pop("solver_loop", None), data.pop("cholesky", None))
    if solver != (None, None) and "mjx_step" not in data:
        data["mjx_step"] = data.get("env", "walker2d") == "walker2d" and solver[1] != "inline"
    return data


@dataclasses.dataclass(frozen=True)
class EnvSpec:
    """What differs by env: its sizes, the physics options envs.make builds it with, and the
    Config defaults the CLIs apply unless a flag overrides them."""

    obs_dim: int
    act_dim: int
    physics: dict = dataclasses.field(default_factory=dict)
    training: dict = dataclasses.field(default_factory=dict)


# MJX's own Newton solver and factorisations, which mjx_step (and humanoid) run.
MJX_SOLVER = {"solver_loop": "while", "cholesky": "library"}

ENVS: dict[str, EnvSpec] = {
    # Brax's walker2d model with Gymnasium Walker2d-v4's task (envs.py). The line search stops at
    # 4 steps (the XML says 50; it converges within 2), and the Newton loop of fixed length with
    # the factorisations written out lets the GPU graphs record the whole step (cuda_graphs.py).
    "walker2d": EnvSpec(17, 6, physics=dict(
        reset_noise_scale=5e-3, solver_iterations=4, ls_iterations=4, euler_damping=True,
        solver_loop="fixed", cholesky="inline")),
    # Brax's humanoid and its SAC settings: reward scale 1, as its rewards are large per step.
    # Its 23-row factorisations are too large to write out.
    "humanoid": EnvSpec(244, 17, physics=dict(
        reset_noise_scale=1e-2, solver_iterations=1, ls_iterations=4, euler_damping=False, **MJX_SOLVER),
        training=dict(reward_scale=1.0, num_envs=256, batch_size=256, updates_per_step=32)),
    # Tiny pure-JAX task for CPU tests (point_env.py): short episodes, learns in a few thousand steps.
    "point": EnvSpec(4, 2, training=dict(
        num_envs=16, batch_size=64, updates_per_step=4, learning_starts=512, buffer_size=20_000, gamma=0.95,
        reward_scale=1.0, hidden=(64, 64), episode_length=50, steps_per_chunk=50, actor_lr=3e-3,
        critic_lr=3e-3, alpha_lr=3e-3, head_lr=3e-3, circuit_lr=1e-2, input_scale_lr=1e-2,
        total_steps=20_000, init_alpha=0.2)),
}
