"""Command-line flags: one per Config field, shared by qdrl-train and qdrl-sweep, and the parser and
value types every command and script uses."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import sys

from qdrl_jax.config import ENVS, VMAPPABLE, Config
from qdrl_jax.validate import SEEDS


class UsageError(Exception):
    """Bad input: reported as one line on stderr with exit code 2, before anything is written."""


def refuse(prog: str, message, code: int = 2) -> int:
    """Print `message` as the command's one error line, as argparse words its own; return `code`."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    return code


_NEGATIVE_NUMBER = re.compile(r"^-(\d|\.\d|inf$|nan$)", re.IGNORECASE)


class Parser(argparse.ArgumentParser):
    """argparse with no abbreviated flags (a typo must not pass for another flag), negative
    numbers taken as values (`--actor-lr -1e-3`), and errors as one line with exit code 2."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, allow_abbrev=False, **kwargs)

    def parse_args(self, args=None, namespace=None):
        args = list(sys.argv[1:] if args is None else args)
        takes_value = {s for a in self._actions if isinstance(a, argparse._StoreAction) for s in a.option_strings}
        joined: list[str] = []
        for token in args:
            if joined and joined[-1] in takes_value and _NEGATIVE_NUMBER.match(token):
                joined[-1] = f"{joined[-1]}={token}"
            else:
                joined.append(token)
        return super().parse_args(joined, namespace)

    def error(self, message):
        self.exit(refuse(self.prog, f"{message} (see --help)"))


class DefaultsHelp(argparse.ArgumentDefaultsHelpFormatter):
    """Each flag's help ends with its default, except a default of None: that help names its
    default itself, in brackets."""

    def _get_help_string(self, action):
        return action.help if action.default is None else super()._get_help_string(action)


def field_default(field: dataclasses.Field):
    return field.default if field.default is not dataclasses.MISSING else field.default_factory()


def add_config_flags(parser: argparse.ArgumentParser, lists: tuple[str, ...] = (),
                     out_default: str = "runs/<env>-<kind>-<seed>-<time>") -> None:
    """One flag per Config field (--total-steps for total_steps), default None so that only the
    flags given override the config; fields in `lists` take comma lists of floats (a sweep's grid);
    `out_default` is what --help says --out defaults to (the CLI makes it per run)."""
    for field in dataclasses.fields(Config):
        flag = "--" + field.name.replace("_", "-")
        default = field_default(field)
        per_env = {env: _shown(spec.training[field.name]) for env, spec in ENVS.items() if field.name in spec.training}
        shown = out_default if field.name == "out" else _shown(default)
        help_text = f"{field.metadata.get('help', '')} (default: {shown}"
        help_text += "; per env: " + ", ".join(f"{e}={v}" for e, v in per_env.items()) + ")" if per_env else ")"
        if isinstance(default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        elif field.name in lists:
            parser.add_argument(flag, type=_float_list, default=None, help=help_text + "; a comma list sweeps it")
        elif isinstance(default, tuple):
            parser.add_argument(flag, type=_int_tuple, default=None, help=help_text)
        else:
            parser.add_argument(flag, type=_single(type(default), field.name, bool(lists)), default=None,
                                help=help_text)


def _items(text: str, kind, what: str) -> list:
    """The comma list `text` as `kind`s, with no empty item (a typo such as "3e-3,,1e-3")."""
    items = [t.strip() for t in text.split(",")]
    try:
        if "" in items:
            raise ValueError
        return [kind(t) for t in items]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma list of {what}") from None


def _shown(value) -> str:
    """A default as the flag takes it (a tuple as a comma list)."""
    return ",".join(map(str, value)) if isinstance(value, tuple) else str(value)


def _int_at_least(low: int, what: str):
    """argparse type of an integer `low` or more."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be {what}, got {value}")
        return value

    return parse


positive_int = _int_at_least(1, "a positive integer")  # a count or a size
count = _int_at_least(0, "0 or more")  # a count that may be 0


def seed(text: str) -> int:
    """argparse type of a seed: what a run's --seed accepts (validate.SEEDS)."""
    value = count(text)
    if value not in SEEDS:
        raise argparse.ArgumentTypeError(f"must lie in [0, 2^32), got {value}")
    return value


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None


def positive_float(text: str) -> float:
    """argparse type of a rate or a scale: finite and above 0."""
    value = _number(text)
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {value}")
    return value


