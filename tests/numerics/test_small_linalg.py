"""The unrolled small-matrix linear algebra equals numpy's on batches, falls back above its size
limit, and marks a matrix that is not positive definite with NaN as jnp.linalg does."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navsds.numerics import small_linalg as sl


def _spd(rng, shape, d):
    a = rng.normal(size=(*shape, d, d))
    return a @ np.swapaxes(a, -1, -2) + d * np.eye(d)


@pytest.mark.parametrize("d", [1, 2, 4, 9])
def test_cholesky_and_solves_match_numpy(d):
    rng = np.random.default_rng(d)
    a = _spd(rng, (3, 5), d)
    chol = np.asarray(jax.jit(sl.cholesky)(jnp.asarray(a)))
    np.testing.assert_allclose(chol, np.linalg.cholesky(a), rtol=1e-10, atol=1e-12)
    assert np.all(np.triu(chol, 1) == 0.0)
    b = rng.normal(size=(3, 5, d, 2))
    np.testing.assert_allclose(sl.lower_solve(chol, b), np.linalg.solve(chol, b), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(
        sl.lower_transpose_solve(chol, b), np.linalg.solve(np.swapaxes(chol, -1, -2), b), rtol=1e-9, atol=1e-12
    )
    np.testing.assert_allclose(sl.lower_inverse(chol), np.linalg.inv(chol), rtol=1e-9, atol=1e-12)
    v = rng.normal(size=(d,))  # one vector against the whole batch: batch dimensions broadcast
    np.testing.assert_allclose(
        sl.vector_lower_solve(chol, v), np.linalg.solve(chol, np.broadcast_to(v, (3, 5, d))[..., None])[..., 0]
    )
    np.testing.assert_allclose(
        sl.vector_lower_transpose_solve(chol, v),
        np.linalg.solve(np.swapaxes(chol, -1, -2), np.broadcast_to(v, (3, 5, d))[..., None])[..., 0],
    )


@pytest.mark.parametrize(("m", "k", "n"), [(1, 3, 2), (4, 4, 4), (2, 9, 3)])
def test_matmul_and_matvec_match_numpy(m, k, n):
    rng = np.random.default_rng(m * 100 + k * 10 + n)
    a, b, v = rng.normal(size=(6, m, k)), rng.normal(size=(k, n)), rng.normal(size=(6, k))
    np.testing.assert_allclose(sl.matmul(a, b), a @ b, rtol=1e-12)
    np.testing.assert_allclose(sl.matvec(a, v), np.einsum("bmk,bk->bm", a, v), rtol=1e-12)


def test_not_positive_definite_gives_nan_not_an_error():
    a = jnp.array([[[1.0, 2.0], [2.0, 1.0]], [[2.0, 0.0], [0.0, 3.0]]])
    chol = sl.cholesky(a)
    assert np.isnan(chol[0, 1, 1]) and np.isnan(jnp.linalg.cholesky(a[0])).any()
    np.testing.assert_allclose(chol[1], np.linalg.cholesky(np.asarray(a[1])))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_cholesky_inverse_is_the_inverse_and_exactly_symmetric(dtype):
    """A batch of SPD matrices, float32 and float64: (L L^T)^-1 agrees with numpy's inverse and its
    triangles are equal to the last bit (a solve alone leaves them an ulp apart, which numpyro's
    positive-definite support check refuses in float32)."""
    rng = np.random.default_rng(3)
    m = rng.normal(size=(50, 4, 4))
    a = m @ np.swapaxes(m, 1, 2) * 0.01 + 0.02 * np.eye(4)
    inv = sl.cholesky_inverse(jnp.linalg.cholesky(jnp.asarray(a, dtype)))
    assert inv.dtype == dtype
    np.testing.assert_array_equal(inv, jnp.swapaxes(inv, -1, -2))
    np.testing.assert_allclose(inv, np.linalg.inv(a), rtol=2e-3 if dtype == jnp.float32 else 1e-9)
