"""The README's commands are ones the code accepts: its training and sweep lines parse and pass
the checks that run before anything compiles, its flag table names real flags, and the scripts
it runs exist."""

from __future__ import annotations

import os
import re
import shlex

from qdrl_jax import cli, sweep_cli
from qdrl_jax.config import Config
from qdrl_jax.flags import explicit_flags
from qdrl_jax.sweep import plan
from qdrl_jax.train import with_env_defaults
from qdrl_jax.validate import validate

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = open(os.path.join(ROOT, "README.md")).read()
CODE = [line.split("  #")[0].strip() for block in re.findall(r"```\n(.*?)```", README, re.S) for line in block.splitlines()]


def test_training_and_sweep_lines_pass_the_checks():
    train = [c for c in CODE if c.startswith("qdrl-train ")]
    sweeps = [c for c in CODE if c.startswith("qdrl-sweep ")]
    assert len(train) >= 3 and sweeps
    for line in train:
        overrides = explicit_flags(cli.build_parser().parse_args(shlex.split(line)[1:]))
        validate(with_env_defaults(Config(), overrides))
    for line in sweeps:
        config, grid, seeds, _ = sweep_cli.parse_args(shlex.split(line)[1:])
        assert plan(config, grid, seeds), line


def test_the_flag_table_names_qdrl_train_flags():
    table = [line for line in README.splitlines() if line.startswith("| `--")]
    named = {flag for line in table for flag in re.findall(r"`(--[a-z0-9-]+)", line.split(" | ")[0])}
    known = {option for action in cli.build_parser()._actions for option in action.option_strings}
    assert len(named) > 20 and not named - known, sorted(named - known)


def test_the_scripts_it_runs_exist():
    scripts = {word for line in CODE for word in line.split() if re.fullmatch(r"(experiments|benchmarks)/\w+\.py", word)}
    assert len(scripts) >= 8
    for script in scripts:
        assert os.path.isfile(os.path.join(ROOT, script)), script
