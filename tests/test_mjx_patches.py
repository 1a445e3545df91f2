"""qdrl_jax.mjx_patches: the inlined factorisation and solves against jax.scipy's, and the MJX swaps."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco.mjx._src import smooth as mjx_smooth

from qdrl_jax import mjx_patches


def _spd(rng, batch, n):
    a = rng.normal(size=(batch, n, n))
    return (np.einsum("bij,bkj->bik", a, a) + n * np.eye(n)).astype(np.float32)


@pytest.mark.parametrize("lower", [False, True])
@pytest.mark.parametrize("n", [1, 2, 9])
def test_factor_and_solve_match_jax_scipy(n, lower):
    rng = np.random.default_rng(n)
    a = _spd(rng, 6, n)
    ours = jax.jit(jax.vmap(lambda m: mjx_patches.cho_factor(m, lower)[0]))(a)
    theirs = jax.vmap(lambda m: jax.scipy.linalg.cho_factor(m, lower)[0])(a)
    np.testing.assert_allclose(ours, theirs, rtol=2e-6, atol=2e-6)  # the zero triangle included
    for b in (rng.normal(size=(6, n)), rng.normal(size=(6, n, 3))):
        b = b.astype(np.float32)
        x = jax.jit(jax.vmap(lambda c, r: mjx_patches.cho_solve((c, lower), r)))(ours, b)
        np.testing.assert_allclose(np.einsum("bij,bj...->bi...", a, x), b, rtol=0, atol=1e-4 * np.abs(b).max())
        want = jax.vmap(lambda c, r: jax.scipy.linalg.cho_solve((c, lower), r))(theirs, b)
        np.testing.assert_allclose(x, want, rtol=1e-5, atol=1e-5)


def test_factor_reads_one_triangle_as_lapack_does():
    a = _spd(np.random.default_rng(0), 1, 4)[0]
    junk = np.triu(np.full((4, 4), 7.0, np.float32), 1)
    np.testing.assert_array_equal(mjx_patches.cho_factor(jnp.asarray(a * np.tri(4) + junk), True)[0],
                                  mjx_patches.cho_factor(jnp.asarray(a), True)[0])
    np.testing.assert_array_equal(mjx_patches.cho_factor(jnp.asarray(a * np.tri(4).T + junk.T), False)[0],
                                  mjx_patches.cho_factor(jnp.asarray(a), False)[0])


def test_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="square"):
        mjx_patches.cho_factor(jnp.ones((2, 3)))
    with pytest.raises(ValueError, match="factor"):
        mjx_patches.cho_solve((jnp.eye(3), False), jnp.ones(4))


def test_swap_inlines_small_matrices_only_and_is_undone():
    """Inside the block MJX's modules see the inline functions for at most max_size rows and
    jax's own above; the block refuses to have replaced nothing; afterwards MJX sees jax again."""
    rng = np.random.default_rng(1)
    small, big = jnp.asarray(_spd(rng, 1, 3)[0]), jnp.asarray(_spd(rng, 1, 5)[0])
    trace = lambda m: str(jax.make_jaxpr(lambda x: mjx_smooth.jax.scipy.linalg.cho_factor(x)[0])(m))  # noqa: E731
    with mjx_patches.inline_cholesky(max_size=4):
        assert "cholesky" not in trace(small) and "cholesky" in trace(big)
        np.testing.assert_allclose(mjx_smooth.jax.scipy.linalg.cho_solve(
            mjx_smooth.jax.scipy.linalg.cho_factor(big), jnp.ones(5)), np.linalg.solve(big, np.ones(5)), rtol=1e-5)
    assert mjx_smooth.jax is jax
    with pytest.raises(RuntimeError, match="nothing to replace"):
        with mjx_patches.inline_cholesky(max_size=4):
            trace(big)
    assert mjx_smooth.jax is jax


def test_swaps_nest_in_the_solver_module():
    """The solver-loop and Cholesky swaps both replace names under MJX's solver module's `jax`:
    inside both, each replacement is seen and every other name is jax's; leaving restores jax."""
    from mujoco.mjx._src import solver as mjx_solver

    with pytest.raises(RuntimeError, match="no jax.lax.while_loop"), mjx_patches.fixed_newton_loop(2):
        with mjx_patches.inline_cholesky():
            seen = mjx_solver.jax
            assert seen.scipy.linalg.cho_factor is not jax.scipy.linalg.cho_factor
            assert seen.lax.while_loop is not jax.lax.while_loop
            assert seen.lax.cond is jax.lax.cond and seen.numpy is jax.numpy
            seen.scipy.linalg.cho_factor(jnp.eye(2))
        assert mjx_solver.jax.scipy.linalg.cho_factor is jax.scipy.linalg.cho_factor
    assert mjx_solver.jax is jax


def test_not_positive_definite_gives_nan_as_jax_does():
    a = jnp.asarray([[1.0, 2.0], [2.0, 1.0]])  # eigenvalues 3 and -1
    assert np.isnan(np.asarray(jax.scipy.linalg.cho_factor(a)[0])).any()
    assert np.isnan(np.asarray(mjx_patches.cho_factor(a)[0])).any()
    assert np.isnan(np.asarray(mjx_patches.cho_solve(mjx_patches.cho_factor(a), jnp.ones(2)))).all()


def test_rsqrt_from_bits_is_f32_exact_enough():
    x = jnp.asarray(np.geomspace(1e-30, 1e30, 10_001, dtype=np.float32))
    np.testing.assert_allclose(mjx_patches._rsqrt(x), 1 / np.sqrt(np.asarray(x, np.float64)), rtol=4e-7)
    assert np.isnan(np.asarray(mjx_patches._rsqrt(jnp.asarray([0.0, -1.0, np.nan], jnp.float32)))).all()


def test_inline_factorisation_calls_no_library():
    """What lets the GPU graphs record the step: jax's factorisation is a library call (a
    custom call in the compiled program), the inline one is plain arithmetic."""
    a = jnp.ones((4, 3, 3))
    text = lambda lib: jax.jit(jax.vmap(lambda m: lib.cho_factor(m)[0])).lower(a).compile().as_text()  # noqa: E731
    assert "custom-call" in text(jax.scipy.linalg) and "custom-call" not in text(mjx_patches)
