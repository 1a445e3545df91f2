"""Kernels of one batched Cholesky factorisation and solve, compiled for this machine's backend:
jax.scipy's against qdrl_jax.cholesky's inline one (the env option cholesky="inline").

  python experiments/cholesky_kernels.py [--batch 128] [--size 9]

Counts the kernels (ops that launch work, as hlo_kernels.py counts them: fusions, library calls,
copies, ...) of the compiled entry computation, and the longest chain of them in which each waits
for the one before: on a GPU a chain of small kernels, not their number, sets the time when
independent ones run concurrently (qdrl_jax/graphs.py).
"""

from __future__ import annotations

import argparse
import re

import jax
import jax.numpy as jnp

from hlo_kernels import computations, entry_name, launches_work
from qdrl_jax import cholesky

def kernels(fn, *args) -> tuple[int, int]:
    """(kernels, longest chain of dependent kernels) in fn's compiled entry computation; a kernel
    is an op that launches work, as `hlo_kernels.kernel_count` counts them."""
    text = jax.jit(fn).lower(*args).compile().as_text()
    depth: dict[str, int] = {}
    count = 0
    for line in computations(text)[entry_name(text)]:
        name = re.match(r"\s*(?:ROOT )?%([\w.\-]+) = ", line)
        if not name:
            continue
        kernel = launches_work(line)
        count += kernel
        operands = re.findall(r"%([\w.\-]+)", line[name.end():])
        depth[name.group(1)] = kernel + max([depth.get(o, 0) for o in operands] or [0])
    return count, max(depth.values(), default=0)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--size", type=int, default=9, help="rows (walker2d: 9 dofs)")
    args = parser.parse_args()
    a, b = jnp.ones((args.batch, args.size, args.size)), jnp.ones((args.batch, args.size))
    sides = {"jax.scipy": jax.scipy.linalg, "inline": cholesky}
    print(f"backend {jax.default_backend()}, {args.batch} matrices of {args.size}x{args.size}")
    print(f"{'implementation':<12} {'kernels':>8} {'chain':>6}")
    for name, lib in sides.items():
        n, chain = kernels(jax.vmap(lambda m, v, lib=lib: lib.cho_solve(lib.cho_factor(m), v)), a, b)
        print(f"{name:<12} {n:>8} {chain:>6}")


if __name__ == "__main__":
    main()
