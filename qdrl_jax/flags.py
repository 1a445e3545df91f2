"""Command-line flags from Config: one flag per field, shared by qdrl-train and qdrl-sweep."""

from __future__ import annotations

import argparse
import dataclasses
import re
import sys

from qdrl_jax.config import ENVS, VMAPPABLE, Config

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
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def field_default(field: dataclasses.Field):
    return field.default if field.default is not dataclasses.MISSING else field.default_factory()


def add_config_flags(parser: argparse.ArgumentParser, lists: tuple[str, ...] = ()) -> None:
    """One flag per Config field (--total-steps for total_steps), default None so that only the
    flags given override the config; fields in `lists` take comma lists of floats (a sweep's grid)."""
    for field in dataclasses.fields(Config):
        flag = "--" + field.name.replace("_", "-")
        default = field_default(field)
        per_env = {env: spec.training[field.name] for env, spec in ENVS.items() if field.name in spec.training}
        shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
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


def _int_tuple(text: str) -> tuple[int, ...]:
    return tuple(int(t) for t in text.split(",") if t)


def _float_list(text: str) -> list[float]:
    values = [float(t) for t in text.split(",") if t.strip()]
    if not values:
        raise argparse.ArgumentTypeError("no value given")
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
    parser.add_argument("--no-compile-cache", action="store_true",
                        help="do not keep compiled programs in jax's persistent cache (default: kept in "
                             "$QDRL_JAX_CACHE or ~/.cache/qdrl_jax/jax, so an identical run starts faster)")


def add_policy_flag(parser: argparse.ArgumentParser) -> None:
    """--policy of the commands that read a trained policy (render, export, eval_gymnasium.py,
    hardware_eval.py)."""
    parser.add_argument("--policy", choices=("best", "latest"), default="best",
                        help="best: the best-evaluated policy (policy_best.msgpack); latest: the latest checkpoint")


def prepare_runtime(args) -> None:
    """Before anything compiles: the compilation cache, and one line where jax sees no GPU that
    the machine has."""
    import shutil

    from qdrl_jax import compile_cache

    compile_cache.enable(off=getattr(args, "no_compile_cache", False))
    import jax

    if shutil.which("nvidia-smi") and jax.default_backend() == "cpu":
        print("warning: this machine has an NVIDIA GPU but jax runs on the CPU; install jax's CUDA build with "
              "pip install -e '.[cuda12]' (or make train GPU=1)", file=sys.stderr)
