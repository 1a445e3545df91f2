"""Test-session settings, applied before jax is imported by any test module, and shared fixtures."""

import os

import pytest

# XLA:CPU at backend optimisation level 0 compiles about twice as fast and computes the same
# HLO; the suite is dominated by compiling MJX and circuit gradients, not by running them.
os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

# Many tests compile the same programs again (a run and its resume, a seed twice, a sweep member
# alone, an eval from the run's files): jax's persistent cache, shared by the xdist workers and the
# subprocesses that tests start, makes those compiles cache hits. The cache key holds the program,
# the compile options and the jax and XLA versions, so on one machine an old entry is never a
# wrong one. QDRL_TEST_JAX_CACHE moves it, and QDRL_TEST_JAX_CACHE= (empty) turns it off.
os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ.get("QDRL_TEST_JAX_CACHE", "/tmp/qdrl-test-jax-cache")
os.environ["QDRL_JAX_CACHE"] = os.environ["JAX_COMPILATION_CACHE_DIR"]  # what the CLIs under test use

# The suite's slowest files, slowest first (`pytest -n 2 --dist loadfile --durations=0` on the
# 2-core CPU machine). `make test` passes --no-loadscope-reorder, so xdist hands files out in
# collection order: the longest first, and the short files fill in at the end.
_SLOWEST_FIRST = ("test_train_walker.py", "test_envs.py", "test_reliability.py", "test_train.py", "test_render.py",
                  "test_sharding.py", "test_sweep.py", "test_heisenberg.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(_SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: each file stays in order


@pytest.fixture
def refusal(capsys):
    """refusal(call) -> the one line of a command refused with exit code 2 (on stderr, "PROG: error:
    ...", nothing on stdout), returned by `call` or raised by argparse as SystemExit."""

    def run(call) -> str:
        try:
            code = call()
        except SystemExit as stop:
            code = stop.code
        captured = capsys.readouterr()
        err = captured.err.strip().splitlines()
        assert code == 2 and len(err) == 1 and not captured.out.strip(), (code, err, captured.out)
        assert ": error: " in err[0] and not err[0].startswith("error"), err[0]
        return err[0]

    return run
