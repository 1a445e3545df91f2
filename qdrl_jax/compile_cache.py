"""How the CLIs compile: several programs side by side, and jax's persistent compilation cache,
so that a second identical run loads its programs.

jax keys each entry by the program's HLO, its compile options, the backend and device kind, and
the jax and XLA versions: an entry is reused only for the same program (hence the same config's
shapes and constants) on the same kind of device and software, never for another. Finding it
takes the program's trace, which for an MJX env is most of a warm start. So qdrl-train also
stores its compiled programs whole, keyed by what they are built from (programs_key), and a run
whose key is stored loads them without tracing, and so does qdrl-sweep on one CPU.
"""

from __future__ import annotations

import contextlib
import functools
import os
import threading
import time
import zlib

import jax

ENV_VAR = "QDRL_JAX_CACHE"  # a folder; empty turns the cache off


def default_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "qdrl_jax", "jax")


def enable(off: bool = False) -> str | None:
    """Point jax's persistent cache at $QDRL_JAX_CACHE, else at the folder a user gave jax
    (JAX_COMPILATION_CACHE_DIR), else at ~/.cache/qdrl_jax/jax; `off` (--no-compile-cache) or an
    empty $QDRL_JAX_CACHE turns it off. Call before anything compiles; returns the folder or None."""
    folder = os.environ.get(ENV_VAR)
    if folder is None:
        folder = jax.config.jax_compilation_cache_dir or default_dir()
    if off or not folder:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", folder)
    return folder


COMPILING = "compiling"  # the compiles' label: their threads' names, by which CacheHits tells the programs


def compile_all(lowered: dict, phases=None) -> dict:
    """Compile each of `lowered`'s programs (name -> jax Lowered) on its own thread (side_by_side),
    each program's seconds in `phases` (runlog.Phases) as "compiling <name>"."""
    return side_by_side({name: program.compile for name, program in lowered.items()}, phases, COMPILING)


def side_by_side(work: dict, phases=None, label: str = COMPILING) -> dict:
    """name -> the result of each of `work`'s calls (name -> a function of no argument), run at
    once by SideBySide."""
    runs = SideBySide(phases, label)
    for name, call in work.items():
        runs.start(name, call)
    return runs.results()


class SideBySide:
    """Calls that run side by side, each on its own thread from when it is started: XLA releases
    the GIL while it compiles or loads a program, so the caller waits for the slowest, not for
    their sum, and may trace the next program while the last one started compiles. Each call's
    seconds go to `phases` as "<label> <name>". The threads are daemons: a Ctrl-C need not wait
    for XLA, and calls started by a caller that stops before `results` finish on their own."""

    def __init__(self, phases=None, label: str = COMPILING):
        self.phases, self.label = phases, label
        self._threads: dict[str, threading.Thread] = {}
        self._results, self._errors = {}, {}

    def start(self, name: str, call) -> None:
        if name in self._threads:
            raise ValueError(f"{name} is already started")

        def one():
            t0 = time.perf_counter()
            try:
                self._results[name] = call()
            except BaseException as err:  # noqa: BLE001 - re-raised on the calling thread
                self._errors[name] = err
            if self.phases is not None:
                self.phases.seconds[f"{self.label} {name}"] = time.perf_counter() - t0

        self._threads[name] = threading.Thread(target=one, daemon=True, name=f"{self.label} {name}")
        self._threads[name].start()

    def started(self, name: str) -> bool:
        return name in self._threads

    def results(self) -> dict:
        """name -> the result of each call started, in the order they started, once all have
        returned; a failed call raises its error here."""
        for thread in self._threads.values():
            thread.join()
        for name in self._threads:
            if name in self._errors:
                raise self._errors[name]
        return {name: self._results[name] for name in self._threads}


