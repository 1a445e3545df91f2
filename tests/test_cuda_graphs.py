"""The GPU graph options: chosen only on a GPU, for the training programs and an MLP policy's
evaluation, and the very settings the benchmarks set as flags."""

import dataclasses
import glob
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

from qdrl_jax import cuda_graphs

# The XLA_FLAGS that BENCHMARKS.md measured, before they became qdrl_jax.cuda_graphs' options.
MEASURED_FLAGS = ("--xla_gpu_command_buffer_scheduling_mode=CONCURRENT "
                  "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL "
                  "--xla_gpu_command_buffer_unroll_loops=true")

COMPILE = """
import jax, jax.numpy as jnp, sys
from qdrl_jax import cuda_graphs
options = cuda_graphs.CONCURRENT_GRAPHS if sys.argv[1] == "options" else None
jax.jit(lambda x: jnp.sin(x) * 2, compiler_options=options).lower(jnp.ones(3)).compile()
"""


def test_options_only_on_a_gpu():
    assert cuda_graphs.compiler_options(backend="gpu") == cuda_graphs.CONCURRENT_GRAPHS
    assert cuda_graphs.compiler_options(backend="cpu") == {}
    assert cuda_graphs.compiler_options() == ({} if jax.default_backend() != "gpu" else cuda_graphs.CONCURRENT_GRAPHS)


def test_xla_validates_the_option_values():
    f = lambda x: jnp.sin(x) * 2  # noqa: E731
    compiled = jax.jit(f, compiler_options=cuda_graphs.CONCURRENT_GRAPHS).lower(jnp.ones(3)).compile()
    assert jnp.array_equal(compiled(jnp.ones(3)), f(jnp.ones(3)))
    with pytest.raises(Exception, match="not a valid enum value"):  # so a typo in the options would fail above
        jax.jit(f, compiler_options={"xla_gpu_command_buffer_scheduling_mode": "CONCURENT"}).lower(jnp.ones(3)).compile()


def debug_options(tmp_path, how: str, xla_flags: str) -> list[str]:
    """The non-default XLA debug options of one compile, as XLA dumps them."""
    dump = tmp_path / how
    env = {**os.environ, "XLA_FLAGS": f"--xla_dump_to={dump} {xla_flags}".strip(), "JAX_PLATFORMS": "cpu"}
    subprocess.run([sys.executable, "-c", COMPILE, how], env=env, check=True, capture_output=True, timeout=300)
    (path,) = glob.glob(str(dump / "*jit__lambda*.debug_options"))
    with open(path) as f:
        return sorted(line for line in f.read().splitlines() if not line.startswith("xla_dump_to"))


def test_options_equal_the_measured_flags(tmp_path):
    """XLA's defaults may change between jaxlib versions: COMMAND_TYPES replaces the default
    list, so it must still be that list plus WHILE and CONDITIONAL."""
    from_flags = debug_options(tmp_path, "flags", MEASURED_FLAGS)
    from_options = debug_options(tmp_path, "options", "")
    assert any("CONCURRENT" in line for line in from_flags)
    assert from_options == from_flags


def _body(carry, x):
    carry = jnp.sin(carry) * 1.1 + (0.3 if x is None else x)
    return carry, {"sum": carry.sum(), "head": carry[:2]}


def _whiles(compiled_text: str) -> list[str]:
    return [line for line in compiled_text.splitlines() if " while(" in line]