def finite_float(text: str) -> float:
    """argparse type of a value of any sign, such as a return to reach: finite."""
    value = _number(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {value}")
    return value


def _nearest_existing(path: str) -> str:
    path = os.path.abspath(path)
    while not os.path.lexists(path):
        path = os.path.dirname(path)
    return path


def file_in_the_way(path: str) -> str | None:
    """The file at `path` or at the nearest of its existing parents, if that is a file: it keeps a
    directory from being made there (os.makedirs would say only "File exists" or "Not a directory")."""
    nearest = _nearest_existing(path)
    return None if os.path.isdir(nearest) else nearest


def writable_parent(path: str) -> str | None:
    """Why a file at `path` could not be written, or None. Makes nothing: a refusal must leave no
    directory behind, so the writer makes its directory when it writes."""
    directory = os.path.dirname(os.path.abspath(path))
    if (blocker := file_in_the_way(directory)) is not None:
        return f"{blocker} is a file, not a directory"
    if not os.access(_nearest_existing(directory), os.W_OK | os.X_OK):
        return f"cannot write in {_nearest_existing(directory)}"
    return None


def output_file(text: str) -> str:
    """argparse type of a file a script writes when it ends, checked now so that a bad --out is
    refused before the work, not after it."""
    if os.path.isdir(text) or text.endswith(os.sep):
        raise argparse.ArgumentTypeError(f"{text} is a directory; give a file path")
    if (problem := writable_parent(text)) is not None:
        raise argparse.ArgumentTypeError(f"{text}: {problem}")
    return text


def output_stem(stem: str, suffixes: tuple[str, ...], is_record) -> None:
    """Refuses (ValueError), before any work, an --out path stem whose files (stem + each suffix)
    cannot be written, or would replace files this tool did not write. Its own, from an earlier
    run with the same --out, may be replaced: those whose stem.json `is_record` accepts."""
    if os.path.isdir(stem) or stem.endswith(os.sep):
        raise ValueError(f"--out {stem} is a directory; give a path stem in it, such as "
                         f"{os.path.join(stem, 'name')}")
    if (problem := writable_parent(stem)) is not None:
        raise ValueError(f"--out {stem}: {problem}")
    present = [stem + suffix for suffix in suffixes if os.path.lexists(stem + suffix)]
    if present and not _holds_record(stem + ".json", is_record):
        raise ValueError(f"--out {stem}: {present[0]} exists and this tool did not write it; move it or "
                         f"choose another --out")


def _holds_record(path: str, is_record) -> bool:
    try:
        with open(path) as f:
            record = json.load(f)
    except (OSError, ValueError):
        return False
    return isinstance(record, dict) and is_record(record)


def positive_ints(text: str) -> list[int]:
    """argparse type of a comma list of counts or sizes."""
    return _items(text, positive_int, "integers")


def _int_tuple(text: str) -> tuple[int, ...]:
    return tuple(_items(text, int, "integers"))


def _float_list(text: str) -> list[float]:
    """A sweep's values of one field: each a grid point, so none twice."""
    values = _items(text, float, "numbers")
    if len(set(values)) < len(values):
        raise argparse.ArgumentTypeError(f"{text!r} repeats a value: each is a grid point")
    return values


def _single(kind, name: str, sweep: bool):
    def parse(text: str):
        if sweep and "," in text:
            raise argparse.ArgumentTypeError(
                f"{name} is static (it selects the compiled program): sweep only {', '.join(VMAPPABLE)}, "
                "or run one sweep per value")
        return kind(text)

    parse.__name__ = kind.__name__  # argparse names the type in "invalid int value"
    return parse


def explicit_flags(args) -> dict:
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(Config) if getattr(args, f.name) is not None}


def add_runtime_flags(parser: argparse.ArgumentParser) -> None:
    """Flags of how a CLI runs, not of what it trains."""
    parser.add_argument("--no-compile-cache", action="store_true", default=argparse.SUPPRESS,
                        help="do not keep compiled programs in jax's persistent cache (they are kept in "
                             "$QDRL_JAX_CACHE or ~/.cache/qdrl_jax/jax, so an identical run starts faster)")


def add_policy_flag(parser: argparse.ArgumentParser) -> None:
    """--policy of the commands that read a trained policy (render, export, circuit_diagram,
    eval_gymnasium.py, hardware_eval.py), as checkpoint.restore_sac picks it."""
    parser.add_argument("--policy", choices=("best", "latest"), default="best",
                        help="best: the best-evaluated policy (policy_best.msgpack); latest: the latest "
                             "checkpoint, else policy.msgpack")


def prepare_runtime(args) -> None:
    """Before anything compiles: the compilation cache, one line where jax sees no GPU that the
    machine has, and stdout line-buffered, so that a run's lines reach a file or a pipe (nohup,
    tee) as they are printed rather than when a block fills or the run ends."""
    import shutil

    if hasattr(sys.stdout, "reconfigure"):
        sys.stdout.reconfigure(line_buffering=True)

    from qdrl_jax import compile_cache

    compile_cache.enable(off=getattr(args, "no_compile_cache", False))
    import jax

    if shutil.which("nvidia-smi") and jax.default_backend() == "cpu":
        print("warning: this machine has an NVIDIA GPU but jax runs on the CPU; install jax's CUDA build with "
              "pip install -e '.[cuda12]' (or make train GPU=1)", file=sys.stderr)
