"""The package's shape: no import cycles, no measurements in the code, entry points that exist."""

from __future__ import annotations

import ast
import importlib
import re
import subprocess
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "qdrl_jax"


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> set[str]:
    """The qdrl_jax modules a file imports, at module level or inside functions; an
    `if __name__ == "__main__":` block runs in another module (__main__) and is left out."""
    tree = ast.parse(path.read_text())
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()

    def visit(node):
        if isinstance(node, ast.If) and ast.unparse(node.test) == "__name__ == '__main__'":
            return
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("qdrl_jax"))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            if base.startswith("qdrl_jax"):
                for alias in node.names:  # `from qdrl_jax import envs` imports the module envs
                    sub = f"{base}.{alias.name}"
                    found.add(sub if (PACKAGE.parent / (sub.replace(".", "/") + ".py")).exists()
                              or (PACKAGE.parent / sub.replace(".", "/")).is_dir() else base)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    found.discard(name)
    return found


def test_no_import_cycles():
    graph = {module_name(p): imports(p) for p in PACKAGE.rglob("*.py")}
    for start in graph:  # every module's reachable set must not contain it
        seen, stack = set(), list(graph[start])
        while stack:
            node = stack.pop()
            if node == start:
                raise AssertionError(f"import cycle through {start}")
            if node not in seen:
                seen.add(node)
                stack.extend(graph.get(node, ()))


def test_code_holds_no_measurement_diary():
    """GPU models, dates and commits belong in BENCHMARKS.md beside their figures, not in the code
    (the package, its benchmarks, experiments and tests; this test's own pattern aside)."""
    pattern = re.compile(r"\b(H100|H200|A100|V100|RTX)\b|\b20\d\d-\d\d-\d\d\b|\bcommit [0-9a-f]{7,}")
    code = [p for d in (PACKAGE, ROOT / "benchmarks", ROOT / "experiments", ROOT / "tests")
            for p in sorted(d.glob("**/*.py")) if p != Path(__file__).resolve()]
    hits = [f"{p.relative_to(ROOT)}:{i}: {line.strip()}" for p in code
            for i, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert not hits, "\n".join(hits)


def test_console_scripts_exist():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert set(scripts) == {"qdrl-train", "qdrl-sweep", "qdrl-render", "qdrl-export"}
    for target in scripts.values():
        module, _, func = target.partition(":")
        assert callable(getattr(importlib.import_module(module), func)), target


def test_tracked_files_stay_inside_the_repository_and_agree_with_gitignore():
    tracked_ignored = subprocess.run(["git", "ls-files", "-ci", "--exclude-standard"], cwd=ROOT,
                                     capture_output=True, text=True, check=True).stdout.split()
    assert not tracked_ignored, tracked_ignored
    outside = subprocess.run(["git", "grep", "-l", "-E", r"\.\./shared", "--", ":!*.md"], cwd=ROOT,
                             capture_output=True, text=True).stdout.split()
    assert not outside, outside
