"""The GPU graph options: chosen only on a GPU, and the very settings the benchmarks set as flags."""

import glob
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

from qdrl_jax import graphs

# What BENCHMARKS.md measured as XLA_FLAGS before the options went into qdrl_jax.graphs.
MEASURED_FLAGS = ("--xla_gpu_command_buffer_scheduling_mode=CONCURRENT "
                  "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL "
                  "--xla_gpu_command_buffer_unroll_loops=true")

COMPILE = """
import jax, jax.numpy as jnp, sys
from qdrl_jax import graphs
options = graphs.CONCURRENT_GRAPHS if sys.argv[1] == "options" else None
jax.jit(lambda x: jnp.sin(x) * 2, compiler_options=options).lower(jnp.ones(3)).compile()
"""


def test_options_only_on_a_gpu_and_when_enabled():
    assert graphs.compiler_options(True, backend="gpu") == graphs.CONCURRENT_GRAPHS
    assert graphs.compiler_options(False, backend="gpu") == {}
    assert graphs.compiler_options(True, backend="cpu") == {}
    assert graphs.compiler_options(True) == ({} if jax.default_backend() != "gpu" else graphs.CONCURRENT_GRAPHS)


def test_xla_validates_the_option_values():
    f = lambda x: jnp.sin(x) * 2  # noqa: E731
    compiled = jax.jit(f, compiler_options=graphs.CONCURRENT_GRAPHS).lower(jnp.ones(3)).compile()
    assert jnp.array_equal(compiled(jnp.ones(3)), f(jnp.ones(3)))
    with pytest.raises(Exception, match="not a valid enum value"):  # so a typo in the options would fail above
        jax.jit(f, compiler_options={"xla_gpu_command_buffer_scheduling_mode": "CONCURENT"}).lower(jnp.ones(3)).compile()


def debug_options(tmp_path, how: str, xla_flags: str) -> list[str]:
    """The non-default XLA debug options of one compile, as XLA dumps them."""
    dump = tmp_path / how
    env = {**os.environ, "XLA_FLAGS": f"--xla_dump_to={dump} {xla_flags}".strip(), "JAX_PLATFORMS": "cpu"}
    subprocess.run([sys.executable, "-c", COMPILE, how], env=env, check=True, capture_output=True, timeout=300)
    (path,) = glob.glob(str(dump / "*jit__lambda*.debug_options"))
    with open(path) as f:
        return sorted(line for line in f.read().splitlines() if not line.startswith("xla_dump_to"))


def test_options_equal_the_measured_flags(tmp_path):
    """XLA's defaults may change between jaxlib versions: COMMAND_TYPES replaces the default
    list, so it must still be that list plus WHILE and CONDITIONAL."""
    from_flags = debug_options(tmp_path, "flags", MEASURED_FLAGS)
    from_options = debug_options(tmp_path, "options", "")
    assert any("CONCURRENT" in line for line in from_flags)
    assert from_options == from_flags
