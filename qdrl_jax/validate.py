"""Config checks that run before anything compiles, so a typo costs a second, not a GPU lease."""

from __future__ import annotations

import math
import os

from qdrl_jax.config import ENVS, Config


class ConfigError(ValueError):
    """A config that cannot run; its message is one line for the user."""


def device_memory_bytes() -> int:
    import jax

    stats = jax.devices()[0].memory_stats() or {}
    if "bytes_limit" in stats:
        return int(stats["bytes_limit"])
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")  # CPU: the host's memory


# The seeds that give distinct runs: jax's keys take 32 bits of a seed, so others would repeat one.
SEEDS = range(2**32)


def validate(config: Config, memory_bytes: int | None = None) -> None:
    """Raises ConfigError for a config that cannot run."""
    if config.env not in ENVS:
        raise ConfigError(f"unknown env {config.env!r}; choose one of {', '.join(ENVS)}")
    for name in ("total_steps", "num_envs", "batch_size", "updates_per_step", "buffer_size", "steps_per_chunk",
                 "learning_starts", "episode_length", "n_layers", "eval_episodes", "checkpoint_every"):
        if getattr(config, name) <= 0:
            raise ConfigError(f"--{name.replace('_', '-')} must be positive, got {getattr(config, name)}")
    if config.seed not in SEEDS:
        raise ConfigError(f"--seed must lie in [0, 2^32), got {config.seed}")
    if config.eval_every < 0:
        raise ConfigError(f"--eval-every must be positive (or 0: only at the end), got {config.eval_every}")
    if config.n_qubits < 0:
        raise ConfigError(f"--n-qubits must be positive (or 0 for the default), got {config.n_qubits}")
    if config.n_qubits and config.qubits_per_obs and not config.quantum_critic:  # else it sets the critics'
        raise ConfigError(f"--qubits-per-obs sets the actor's qubits to one per observation; drop --n-qubits "
                          f"{config.n_qubits} (it would set only quantum critics')")
    for name in ("batch_size", "num_envs", "learning_starts"):
        if getattr(config, name) > config.buffer_size:
            raise ConfigError(f"--{name.replace('_', '-')} {getattr(config, name)} is larger than the replay buffer "
                              f"(--buffer-size {config.buffer_size})")
    for name in ("actor_lr", "critic_lr", "alpha_lr", "circuit_lr", "input_scale_lr", "head_lr", "init_alpha",
                 "reward_scale"):
        if not 0 < getattr(config, name) < math.inf:
            raise ConfigError(f"--{name.replace('_', '-')} must be a positive finite number, got {getattr(config, name)}")
    if memory_bytes is None:
        memory_bytes = device_memory_bytes()
    _validate_replay_memory(config, memory_bytes)
    if not 0 < config.gamma <= 1 or not 0 < config.tau <= 1:
        raise ConfigError(f"--gamma and --tau must lie in (0, 1], got {config.gamma} and {config.tau}")
    if not 0 <= config.actor_ema <= 1:
        raise ConfigError(f"--actor-ema must lie in [0, 1], got {config.actor_ema}")
    if any(w <= 0 for w in config.hidden):
        raise ConfigError(f"--hidden widths must be positive, got {config.hidden}")
    from qdrl_jax.quantum import METHODS, READOUTS

    if config.entangler not in ("cz", "none"):  # the ones the light cone runs (no CNOT ring)
        raise ConfigError(f"--entangler must be cz or none, got {config.entangler!r}")
    if config.readout not in READOUTS:
        raise ConfigError(f"--readout must be {' or '.join(READOUTS)}, got {config.readout!r}")
    _validate_noise(config)
    _validate_shots_gradient(config)
    _validate_depolarizing(config)
    if config.circuit_method not in METHODS:
        raise ConfigError(f"--circuit-method must be one of {', '.join(METHODS)}, got {config.circuit_method!r}")
    if config.mjx_step and config.env == "point":
        raise ConfigError("--mjx-step sets how MJX steps; the point env has no MJX")
    if config.quantum or config.quantum_critic:
        _validate_circuits(config, memory_bytes)


# The actor's learning rates (sac.make_sac): the MLP actor trains with actor_lr alone, the quantum
# actor's three parameter groups with theirs.
ACTOR_RATES = {"classical": ("actor_lr",), "quantum": ("circuit_lr", "input_scale_lr", "head_lr")}


