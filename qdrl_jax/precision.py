"""The float32 matmul precision the training CLIs run at.

On NVIDIA GPUs XLA's default float32 matmul is TF32-like (a 10-bit mantissa), enough to move a
circuit contraction visibly away from PennyLane. The circuit's own contractions ask for HIGHEST
themselves; the MLP actor, the critics and the quantum head follow the process default, which
the CLIs set to "highest" unless ``JAX_DEFAULT_MATMUL_PRECISION`` chooses one (what the faster
default costs in learning is not known; BENCHMARKS.md). CPUs compute float32 matmuls in float32
either way.
"""

from __future__ import annotations

import jax


def use_training_precision() -> str:
    """Make "highest" the process default unless the user chose a precision; return the one in effect.

    jax parses ``JAX_DEFAULT_MATMUL_PRECISION`` into its config at import, so the config alone
    tells whether a choice was made, by that variable or by a caller's ``jax.config.update``.
    """
    if jax.config.jax_default_matmul_precision is None:
        jax.config.update("jax_default_matmul_precision", "highest")
    return jax.config.jax_default_matmul_precision


def precision_line() -> str:
    """The line a training command prints once its output directory is checked."""
    return f"float32 matmul precision: {jax.config.jax_default_matmul_precision or 'default'}"
