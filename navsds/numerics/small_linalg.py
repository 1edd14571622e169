"""Cholesky factors and triangular solves of batches of small matrices, unrolled over their static
size D: the per-step linear algebra of the Laplace step (D = 4 states) and of the 2-D mixture fits.

Why not ``jnp.linalg.cholesky`` / ``solve_triangular``: on CPU, XLA runs a batch of small matrices
through a general loop per call. A [300, 4, 4] Cholesky inside a ``lax.scan`` step measured ~0.3 ms,
so a block-tridiagonal factorisation of 300 sequences x 91 steps took 30 ms; written out element by
element, the D (D + 1) / 2 entries are elementwise operations over the batch that XLA fuses into a
few kernels. Above :data:`MAX_UNROLLED` the code size grows as D^3 and the library routines are used.

All functions take any leading batch shape (broadcast) and follow the library routines' conventions:
a matrix that is not positive definite gives NaN entries, never an exception.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_solve, solve_triangular

#: Largest D written out element by element.
MAX_UNROLLED = 8


def _stack(rows: list[list[jax.Array]]) -> jax.Array:
    return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)


def _broadcast_batch(factor: jax.Array, b: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``factor`` [..., D, D] and ``b`` [..., D, M] with their batch dimensions broadcast to one
    shape (``solve_triangular`` does not broadcast them)."""
    shape = jnp.broadcast_shapes(factor.shape[:-2], b.shape[:-2])
    return jnp.broadcast_to(factor, (*shape, *factor.shape[-2:])), jnp.broadcast_to(b, (*shape, *b.shape[-2:]))


def cholesky(a: jax.Array) -> jax.Array:
    """[..., D, D] lower Cholesky factor L of symmetric positive-definite ``a`` (a = L L^T; only the
    lower triangle of ``a`` is read, as ``jnp.linalg.cholesky``)."""
    d = a.shape[-1]
    if d > MAX_UNROLLED:
        return jnp.linalg.cholesky(a)
    lo: list[list[jax.Array | None]] = [[None] * d for _ in range(d)]
    for j in range(d):
        diag = a[..., j, j]
        for k in range(j):
            diag = diag - lo[j][k] ** 2
        lo[j][j] = jnp.sqrt(diag)
        for i in range(j + 1, d):
            entry = a[..., i, j]
            for k in range(j):
                entry = entry - lo[i][k] * lo[j][k]
            lo[i][j] = entry / lo[j][j]
    zero = jnp.zeros_like(lo[0][0])
    return _stack([[lo[i][j] if j <= i else zero for j in range(d)] for i in range(d)])


def lower_solve(factor: jax.Array, b: jax.Array) -> jax.Array:
    """``factor^-1 b`` for lower-triangular ``factor`` [..., D, D] and ``b`` [..., D, M] (forward
    substitution; batch dimensions broadcast)."""
    d = factor.shape[-1]
    if d > MAX_UNROLLED:
        return solve_triangular(*_broadcast_batch(factor, b), lower=True)
    rows: list[jax.Array] = []
    for i in range(d):
        row = b[..., i, :]
        for k in range(i):
            row = row - factor[..., i, k, None] * rows[k]
        rows.append(row / factor[..., i, i, None])
    return jnp.stack(rows, axis=-2)


def lower_transpose_solve(factor: jax.Array, b: jax.Array) -> jax.Array:
    """``factor^-T b`` for lower-triangular ``factor`` [..., D, D] and ``b`` [..., D, M] (back
    substitution with the transpose; batch dimensions broadcast)."""
    d = factor.shape[-1]
    if d > MAX_UNROLLED:
        return solve_triangular(*_broadcast_batch(factor, b), lower=True, trans="T")
    rows: list[jax.Array | None] = [None] * d
    for i in reversed(range(d)):
        row = b[..., i, :]
        for k in range(i + 1, d):
            row = row - factor[..., k, i, None] * rows[k]
        rows[i] = row / factor[..., i, i, None]
    return jnp.stack(rows, axis=-2)


