"""How many kernels a compiled XLA program launches, read from its optimised HLO text, which loops
copy buffers at every trip (`python experiments/hlo_kernels.py HLO.txt[.gz]`), and the longest chain
of dependent kernels in one computation (`... HLO.txt[.gz] --chain COMPUTATION`)."""

import re

FREE_OPS = {"parameter", "constant", "tuple", "get-tuple-element", "bitcast"}


def launches_work(line: str) -> bool:
    """Whether an instruction line of a compiled computation is an op that launches work (a
    fusion, a library call, a copy), not a free one (parameter, tuple, bitcast, ...)."""
    op = re.search(r"=\s.*?\b([a-z][a-z\-]*)\(", line)
    return bool(op) and op.group(1) not in FREE_OPS


def instruction(line: str):
    """(name, shape, the rest after the name) of an HLO instruction line, or None."""
    m = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = (\S+)(.*)", line)
    return m and m.groups()


def kernel_count(compiled) -> int:
    """Top-level ops of the compiled entry computation that launch work (fusions, library calls,
    copies). At the sizes SAC runs, each costs a few microseconds of launch latency whatever it
    computes, so this count, not bytes or flops, predicts the time of small programs."""
    text = compiled.as_text()
    return sum(1 for line in computations(text)[entry_name(text)] if launches_work(line))


def entry_name(text: str) -> str:
    """The name of an HLO module's entry computation (a key of `computations(text)`)."""
    return re.search(r"^ENTRY %?([\w.\-]+)", text, re.M).group(1)


def computations(text: str) -> dict:
    """{computation name: its instruction lines} of an HLO module's text."""
    comps, current = {}, None
    for line in text.splitlines():
        header = re.match(r"^(?:ENTRY )?%?([\w.\-]+) .*\{$", line)
        if header:
            current = comps.setdefault(header.group(1), [])
        elif current is not None and line.strip() != "}":
            current.append(line)
    return comps


def copies(lines: list[str]) -> int:
    """Copy ops among a computation's instruction lines."""
    return sum(1 for line in lines if re.search(r"=\s\S+\scopy\(", line))


def loop_copies(text: str) -> list[dict]:
    """Each while loop of an optimised HLO module: the computation holding it, its body, its
    trip count where XLA knows it, and the copy ops its body runs at every trip (a copy whose
    source XLA cannot alias with the loop's carried buffer: one small kernel each)."""
    comps = computations(text)
    rows = []
    for holder, lines in comps.items():
        for line in lines:
            if " while(" not in line:
                continue
            body = re.search(r"body=%([\w.\-]+)", line).group(1)
            trips = re.search(r'"known_trip_count":\{"n":"(\d+)"\}', line)
            rows.append({"holder": holder, "body": body, "trips": int(trips.group(1)) if trips else None,
                         "copies_per_trip": copies(comps.get(body, []))})
    return rows


def longest_chain(lines: list[str]) -> list[str]:
    """The longest chain of work-launching ops (launches_work) in a computation, each depending on
    the one before through its operands: under concurrent CUDA graphs, off-chain kernels may
    overlap, these may not. Returns the chain's instruction names in order."""
    depth, prev = {}, {}
    for line in lines:
        parsed = instruction(line)
        if not parsed:
            continue
        name, _, rest = parsed
        operands = re.findall(r"%([\w.\-]+)", re.split(r"calls=|, metadata=", rest)[0])
        best = max((o for o in operands if o in depth), key=lambda o: depth[o][0], default=None)
        work = launches_work(line)
        depth[name] = ((depth[best][0] if best else 0) + work, work)
        prev[name] = best
    chain, name = [], max(depth, key=lambda n: depth[n][0], default=None)
    while name:
        if depth[name][1]:
            chain.append(name)
        name = prev[name]
    return chain[::-1]


if __name__ == "__main__":  # python experiments/hlo_kernels.py HLO.txt[.gz] [--chain COMPUTATION]
    import gzip
    import sys

    path = sys.argv[1]
    with (gzip.open(path, "rt") if path.endswith(".gz") else open(path)) as f:
        text = f.read()
    if "--chain" in sys.argv:
        lines = computations(text)[sys.argv[sys.argv.index("--chain") + 1]]
        chain = longest_chain(lines)
        print(f"{sum(map(launches_work, lines))} ops launch work, {len(chain)} in the longest dependent chain:")
        shapes = {parsed[0]: parsed[1] for parsed in map(instruction, lines) if parsed}
        for name in chain:
            print(f"  {name:<40} {shapes[name][:60]}")
        sys.exit(0)
    rows = loop_copies(text)
    width = max([len(r[k]) for r in rows for k in ("holder", "body")] + [9]) + 2
    print(f"{'holder':<{width}}{'loop body':<{width}}{'trips':>6}{'copies per trip':>17}")
    for row in rows:
        trips = "?" if row["trips"] is None else row["trips"]
        print(f"{row['holder']:<{width}}{row['body']:<{width}}{trips:>6}{row['copies_per_trip']:>17}")
    entry = entry_name(text)
    outside = copies(computations(text)[entry])
    print(f"copies in the entry computation {entry}, outside every loop: {outside}")