# Whole compiled programs, kept beside jax's entries so that a run whose programs are already
# stored skips tracing them too (jax's cache is keyed by the traced program, so it still traces).
PROGRAMS_DIR = "programs"
MAX_STORED = 64  # stored programs kept, the most recently written (jax's size limit skips them)
# Config fields that only the host loop reads (the run's length, how often it evaluates and
# checkpoints, where it writes, and the seed, whose keys are the programs' arguments): runs that
# differ in them alone run the same programs (tests/test_train.py checks their lowered text).
HOST_FIELDS = ("out", "seed", "total_steps", "eval_every", "checkpoint_every")
_PACKAGES = ("jax", "jaxlib", "jax-cuda12-plugin", "jax-cuda12-pjrt", "mujoco", "mujoco-mjx", "brax", "flax",
             "optax", "numpy")
_JAX_OPTIONS = ("jax_default_matmul_precision", "jax_enable_x64", "jax_default_prng_impl", "jax_threefry_partitionable")
# The backends where stored programs load, for any env, actor and critics: those where loaded
# ones have run at a compiled one's speed (BENCHMARKS.md, "Stored programs"), since a program that
# crashes on load cannot fall back. Tracing does more than trace: lowering a LAPACK call is what
# points jaxlib's CPU kernels at scipy's LAPACK (hence _prepare_kernels).
LOADING_BACKENDS = ("cpu", "gpu")
SWEEP_LOADING_BACKENDS = ("cpu",)  # a sweep's vmapped programs: not yet loaded on a GPU


def stores_programs(backends=LOADING_BACKENDS) -> bool:
    """Whether a CLI stores its programs whole and loads them on this backend (qdrl-sweep's:
    SWEEP_LOADING_BACKENDS)."""
    return jax.default_backend() in backends


def programs_key(config, compiler_options: dict, shapes: dict | None = None) -> str:
    """The stored programs' key: everything that decides what they compute and where they run --
    the config but its HOST_FIELDS, their compile options, what else decides their shapes and
    loops (`shapes`: a sweep's members and segment), this package's source, the versions of jax
    and of the libraries it traces, the backend, its devices and the host's CPU, jax's numeric
    options and the JAX_/XLA_ environment variables (XLA_FLAGS among them)."""
    import dataclasses
    import hashlib
    import importlib.metadata
    import json
    import platform

    import jax.extend

    def version(name):
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            return None

    package = os.path.dirname(os.path.abspath(__file__))
    source = hashlib.sha256()  # each module's path within the package and its text
    for name in sorted(os.path.relpath(os.path.join(root, f), package) for root, _, files in os.walk(package)
                       for f in files if f.endswith(".py")):
        with open(os.path.join(package, name), "rb") as f:
            source.update(name.encode() + b"\0" + f.read() + b"\0")
    # The host CPU's instruction set: a program compiled for it needs it.
    cpu_flags = next((line for line in _read_lines("/proc/cpuinfo") if line.startswith("flags")), "")
    parts = {
        "config": {k: v for k, v in dataclasses.asdict(config).items() if k not in HOST_FIELDS},
        "compiler_options": compiler_options,
        "shapes": shapes,
        "source": source.hexdigest(),
        "versions": {name: version(name) for name in _PACKAGES},
        "backend": [jax.default_backend(), jax.extend.backend.get_backend().platform_version,
                    [d.device_kind for d in jax.local_devices()], platform.machine(), cpu_flags],
        "jax": {name: getattr(jax.config, name) for name in _JAX_OPTIONS},
        "environment": {k: v for k, v in os.environ.items() if k.startswith(("JAX_", "XLA_")) and "CACHE" not in k},
    }
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()


def _read_lines(path: str) -> list[str]:
    try:
        with open(path) as f:
            return f.read().splitlines()
    except OSError:
        return []


class CacheHits:
    """The programs (by their compile threads' names) that jax loaded from its persistent cache
    while entered. Such a program serializes incompletely (on a CPU without its kernels' code:
    loading it fails with "Function ... not found"), so only those compiled afresh are stored. A
    program jax's cache already holds, stored under no key (the same HLO after an edit of this
    package's source, say), is therefore traced on each run while jax's cache keeps it, by
    default for good: storing it would take a compile afresh, far longer than a trace."""

    def __enter__(self):
        self.names: set[str] = set()
        jax.monitoring.register_event_listener(self._on_event)
        return self

    def _on_event(self, event: str, **_):
        if event == "/jax/compilation_cache/cache_hits":
            self.names.add(threading.current_thread().name.removeprefix(f"{COMPILING} "))

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_listener(self._on_event)


