"""Linear-Gaussian chains: Kalman filter and RTS smoother, and the block-tridiagonal linear algebra of
a Gaussian Markov chain in information form (Cholesky, solve, log-determinant, sampling, marginal
covariances) that the Laplace step of an SLDS uses. Pure functions of one sequence; ``jax.vmap``
them over sequences.

A Gaussian chain x_0..x_{T-1} in R^D with a Markov precision matrix J (T D x T D) is stored as its
block tridiagonal: ``diag`` [T, D, D] (J_{t,t}) and ``lower`` [T-1, D, D] (J_{t+1,t}). Its Cholesky
factor L (J = L L^T, L lower block-bidiagonal) is computed by one forward scan, the same recursion as
an information-form Kalman filter, so every operation is O(T D^3) instead of the dense O(T^3 D^3).
:class:`GaussianChain` is the numpyro distribution of a batch of such chains.
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpyro.distributions as dist
from jax.scipy.linalg import cho_solve

from navsds.numerics import flat_random
from navsds.numerics.constants import LOG_2PI
from navsds.numerics.small_linalg import (
    cholesky,
    lower_inverse,
    lower_solve,
    matmul,
    matvec,
    vector_lower_solve,
    vector_lower_transpose_solve,
)


class BlockCholesky(NamedTuple):
    """Lower block-bidiagonal Cholesky factor L of a block-tridiagonal precision, J = L L^T.

    Attributes:
        diag: [T, D, D] lower-triangular diagonal blocks L_t.
        lower: [T-1, D, D] sub-diagonal blocks L_{t+1,t}.
    """

    diag: jax.Array
    lower: jax.Array


def block_cholesky(diag: jax.Array, lower: jax.Array) -> BlockCholesky:
    """Cholesky factor of the symmetric positive-definite block-tridiagonal J given by ``diag``
    [T, D, D] and ``lower`` [T-1, D, D] (J_{t+1,t}). NaN blocks if J is not positive definite."""
    l0 = cholesky(diag[0])

    def step(l_prev, inputs):
        d_t, j_t = inputs  # J_{t,t}, J_{t,t-1}
        # L_{t,t-1} = J_{t,t-1} L_{t-1}^{-T}
        off = lower_solve(l_prev, j_t.T).T
        l_t = cholesky(d_t - matmul(off, off.T))
        return l_t, (l_t, off)

    _, (ls, offs) = jax.lax.scan(step, l0, (diag[1:], lower))
    return BlockCholesky(jnp.concatenate([l0[None], ls], axis=0), offs)


def block_logdet(chol: BlockCholesky) -> jax.Array:
    """log det J from its factor."""
    return 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol.diag, axis1=-2, axis2=-1)))


def _forward_sub(chol: BlockCholesky, rhs: jax.Array) -> jax.Array:
    """L^{-1} rhs for rhs [T, D]."""
    w0 = vector_lower_solve(chol.diag[0], rhs[0])

    def step(w_prev, inputs):
        l_t, off, r_t = inputs
        w = vector_lower_solve(l_t, r_t - matvec(off, w_prev))
        return w, w

    _, ws = jax.lax.scan(step, w0, (chol.diag[1:], chol.lower, rhs[1:]))
    return jnp.concatenate([w0[None], ws], axis=0)


def _backward_sub(chol: BlockCholesky, rhs: jax.Array) -> jax.Array:
    """L^{-T} rhs for rhs [T, D]."""
    x_last = vector_lower_transpose_solve(chol.diag[-1], rhs[-1])

    def step(x_next, inputs):
        l_t, off, r_t = inputs  # L_t, L_{t+1,t}, rhs_t
        x = vector_lower_transpose_solve(l_t, r_t - matvec(off.T, x_next))
        return x, x

    _, xs = jax.lax.scan(step, x_last, (chol.diag[:-1], chol.lower, rhs[:-1]), reverse=True)
    return jnp.concatenate([xs, x_last[None]], axis=0)


def block_solve(chol: BlockCholesky, rhs: jax.Array) -> jax.Array:
    """J^{-1} rhs for rhs [T, D] (the Newton step of the Laplace approximation)."""
    return _backward_sub(chol, _forward_sub(chol, rhs))


def block_sample(rng_key: jax.Array, chol: BlockCholesky, mean: jax.Array, num_samples: int | None = None) -> jax.Array:
    """Draws from N(mean, J^{-1}): ``mean`` [T, D] -> [T, D] (or [S, T, D] with ``num_samples``)."""
    if num_samples is None:
        return mean + _backward_sub(chol, flat_random.normal(rng_key, mean.shape, mean.dtype))
    eps = flat_random.normal(rng_key, (num_samples, *mean.shape), mean.dtype)
    return mean + jax.vmap(lambda e: _backward_sub(chol, e))(eps)


def batch_sample(rng_key: jax.Array, chol: BlockCholesky, mean: jax.Array, num_samples: int) -> jax.Array:
    """[B, S, T, D] draws from B independent chains N(mean_b, J_b^{-1}): ``mean`` [B, T, D], ``chol``
    with a leading [B]. One noise draw for the whole batch (not one vmapped over per-sequence keys),
    for the compile time :mod:`navsds.numerics.flat_random` explains."""
    eps = flat_random.normal(rng_key, (mean.shape[0], num_samples, *mean.shape[1:]), mean.dtype)
    return mean[:, None] + jax.vmap(lambda c, e: jax.vmap(lambda ee: _backward_sub(c, ee))(e))(chol, eps)


def block_covariances(chol: BlockCholesky) -> tuple[jax.Array, jax.Array]:
    """The blocks of J^{-1} on and below the diagonal, without forming J^{-1}.

    Returns:
        (cov [T, D, D] with Cov(x_t), cross [T-1, D, D] with Cov(x_{t+1}, x_t)).

    From L^T Sigma = L^{-1} (upper times full equals lower triangular), row by row from the end:
    Sigma_{t+1,t} = -Sigma_{t+1,t+1} G_t and Sigma_{t,t} = P_t - G_t^T Sigma_{t+1,t}, with
    G_t = L_{t+1,t} L_t^{-1} and P_t = (L_t L_t^T)^{-1}. G and P do not depend on the recursion, so they
    are formed for every step at once, outside the scan, which is left two D x D products per step
    (fewer than with the inverse of L_t inside it: bench/README.md). P_t + G_t^T Sigma_{t+1} G_t is a sum of
    positive semi-definite terms, as the covariance must be.
    """
    l_inv = lower_inverse(chol.diag)
    p = matmul(jnp.swapaxes(l_inv, -1, -2), l_inv)  # [T, D, D]
    g = matmul(chol.lower, l_inv[:-1])  # [T-1, D, D]

    def step(cov_next, inputs):
        p_t, g_t = inputs
        cross = -matmul(cov_next, g_t)  # Cov(x_{t+1}, x_t)
        cov = p_t - matmul(g_t.T, cross)
        cov = 0.5 * (cov + cov.T)
        return cov, (cov, cross)

    _, (covs, crosses) = jax.lax.scan(step, p[-1], (p[:-1], g), reverse=True)
    return jnp.concatenate([covs, p[-1][None]], axis=0), crosses


# --- Kalman filter and RTS smoother ---------------------------------------------------------------


class LinearGaussianChain(NamedTuple):
    """A time-invariant linear-Gaussian state-space model.

    x_0 ~ N(init_mean, init_cov); x_t = A x_{t-1} + b + N(0, Q); y_t = C x_t + d + N(0, R).

    Attributes:
        init_mean: [D]. init_cov: [D, D]. A: [D, D]. b: [D]. Q: [D, D].
        C: [N, D]. d: [N]. R: [N, N] observation noise covariance.
    """

    init_mean: jax.Array
    init_cov: jax.Array
    A: jax.Array
    b: jax.Array
    Q: jax.Array
    C: jax.Array
    d: jax.Array
    R: jax.Array


class SmootherResult(NamedTuple):
    """Kalman smoother output for one sequence.

    Attributes:
        log_likelihood: scalar log p(y) (nats) over the valid steps.
        filtered_mean: [T, D]. filtered_cov: [T, D, D].
        mean: [T, D] smoothed means. cov: [T, D, D] smoothed covariances.
        cross: [T-1, D, D] smoothed Cov(x_{t+1}, x_t).
    """

    log_likelihood: jax.Array
    filtered_mean: jax.Array
    filtered_cov: jax.Array
    mean: jax.Array
    cov: jax.Array
    cross: jax.Array


def kalman_smoother(chain: LinearGaussianChain, y: jax.Array, mask: jax.Array | None = None) -> SmootherResult:
    """Kalman filter and Rauch-Tung-Striebel smoother for ``y`` [T, N]; masked steps (``mask`` [T]
    bool False) are predicted but not updated, so they act as missing observations."""
    num_steps = y.shape[0]
    valid = jnp.ones(num_steps, bool) if mask is None else jnp.asarray(mask, bool)

    def update(mean, cov, y_t, valid_t):
        s = chain.C @ cov @ chain.C.T + chain.R
        s_chol = jnp.linalg.cholesky(s)
        resid = y_t - chain.C @ mean - chain.d
        gain = cho_solve((s_chol, True), chain.C @ cov).T
        ll = -0.5 * (
            resid @ cho_solve((s_chol, True), resid)
            + 2.0 * jnp.sum(jnp.log(jnp.diag(s_chol)))
            + y_t.shape[0] * LOG_2PI
        )
        new_mean = mean + gain @ resid
        new_cov = cov - gain @ s @ gain.T
        new_cov = 0.5 * (new_cov + new_cov.T)
        return (
            jnp.where(valid_t, new_mean, mean),
            jnp.where(valid_t, new_cov, cov),
            jnp.where(valid_t, ll, 0.0),
        )

    def step(carry, inputs):
        mean, cov, total = carry
        y_t, valid_t = inputs
        pred_mean = chain.A @ mean + chain.b
        pred_cov = chain.A @ cov @ chain.A.T + chain.Q
        mean, cov, ll = update(pred_mean, pred_cov, y_t, valid_t)
        return (mean, cov, total + ll), (mean, cov, pred_mean, pred_cov)

    m0, c0, ll0 = update(chain.init_mean, chain.init_cov, y[0], valid[0])
    (_, _, total), (fm, fc, pm, pc) = jax.lax.scan(step, (m0, c0, ll0), (y[1:], valid[1:]))
    f_mean = jnp.concatenate([m0[None], fm], axis=0)
    f_cov = jnp.concatenate([c0[None], fc], axis=0)

    def back(carry, inputs):
        s_mean, s_cov = carry  # smoothed at t+1
        fm_t, fc_t, pm_next, pc_next = inputs
        gain = jnp.linalg.solve(pc_next, chain.A @ fc_t).T  # fc_t A^T pc_next^-1
        mean = fm_t + gain @ (s_mean - pm_next)
        cov = fc_t + gain @ (s_cov - pc_next) @ gain.T
        cov = 0.5 * (cov + cov.T)
        cross = s_cov @ gain.T  # Cov(x_{t+1}, x_t)
        return (mean, cov), (mean, cov, cross)

    _, (sm, sc, cross) = jax.lax.scan(
        back, (f_mean[-1], f_cov[-1]), (f_mean[:-1], f_cov[:-1], pm, pc), reverse=True
    )
    mean = jnp.concatenate([sm, f_mean[-1:]], axis=0)
    cov = jnp.concatenate([sc, f_cov[-1:]], axis=0)
    return SmootherResult(total, f_mean, f_cov, mean, cov, cross)


class GaussianChain(dist.Distribution):
    """Gaussian Markov chains with block-tridiagonal precision J = L L^T, one per sequence: mean
    [B, T, D] and factor ``chol`` (:class:`BlockCholesky` with a leading [B]). Values are [B, T, D], or
    [T, B, D] with ``time_first`` (the layout of a scanned numpyro site). One event: the whole batch."""

    arg_constraints: ClassVar[dict] = {}
    support = dist.constraints.real

    def __init__(self, mean: jax.Array, chol: BlockCholesky, time_first: bool = False):
        # stored as ``loc``: numpyro's Distribution.mean is a read-only property
        self.loc, self.chol, self.time_first = mean, chol, time_first
        shape = (mean.shape[1], mean.shape[0], mean.shape[2]) if time_first else mean.shape
        super().__init__(batch_shape=(), event_shape=shape)

    @property
    def mean(self) -> jax.Array:
        """The mean path in the value layout ([B, T, D], or [T, B, D] with ``time_first``)."""
        return jnp.swapaxes(self.loc, 0, 1) if self.time_first else self.loc

    def sample(self, key, sample_shape=()):
        """Draws ``[*sample_shape, *event_shape]`` (every sequence's whole path), by block-tridiagonal
        back-substitution (:func:`batch_sample`)."""
        n = int(jnp.prod(jnp.array(sample_shape))) if sample_shape else 1
        draws = batch_sample(key, self.chol, self.loc, n)  # [B, n, T, D]
        draws = jnp.moveaxis(draws, 1, 0)
        if self.time_first:
            draws = jnp.swapaxes(draws, 1, 2)
        return draws.reshape(*sample_shape, *self.event_shape)

    def log_prob(self, value):
        """log N(value | mean, J^-1) summed over the batch: one event, so a scalar per sample."""
        v = jnp.swapaxes(value, -3, -2) if self.time_first else value
        resid = v - self.loc
        # ||L^T (x - m)||^2 block by block: L_t^T r_t + L_{t+1,t}^T r_{t+1}
        lt_r = jnp.einsum("...btji,...btj->...bti", self.chol.diag, resid)
        lt_r = lt_r.at[..., :-1, :].add(jnp.einsum("...btji,...btj->...bti", self.chol.lower, resid[..., 1:, :]))
        logdet = jax.vmap(block_logdet)(self.chol)
        n = self.loc.size
        return -0.5 * jnp.sum(lt_r**2, axis=(-3, -2, -1)) + 0.5 * jnp.sum(logdet) - 0.5 * n * LOG_2PI
