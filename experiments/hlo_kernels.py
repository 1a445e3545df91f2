"""How many kernels a compiled XLA program launches, read from its optimised HLO text."""

import re

FREE_OPS = {"parameter", "constant", "tuple", "get-tuple-element", "bitcast"}


def kernel_count(compiled) -> int:
    """Top-level ops of the compiled entry computation that launch work (fusions, library calls,
    copies). At the sizes SAC runs, each costs a few microseconds of launch latency whatever it
    computes, so this count, not bytes or flops, predicts the time of small programs."""
    text = compiled.as_text()
    entry = text[text.index("\nENTRY"):]
    lines = entry[:entry.index("\n}")].splitlines()[1:]
    ops = [re.search(r"=\s.*?\b([a-z][a-z\-]*)\(", line) for line in lines]
    return sum(1 for m in ops if m and m.group(1) not in FREE_OPS)
