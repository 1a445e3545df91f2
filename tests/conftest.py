"""Test-session settings, applied before jax is imported by any test module."""

import os

# XLA:CPU at backend optimisation level 0 compiles about twice as fast and computes the same
# HLO; the suite is dominated by compiling MJX and circuit gradients, not by running them.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