@pytest.mark.parametrize("with_xs", [False, True])
def test_hidden_length_scan_is_scan_without_a_trip_count(with_xs):
    """The same trips, bit for bit, and XLA no longer knows the loop's length: the property the GPU
    graphs need in order not to unroll it (qdrl_jax/cuda_graphs.py)."""
    init, xs = jnp.linspace(0.0, 1.0, 8), (jnp.arange(5.0) / 7 if with_xs else None)
    plain = jax.jit(lambda c: cuda_graphs.scan(_body, c, 5, False, xs))
    hidden = jax.jit(lambda c: cuda_graphs.scan(_body, c, 5, True, xs))
    for a, b in zip(jax.tree_util.tree_leaves(plain(init)), jax.tree_util.tree_leaves(hidden(init))):
        assert a.shape == b.shape and jnp.array_equal(a, b)
    hidden_text = hidden.lower(init).compile().as_text()
    (plain_loop,) = _whiles(plain.lower(init).compile().as_text())
    (hidden_loop,) = _whiles(hidden_text)
    assert '"known_trip_count":{"n":"5"}' in plain_loop
    assert "known_trip_count" not in hidden_loop
    assert "dynamic-slice" not in hidden_text and "dynamic-update-slice" not in hidden_text  # rows by select


def test_hidden_length_scan_reads_and_writes_rows_exactly():
    """Rows of every dtype come back bit for bit (-0.0 and NaN included), and no trips is a scan's
    no trips."""
    xs = {"f": jnp.array([1.5, -0.0, jnp.nan, -2.0]), "i": jnp.array([3, -1, 7, 0], jnp.int32),
          "b": jnp.array([True, False, True, False])}

    def body(carry, x):
        return carry + 1, {"f": x["f"], "i": x["i"] * 2, "b": ~x["b"], "scalar": 2.0}

    for length, rows in ((4, xs), (0, jax.tree_util.tree_map(lambda a: a[:0], xs))):
        want = jax.lax.scan(body, jnp.int32(0), rows, length=length)
        got = jax.jit(lambda r: cuda_graphs.scan(body, jnp.int32(0), length, True, r))(rows)
        for a, b in zip(jax.tree_util.tree_leaves(want), jax.tree_util.tree_leaves(got)):
            assert a.dtype == b.dtype and a.shape == b.shape
            assert jnp.array_equal(jax.lax.bitcast_convert_type(a, jnp.uint32) if a.dtype == jnp.float32 else a,
                                   jax.lax.bitcast_convert_type(b, jnp.uint32) if b.dtype == jnp.float32 else b)
    with pytest.raises(ValueError, match="do not match length"):
        cuda_graphs.scan(body, jnp.int32(0), 3, True, xs)


@pytest.mark.parametrize("quantum", [False, True])
def test_an_mlp_policys_evaluation_records_as_the_training_does_and_a_circuits_does_not(monkeypatch, quantum):
    """Where the training loops hide their length (on a GPU, faked here), an MLP policy's
    evaluation hides its loop too and compiles with the graph options; a circuit's evaluation is a
    plain scan under XLA's defaults."""
    from qdrl_jax.config import Config
    from qdrl_jax.train import make_train, with_env_defaults

    config = with_env_defaults(Config(), {"env": "point", "quantum": quantum, "num_envs": 2, "eval_episodes": 2,
                                          "hidden": (8,), "buffer_size": 64, "learning_starts": 8, "episode_length": 5})
    monkeypatch.setattr(cuda_graphs, "compiler_options", lambda backend=None: {"graphs": 1})
    trainer, key, hidden = make_train(config, hide_env_loops=True), jax.random.PRNGKey(0), []
    real_scan = cuda_graphs.scan
    monkeypatch.setattr(cuda_graphs, "scan", lambda body, init, length, hide, xs=None:
                        hidden.append(hide) or real_scan(body, init, length, hide, xs))
    jax.eval_shape(trainer.evaluate_policy, trainer.sac.init(key), key)
    assert hidden == [not quantum]
    assert trainer.evaluation_options == ({} if quantum else {"graphs": 1})
    jax.eval_shape(trainer.init, key)
    assert hidden[1:] == [True]


