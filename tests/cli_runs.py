"""The CLIs run as a user runs them, in a subprocess, for the tests of what a second run finds."""

from __future__ import annotations

import os
import subprocess
import sys

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_cli(module: str, args, cwd, cache) -> str:
    """`python -m module args` in `cwd` on the compile cache `cache`; its stdout, once it exits 0."""
    env = {**os.environ, "QDRL_JAX_CACHE": str(cache), "PYTHONUNBUFFERED": "1",
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",  # the point task's programs compile in < 1 s
           "PYTHONPATH": REPO}
    proc = subprocess.run([sys.executable, "-m", module, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout
