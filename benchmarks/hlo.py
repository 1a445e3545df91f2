"""Kernels of a compiled program, for the benchmarks' tables."""

from __future__ import annotations

import re
from collections import Counter

FREE_OPS = {"parameter", "constant", "tuple", "get-tuple-element", "bitcast"}  # launch nothing


def entry_ops(compiled) -> Counter:
    """The ops of a compiled program's entry computation, by name, read from its optimised HLO
    text. On a GPU a loop that stays in the entry as `while` runs from the host, a trip at a
    time; one that records into a CUDA graph is inside a `call` of a command buffer instead."""
    lines = compiled.as_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("ENTRY "))
    ops = Counter()
    for line in lines[start + 1:]:
        if line.startswith("}"):
            break
        op = re.search(r"=\s.*?\b([a-z][a-z\-]*)\(", line)
        if op:
            ops[op.group(1)] += 1
    return ops


def kernel_count(compiled) -> int:
    """Instructions of a compiled program's entry computation that launch work (fusions, library
    calls, copies, loops). At SAC's sizes each costs a few microseconds of launch latency whatever
    it computes, so the count predicts small programs' time better than their flops do."""
    return sum(n for op, n in entry_ops(compiled).items() if op not in FREE_OPS)
