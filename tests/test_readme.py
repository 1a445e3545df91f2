"""The README against the code: its qdrl-train and qdrl-sweep lines parse and pass the checks that
run before anything compiles, its flag table names real flags, and the scripts it runs exist."""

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
README = open(os.path.join(ROOT, "README.md"), encoding="utf-8").read()
# Each line of the code blocks as words, its comment dropped.
CODE = [shlex.split(line, comments=True) for block in re.findall(r"```[^\n]*\n(.*?)```", README, re.S)
        for line in block.splitlines()]


def test_training_and_sweep_lines_pass_the_checks():
    train = [words[1:] for words in CODE if words[:1] == ["qdrl-train"]]
    sweeps = [words[1:] for words in CODE if words[:1] == ["qdrl-sweep"]]
    assert len(train) >= 3 and sweeps
    for argv in train:
        validate(with_env_defaults(Config(), explicit_flags(cli.build_parser().parse_args(argv))))
    for argv in sweeps:
        config, grid, seeds, _ = sweep_cli.parse_args(argv)
        assert plan(config, grid, seeds), argv


def test_the_flag_table_names_qdrl_train_flags():
    table = [line for line in README.splitlines() if line.startswith("| `--")]
    named = {flag for line in table for flag in re.findall(r"`(--[a-z0-9-]+)", line.split(" | ")[0])}
    known = {option for action in cli.build_parser()._actions for option in action.option_strings}
    assert len(named) > 20 and not named - known, sorted(named - known)


def test_the_scripts_it_runs_exist():
    scripts = {word for words in CODE for word in words if re.fullmatch(r"(experiments|benchmarks)/\w+\.py", word)}
    assert len(scripts) >= 8
    for script in scripts:
        assert os.path.isfile(os.path.join(ROOT, script)), script
