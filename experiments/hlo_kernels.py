"""How many kernels a compiled XLA program launches, read from its optimised HLO text, and which
loops copy buffers at every trip (`python experiments/hlo_kernels.py HLO.txt[.gz]`)."""

import re

FREE_OPS = {"parameter", "constant", "tuple", "get-tuple-element", "bitcast"}


def launches_work(line: str) -> bool:
    """Whether an instruction line of a compiled computation is an op that launches work (a
    fusion, a library call, a copy), not a free one (parameter, tuple, bitcast, ...)."""
    op = re.search(r"=\s.*?\b([a-z][a-z\-]*)\(", line)
    return bool(op) and op.group(1) not in FREE_OPS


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


if __name__ == "__main__":  # python experiments/hlo_kernels.py HLO.txt[.gz]: the loops' copies
    import gzip
    import sys

    path = sys.argv[1]
    with (gzip.open(path, "rt") if path.endswith(".gz") else open(path)) as f:
        text = f.read()
    rows = loop_copies(text)
    width = max([len(r[k]) for r in rows for k in ("holder", "body")] + [9]) + 2
    print(f"{'holder':<{width}}{'loop body':<{width}}{'trips':>6}{'copies per trip':>17}")
    for row in rows:
        trips = "?" if row["trips"] is None else row["trips"]
        print(f"{row['holder']:<{width}}{row['body']:<{width}}{trips:>6}{row['copies_per_trip']:>17}")
    entry = entry_name(text)
    outside = copies(computations(text)[entry])
    print(f"copies in the entry computation {entry}, outside every loop: {outside}")
