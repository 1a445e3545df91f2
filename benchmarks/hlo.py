"""Kernels of a compiled program, for the benchmarks' tables."""

from __future__ import annotations

import re

FREE_OPS = {"parameter", "constant", "tuple", "get-tuple-element", "bitcast"}  # launch nothing


def kernel_count(compiled) -> int:
    """Instructions of a compiled program's entry computation that launch work (fusions, library
    calls, copies, loops), read from its optimised HLO text. At SAC's sizes each costs a few
    microseconds of launch latency whatever it computes, so the count predicts small programs'
    time better than their flops do."""
    lines = compiled.as_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("ENTRY "))
    count = 0
    for line in lines[start + 1:]:
        if line.startswith("}"):
            break
        op = re.search(r"=\s.*?\b([a-z][a-z\-]*)\(", line)
        count += bool(op) and op.group(1) not in FREE_OPS
    return count
