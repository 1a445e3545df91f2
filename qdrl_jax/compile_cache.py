"""How the CLIs compile: several programs side by side, and jax's persistent compilation cache,
so that a second identical run loads its programs.

jax keys each entry by the program's HLO, its compile options, the backend and device kind, and
the jax and XLA versions: an entry is reused only for the same program (hence the same config's
shapes and constants) on the same kind of device and software, never for another.
"""

from __future__ import annotations

import os
import threading
import time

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


def compile_all(lowered: dict, phases=None) -> dict:
    """Compile each of `lowered`'s programs (name -> jax Lowered) on its own thread: XLA releases
    the GIL while it compiles, so the run waits for the slowest program, not for their sum. Each
    program's seconds go to `phases` (runlog.Phases) as compiling_<name>. A failed compile raises
    its error here. The threads are daemons: a Ctrl-C need not wait for XLA to finish."""
    compiled, errors = {}, {}

    def one(name, program):
        t0 = time.perf_counter()
        try:
            compiled[name] = program.compile()
        except BaseException as err:  # noqa: BLE001 - re-raised on the calling thread
            errors[name] = err
        if phases is not None:
            phases.seconds[f"compiling {name}"] = time.perf_counter() - t0

    threads = [threading.Thread(target=one, args=item, daemon=True, name=f"compile {item[0]}")
               for item in lowered.items()]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for name in lowered:
        if name in errors:
            raise errors[name]
    return {name: compiled[name] for name in lowered}