def matmul(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a @ b`` for ``a`` [..., M, K] and ``b`` [..., K, N] (batch dimensions broadcast), as a sum of
    K outer products of a column and a row when M, K and N are all at most :data:`MAX_UNROLLED`: a
    batched ``dot_general`` of tiny matrices inside a ``lax.scan`` step costs ~100 us on CPU, the
    outer products are elementwise work that XLA fuses. Written entry by entry instead, the same
    products cost 10x the operations to trace and compile (a 4 x 4 product: ~250 against ~25),
    for no faster kernel; a broadcast product reduced over K ran 1.8x slower."""
    m, k, n = a.shape[-2], a.shape[-1], b.shape[-1]
    if max(m, k, n) > MAX_UNROLLED:
        return jnp.matmul(a, b)
    out = a[..., :, 0, None] * b[..., None, 0, :]
    for q in range(1, k):
        out = out + a[..., :, q, None] * b[..., None, q, :]
    return out


def matvec(a: jax.Array, v: jax.Array) -> jax.Array:
    """``a @ v`` for ``a`` [..., M, K] and ``v`` [..., K] (unrolled as :func:`matmul`)."""
    return matmul(a, v[..., None])[..., 0]


def lower_inverse(factor: jax.Array) -> jax.Array:
    """[..., D, D] inverse of lower-triangular ``factor`` (itself lower triangular)."""
    eye = jnp.eye(factor.shape[-1], dtype=factor.dtype)
    return lower_solve(factor, jnp.broadcast_to(eye, factor.shape))


def cholesky_inverse(factor: jax.Array) -> jax.Array:
    """[..., D, D] ``(L L^T)^-1`` from its lower Cholesky factor ``factor`` = L (any D: the library
    solve), exactly symmetric. The solve's rounding leaves the two triangles apart by an ulp or so,
    which in float32 put a fitted precision matrix outside numpyro's ``positive_definite`` support
    (its ``isclose`` symmetry check), and a log density at it came out -inf; the average of the
    inverse and its transpose is symmetric to the last bit."""
    eye = jnp.broadcast_to(jnp.eye(factor.shape[-1], dtype=factor.dtype), factor.shape)
    inv = cho_solve((factor, True), eye)
    return 0.5 * (inv + jnp.swapaxes(inv, -1, -2))


def vector_lower_solve(factor: jax.Array, b: jax.Array) -> jax.Array:
    """``factor^-1 b`` for ``b`` [..., D] (one right-hand side per batch element)."""
    return lower_solve(factor, b[..., None])[..., 0]


def vector_lower_transpose_solve(factor: jax.Array, b: jax.Array) -> jax.Array:
    """``factor^-T b`` for ``b`` [..., D]."""
    return lower_transpose_solve(factor, b[..., None])[..., 0]




def chol2(a: jax.Array) -> jax.Array:
    """[..., 2, 2] lower Cholesky factor of symmetric positive-definite ``a`` [..., 2, 2], closed form
    (XLA's batched LAPACK calls cost far more than these few flops for tiny matrices on CPU)."""
    l11 = jnp.sqrt(a[..., 0, 0])
    l21 = a[..., 1, 0] / l11
    l22 = jnp.sqrt(jnp.maximum(a[..., 1, 1] - l21**2, 0.0))
    zero = jnp.zeros_like(l11)
    return jnp.stack([jnp.stack([l11, zero], -1), jnp.stack([l21, l22], -1)], -2)


def inv2(a: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(inverse [..., 2, 2], determinant [...]) of ``a`` [..., 2, 2], closed form."""
    det = a[..., 0, 0] * a[..., 1, 1] - a[..., 0, 1] * a[..., 1, 0]
    adj = jnp.stack([jnp.stack([a[..., 1, 1], -a[..., 0, 1]], -1), jnp.stack([-a[..., 1, 0], a[..., 0, 0]], -1)], -2)
    return adj / det[..., None, None], det


__all__ = [
    "MAX_UNROLLED",
    "chol2",
    "cholesky",
    "cholesky_inverse",
    "inv2",
    "lower_inverse",
    "lower_solve",
    "lower_transpose_solve",
    "matmul",
    "matvec",
    "vector_lower_solve",
    "vector_lower_transpose_solve",
]
