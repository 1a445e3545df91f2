"""The scripts under experiments/ as modules, for the tests that call them (they are not a package)."""

from __future__ import annotations

import importlib.util
import os

EXPERIMENTS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "experiments")


def load(name: str):
    """experiments/<name>.py, imported afresh."""
    spec = importlib.util.spec_from_file_location(name, os.path.join(EXPERIMENTS, f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
