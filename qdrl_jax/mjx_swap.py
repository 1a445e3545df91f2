"""Replace some of the `jax` functions one MJX module calls, while a step is traced.

MJX modules reach jax through their own module global `jax` (`jax.lax.while_loop`,
`jax.scipy.linalg.cho_factor`, ...). Swapping that one name for a view of jax in which a few
attributes are ours changes what MJX traces inside the block and nothing outside it: no other
module, and no program traced before or after. Views stack, so blocks nest (the solver-loop
and the Cholesky swaps both reach MJX's solver module). The swap is a module global: trace
from one thread.
"""

from __future__ import annotations

import contextlib
from types import ModuleType


class _View:
    """`base` with some attributes replaced; every other attribute is base's own."""

    def __init__(self, base, replacements: dict):
        self._base = base
        self.__dict__.update(replacements)

    def __getattr__(self, name):
        return getattr(self._base, name)


def _view(base, path: tuple[str, ...], replacements: dict):
    if not path:
        return _View(base, replacements)
    head = path[0]
    return _View(base, {head: _view(getattr(base, head), path[1:], replacements)})


@contextlib.contextmanager
def swapped(modules: tuple[ModuleType, ...], path: str, **replacements):
    """Within the block, each module's `jax.<path>.<name>` is `replacements[name]`.

    `path` is dotted below jax ("lax", "scipy.linalg"); each module must use the name `jax`."""
    parts = tuple(path.split(".")) if path else ()
    saved = []
    try:
        for module in modules:
            saved.append((module, module.jax))
            module.jax = _view(module.jax, parts, replacements)
        yield
    finally:
        for module, real in reversed(saved):
            module.jax = real
