"""Kernels of a compiled program, for the benchmarks' tables."""

from __future__ import annotations

import re
from collections import Counter

FREE_OPS = {"parameter", "constant", "tuple", "get-tuple-element", "bitcast"}  # launch nothing


def entry_ops(compiled) -> Counter:
    """The ops of a compiled program's entry computation, by name, read from its optimised HLO
    text. On a GPU a loop that stays in the entry as `while` runs from the host, a trip at a
    time; one that records into a CUDA graph is inside a `call` of a command buffer instead."""
    ops = Counter()
    for line in _entry(compiled):
        op = re.search(r"=\s.*?\b([a-z][a-z0-9\-]*)\(", line)
        if op:
            ops[op.group(1)] += 1
    return ops


def kernel_count(compiled) -> int:
    """Instructions of a compiled program's entry computation that launch work (fusions, library
    calls, copies, loops). At SAC's sizes each costs a few microseconds of launch latency whatever
    it computes, so the count predicts small programs' time better than their flops do."""
    return sum(n for op, n in entry_ops(compiled).items() if op not in FREE_OPS)


def _entry(compiled) -> list[str]:
    lines = compiled.as_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("ENTRY "))
    end = next(i for i in range(start + 1, len(lines)) if lines[i].startswith("}"))
    return lines[start + 1:end]


def longest_chain(compiled) -> int:
    """Work-launching instructions on the longest dependency path through the entry computation:
    kernels that must run one after another however the CUDA graphs schedule the rest, so that a
    latency-bound program takes about this many kernels' latencies. Read it off XLA's default
    compile: a loop or command buffer in the entry counts as one, whatever it holds."""
    depth = {}
    for line in _entry(compiled):
        found = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = .*?\b([a-z][a-z0-9\-]*)\(", line)
        if not found:
            continue
        name, op = found.groups()
        i = open_at = found.end()  # the operands end at the matching parenthesis; attributes follow
        level = 1
        while level and i < len(line):
            level += {"(": 1, ")": -1}.get(line[i], 0)
            i += 1
        operands = re.findall(r"%([\w.\-]+)", line[open_at:i])
        depth[name] = max((depth.get(o, 0) for o in operands), default=0) + (op not in FREE_OPS)
    return max(depth.values(), default=0)