# The circuits' flags, which only a quantum actor or quantum critics read.
CIRCUIT_FIELDS = ("n_qubits", "n_layers", "qubits_per_obs", "entangler", "readout", "circuit_method")


def validate_given(config: Config, given) -> None:
    """Raises ConfigError where a flag given (`given`: Config field names to the values given) is
    one that config never reads: a circuit's without a circuit, or a learning rate of the other
    kind of actor. It would change nothing, and a sweep over it would train the same runs at
    every grid point."""
    def flags(names):
        return ", ".join("--" + n.replace("_", "-") for n in names)

    if not (config.quantum or config.quantum_critic):
        circuit = [n for n in CIRCUIT_FIELDS if n in given and given[n] is not False]  # --no-qubits-per-obs: none
        if circuit:
            raise ConfigError(f"{flags(circuit)}: the circuit's, and this run has none; add --quantum (the actor) "
                              "or --quantum-critic")

    other = "classical" if config.quantum else "quantum"
    unused = [n for n in ACTOR_RATES[other] if n in given]
    if unused:
        raise ConfigError(f"{flags(unused)}: a learning rate of the {other} actor, which this {config.kind} actor "
                          f"does not use; it trains with {flags(ACTOR_RATES[config.kind])}"
                          + ("" if config.quantum else " (add --quantum to train the circuit)"))


def _validate_replay_memory(config: Config, memory_bytes: int) -> None:
    """The replay alone must fit in the device's memory: float32 observations, next observations,
    actions, rewards, termination and validity flags (replay.Transition) per slot."""
    spec = ENVS[config.env]
    need = 4 * config.buffer_size * (2 * spec.obs_dim + spec.act_dim + 3)
    if need > memory_bytes:
        raise ConfigError(f"--buffer-size {config.buffer_size:,}: its replay needs {need / 2**30:,.1f} GiB, more than "
                          f"this device's {memory_bytes / 2**30:,.1f} GiB")


def _validate_noise(config: Config) -> None:
    """--shots and --readout-error: what a QPU does to the actor's readout (quantum.noise)."""
    if config.shots < 0:
        raise ConfigError(f"--shots must be 0 (exact expectations) or a positive number of shots, got {config.shots}")
    if not 0 <= config.readout_error < 1:
        raise ConfigError(f"--readout-error is a probability in [0, 1), got {config.readout_error}")
    if not (config.shots or config.readout_error):
        return
    if not config.quantum:
        raise ConfigError("--shots and --readout-error act on the quantum actor's readout; add --quantum")
    if config.quantum_critic:
        raise ConfigError("--shots and --readout-error act on the actor only: the quantum critics would run "
                          "exact; drop --quantum-critic")
    if config.shots and config.readout == "zz":
        raise ConfigError("--shots samples each qubit's marginal, exact for <Z_i> but not for <Z_i Z_i+1>; "
                          "use --readout z")


def _validate_shots_gradient(config: Config) -> None:
    """--shots-gradient: how the actor's circuit is differentiated (quantum.parameter_shift). The
    shift rule is exact for every readout and noise the actor simulates (depolarizing, readout
    error: linear in the state, independent of the angles), so only its place is checked."""
    from qdrl_jax.quantum.parameter_shift import GRADIENTS

    if config.shots_gradient not in GRADIENTS:
        raise ConfigError(f"--shots-gradient must be {' or '.join(GRADIENTS)}, got {config.shots_gradient!r}")
    if config.shots_gradient == "exact":
        return
    if not config.quantum:
        raise ConfigError("--shots-gradient parameter-shift differentiates the quantum actor's circuit; add --quantum")
    if config.quantum_critic:
        raise ConfigError("--shots-gradient parameter-shift acts on the actor only: the quantum critics would train "
                          "by autodiff; drop --quantum-critic")


def _validate_depolarizing(config: Config) -> None:
    """--depolarizing: gate noise of the actor's circuit, simulated as density-matrix light cones
    (quantum.depolarizing); the other simulators are noiseless."""
    if not 0 <= config.depolarizing < 1:
        raise ConfigError(f"--depolarizing is a probability in [0, 1), got {config.depolarizing}")
    if not config.depolarizing:
        return
    if not config.quantum:
        raise ConfigError("--depolarizing is gate noise of the quantum actor's circuit; add --quantum")
    if config.quantum_critic:
        raise ConfigError("--depolarizing acts on the actor only: the quantum critics would run noiseless; "
                          "drop --quantum-critic")