def _programs_path(key, name: str) -> str | None:
    """Where program `name` is stored under `key` (one for all, or a dict of each program's key)."""
    folder = jax.config.jax_compilation_cache_dir if jax.config.jax_enable_compilation_cache else None
    if not folder:
        return None
    return os.path.join(folder, PROGRAMS_DIR, f"{key[name] if isinstance(key, dict) else key}-{name}.pkl.z")


def _discard(path: str) -> None:
    """Remove a file that may already be gone (another run's pruning, say)."""
    with contextlib.suppress(OSError):
        os.remove(path)


def _prepare_kernels() -> None:
    """What tracing would have set up for the stored programs' kernels: the CPU's LAPACK, which
    jaxlib binds on the first lowering of a linear-algebra call (all routines at once)."""
    import jax.numpy as jnp

    jax.jit(jnp.linalg.cholesky).lower(jnp.eye(2, dtype=jnp.float32))


def has_programs(key, names) -> bool:
    paths = [_programs_path(key, name) for name in names]
    return all(path and os.path.exists(path) for path in paths)


def load_programs(key, names):
    """(name -> compiled program, extra) as save_programs stored them, or None where they cannot
    be loaded; a file that cannot is deleted, so that the run's fresh compile may store it anew.
    The programs load side by side, as they compile."""
    import pickle

    _prepare_kernels()
    stored, extra = {}, None
    for name in names:
        path = _programs_path(key, name)
        try:
            with open(path, "rb") as f:
                record = pickle.loads(zlib.decompress(f.read()))
            stored[name], extra = record["program"], record["extra"]
        except Exception:  # noqa: BLE001 - truncated, or not one of ours
            _discard(path)
            return None
    loads = {name: functools.partial(_load, key, name, program) for name, program in stored.items()}
    try:
        return side_by_side(loads, label="loading"), extra
    except _Unloadable:
        return None


class _Unloadable(Exception):
    """A stored program that this software cannot load (its file is deleted)."""


def _load(key, name: str, program):
    from jax.experimental import serialize_executable

    try:
        return serialize_executable.deserialize_and_load(*program)
    except Exception:  # noqa: BLE001 - from software that cannot load it
        _discard(_programs_path(key, name))
        raise _Unloadable(name) from None


def save_programs(key, compiled: dict, extra=None) -> list[str]:
    """Store each compiled program (with `extra`, a picklable value such as the state's shapes)
    under `key`, then keep the MAX_STORED newest; returns the names stored (none where the cache
    is off or the backend cannot serialize them)."""
    import pickle
    import tempfile

    from jax.experimental import serialize_executable

    stored = []
    for name, program in compiled.items():
        path = _programs_path(key, name)
        if not path:
            return stored
        tmp = None
        try:
            blob = zlib.compress(pickle.dumps({"program": serialize_executable.serialize(program), "extra": extra}), 3)
            os.makedirs(os.path.dirname(path), exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), suffix=".tmp")
            with os.fdopen(fd, "wb") as f:
                f.write(blob)
            os.replace(tmp, path)  # readers see the whole file or none
            tmp = None
            stored.append(name)
        except Exception:  # noqa: BLE001 - the run goes on; the next one compiles again
            pass
        finally:
            if tmp:
                _discard(tmp)
    if stored:
        folder = os.path.dirname(_programs_path(key, stored[0]))
        written = {}
        for entry in os.scandir(folder):
            try:
                if entry.name.endswith(".pkl.z"):
                    written[entry.path] = entry.stat().st_mtime
            except OSError:  # removed meanwhile by another run's pruning
                pass
        for path in sorted(written, key=written.get)[:-MAX_STORED]:
            _discard(path)
    return stored