def test_env_loops_hide_their_length_on_a_gpu_where_the_env_step_records_whole(monkeypatch):
    from qdrl_jax import envs, train
    from qdrl_jax.config import Config

    walker = envs.make("walker2d")
    assert walker.records_whole and not envs.make("walker2d", mjx_step=True).records_whole
    assert not envs.make("humanoid").records_whole  # its factorisations stay jax's
    hidden = []
    monkeypatch.setattr(cuda_graphs, "scan", lambda body, init, length, hide, xs=None: hidden.append(hide) or (init, None))
    for backend, mjx_step, want in (("cpu", False, False), ("gpu", False, True), ("gpu", True, False)):
        monkeypatch.setattr(cuda_graphs, "compiler_options", lambda backend=None, b=backend: {"gpu": {"x": 1}}.get(b, {}))
        train.make_train(Config(env="walker2d", mjx_step=mjx_step)).env_loop(None, 0, 1)
        assert hidden.pop() is want, (backend, mjx_step)


def test_hidden_env_loops_train_as_the_scans_do():
    """On the CPU the hidden-length loops are the scans' computation: prefill, chunks and an
    evaluation give bit-identical states and outputs."""
    from qdrl_jax.train import make_train, with_env_defaults
    from qdrl_jax.config import Config

    config = with_env_defaults(Config(), {"env": "point", "total_steps": 200, "num_envs": 4, "batch_size": 16,
                                          "updates_per_step": 1, "steps_per_chunk": 5, "learning_starts": 64,
                                          "eval_episodes": 2, "hidden": (8,), "buffer_size": 256})
    results = []
    for hide in (False, True):
        state, outs, final = jax.jit(make_train(config, hide_env_loops=hide).train)(jax.random.PRNGKey(3))
        results.append(jax.tree_util.tree_leaves((state, outs, final)))
    for a, b in zip(*results):
        assert a.shape == b.shape and jnp.array_equal(a, b, equal_nan=True)


def test_updates_under_shots_run_as_a_hidden_loop_on_a_gpu_with_the_same_result(monkeypatch):
    """A shot's binomial draw is a while loop that XLA:GPU refuses inside the updates' unrolled
    loop, so on a GPU with shots the updates hide their length; on the CPU that is the same
    computation, bit for bit, as the scan that runs without shots or off a GPU."""
    from qdrl_jax.config import Config
    from qdrl_jax.replay import Transition
    from qdrl_jax.sac import make_sac
    from qdrl_jax.train import with_env_defaults

    config = with_env_defaults(Config(), {"env": "point", "quantum": True, "shots": 100, "n_qubits": 3,
                                          "hidden": (8,), "batch_size": 4})
    obs_dim, act_dim, updates = 3, 2, 3
    k_obs, k_next, k_act, k_rew = jax.random.split(jax.random.PRNGKey(1), 4)
    shape = (updates, config.batch_size)
    batches = Transition(obs=jax.random.normal(k_obs, shape + (obs_dim,)),
                         action=jax.random.uniform(k_act, shape + (act_dim,), minval=-1, maxval=1),
                         reward=jax.random.normal(k_rew, shape), next_obs=jax.random.normal(k_next, shape + (obs_dim,)),
                         terminated=jnp.zeros(shape), valid=jnp.ones(shape))
    real_scan, hidden, results = cuda_graphs.scan, [], []
    monkeypatch.setattr(cuda_graphs, "scan", lambda body, init, length, hide, xs=None:
                        hidden.append(hide) or real_scan(body, init, length, hide, xs))
    for backend, shots, want in (("cpu", 100, False), ("gpu", 100, True), ("gpu", 0, False)):
        monkeypatch.setattr(cuda_graphs, "compiler_options", lambda backend=None, b=backend: {"gpu": {"x": 1}}.get(b, {}))
        sac = make_sac(dataclasses.replace(config, shots=shots), obs_dim, act_dim)
        state = sac.init(jax.random.PRNGKey(0))
        results.append(jax.tree_util.tree_leaves(jax.jit(sac.update_many)(state, batches, jax.random.PRNGKey(2))))
        assert hidden.pop() is want, (backend, shots)
    for a, b in zip(results[0], results[1]):
        assert a.shape == b.shape and jnp.array_equal(a, b)