def _validate_depolarizing_circuit(config: Config) -> None:
    from qdrl_jax.quantum import depolarizing

    if config.circuit_method not in ("auto", "lightcone"):
        raise ConfigError(f"--depolarizing runs on the density-matrix light cone and --circuit-method "
                          f"{config.circuit_method} is noiseless; use --circuit-method lightcone (or auto)")
    n = dict(named_circuit_qubits(config))["actor"]
    m = depolarizing.state_qubits(n, config.n_layers, config.readout, config.entangler)
    if m > depolarizing.MAX_STATE_QUBITS:
        raise ConfigError(f"--depolarizing with {config.n_layers} layers simulates density matrices of {m} qubits, "
                          f"more than the {depolarizing.MAX_STATE_QUBITS} it supports; lower --n-layers")


def circuit_qubits(config: Config) -> list[int]:
    """Qubit counts of the circuits the config builds (actor and/or critic)."""
    return [n for _, n in named_circuit_qubits(config)]


def named_circuit_qubits(config: Config) -> list[tuple[str, int]]:
    """("actor" | "critics", qubits) of each circuit the config builds."""
    from qdrl_jax.sac import critic_qubits, resolve_qubits

    obs_dim, act_dim = ENVS[config.env].obs_dim, ENVS[config.env].act_dim
    sizes = []
    if config.quantum:
        sizes.append(("actor", resolve_qubits(config, obs_dim)[0]))
    if config.quantum_critic:
        sizes.append(("critics", critic_qubits(config, obs_dim, act_dim)))
    return sizes


def circuit_method(config: Config, n: int) -> str:
    """The simulator a circuit of n qubits runs: config.circuit_method, "auto" resolved here."""
    from qdrl_jax import quantum

    if config.circuit_method == "auto":
        return quantum.select_method(n, config.n_layers, config.entangler, readout=config.readout,
                                     depolarizing=config.depolarizing)
    return config.circuit_method


def _validate_circuits(config: Config, memory_bytes: int) -> None:
    from qdrl_jax import quantum

    for n in circuit_qubits(config):
        if not 1 <= n <= quantum.MAX_QUBITS:
            raise ConfigError(f"a circuit of {n} qubits is outside what the simulator supports (1..{quantum.MAX_QUBITS})")
    if config.depolarizing:
        _validate_depolarizing_circuit(config)
    for n in circuit_qubits(config):
        method = circuit_method(config, n)
        if method.startswith("heisenberg"):
            from qdrl_jax.quantum.heisenberg import MAX_LAYERS, supports

            if config.entangler != "cz":
                raise ConfigError(f"--circuit-method {method} is the closed form of the CZ ring; with "
                                  f"--entangler {config.entangler} use lightcone (or auto)")
            if config.readout != "z":
                raise ConfigError(f"--circuit-method {method} reads <Z_i> only; with --readout {config.readout} "
                                  "use lightcone (or auto)")
            if not supports(n, config.n_layers):
                raise ConfigError(f"--circuit-method {method} needs 1 <= --n-layers <= {MAX_LAYERS} and "
                                  f"2 * n_layers + 1 <= qubits (got {config.n_layers} layers, {n} qubits); "
                                  "use --circuit-method lightcone")
        if method != "statevector":
            continue  # n states of 2^(2L+1) amplitudes per sample: never near a device's memory
        if n > quantum.MAX_STATEVECTOR_QUBITS:
            raise ConfigError(f"a {n}-qubit statevector exceeds the simulator's limit of "
                              f"{quantum.MAX_STATEVECTOR_QUBITS} qubits; use --circuit-method lightcone")
        # The actor update differentiates through a batch of batch_size states (critic targets and
        # acting use at most max(batch, envs) more, without a backward pass).
        batch = max(config.batch_size, config.num_envs)
        need = quantum.statevector_bytes(batch, n, with_backward=True)
        if need > memory_bytes:
            raise ConfigError(f"a batch of {batch} {n}-qubit statevectors with its backward pass needs about "
                              f"{need / 2**30:.1f} GiB but the device has {memory_bytes / 2**30:.1f} GiB; lower "
                              f"--batch-size/--num-envs or --n-qubits")
