"""jax's persistent compilation cache for the CLIs, so that a second identical run loads its programs.

jax keys each entry by the program's HLO, its compile options, the backend and device kind, and
the jax and XLA versions: an entry is reused only for the same program (hence the same config's
shapes and constants) on the same kind of device and software, never for another.
"""

from __future__ import annotations

import os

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
