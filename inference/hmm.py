"""Hidden Markov chains in log space: the forward algorithm, forward-backward and forward-filter
backward-sample, as pure functions of one sequence (``jax.vmap`` them over sequences).

Conventions (one sequence of T steps, K states):

- ``log_init`` [K]: log p(z_0), normalised or not (the forward algorithm returns the log of the
  total mass either way).
- ``log_trans`` [T-1, K, K] or [K, K]: ``log_trans[t, i, j]`` = log p(z_{t+1} = j | z_t = i), one
  matrix per transition (time-varying, as in recurrent SLDS) or one shared matrix; or, for
  :func:`forward_filter`, :func:`forward_backward` and :func:`expected_potential`, a :class:`FactoredTransitions`
  ``shared[i, j] + col[t, j] + row[t, i]`` (the recurrent SLDS's form), which they use without
  forming the [T-1, K, K] array: one shared K x K exponential, and per step K exponentials and a
  K x K matrix product instead of K^2 exponentials.
- ``log_lik`` [T, K]: log p(obs_t | z_t = k), any per-step log potential.
- ``mask`` [T] bool (default all valid): padded steps of a ragged batch. A masked step contributes
  nothing: its likelihood and the transition into it are skipped, so a padded sequence gives the
  same log normaliser as the unpadded one. Masking is meant for trailing padding; interior masked
  steps are also skipped (the chain jumps over them with a single transition, not two).

Everything is ``lax.scan`` over time with ``logsumexp`` reductions; no probabilities are formed
before normalisation, so long sequences and peaked potentials do not underflow.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.scipy.special import logsumexp


class HMMPosterior(NamedTuple):
    """Posterior of one chain.

    Attributes:
        log_normalizer: scalar, log of the total mass sum_z exp(potentials) (the marginal
            log-likelihood when the potentials are normalised log probabilities).
        marginals: [T, K] p(z_t = k | all), zero rows at masked steps.
        pairwise: [T-1, K, K] p(z_t = i, z_{t+1} = j | all), zero where step t+1 is masked.
        log_filtered: [T, K] log p(z_t | obs_0..t) (normalised), carried unchanged over masked steps.
    """

    log_normalizer: jax.Array
    marginals: jax.Array
    pairwise: jax.Array
    log_filtered: jax.Array


class FactoredTransitions(NamedTuple):
    """Per-step log transition matrices ``shared[i, j] + col[t, j] + row[t, i]``.

    Attributes:
        shared: [K, K] the part shared by every step (e.g. the rSLDS's log_P).
        col: [T-1, K] a term of the next state j (e.g. R x_t + r).
        row: [T-1, K] a term of the current state i (e.g. minus the row's log normaliser).
    """

    shared: jax.Array
    col: jax.Array
    row: jax.Array

    def dense(self) -> jax.Array:
        """[T-1, K, K] the matrices themselves."""
        return self.shared + self.col[:, None, :] + self.row[:, :, None]


def _trans_at(log_trans: jax.Array, num_steps: int) -> jax.Array:
    """[T-1, K, K] from a shared [K, K] or a per-step [T-1, K, K] matrix."""
    if log_trans.ndim == 2:
        return jnp.broadcast_to(log_trans, (max(num_steps - 1, 0), *log_trans.shape))
    if log_trans.shape[0] != num_steps - 1:
        raise ValueError(f"log_trans has {log_trans.shape[0]} matrices for {num_steps} steps (need T-1)")
    return log_trans


def _mask_of(mask: jax.Array | None, num_steps: int) -> jax.Array:
    return jnp.ones(num_steps, bool) if mask is None else jnp.asarray(mask, bool)


def _log_matvec(v: jax.Array, exp_m: jax.Array, shift: jax.Array) -> jax.Array:
    """log(exp(v) @ M) for ``exp_m`` = exp(log M - shift[None, :]) (column shifts ``shift`` [K]): one
    K-vector of exponentials and a product, not K^2 exponentials. Exact up to rounding unless a
    whole column of log M sits ~700 nats (float64; ~87 in float32) below its maximum where v has
    its mass."""
    m = jnp.max(v)
    return m + jnp.log(jnp.exp(v - m) @ exp_m) + shift


def _messages(log_trans: jax.Array | FactoredTransitions, num_steps: int):
    """(per-step data to scan over, forward, backward) for either form of ``log_trans``: ``forward(a,
    data_t)`` = log sum_i exp(a_i + log_trans[t, i, :]) and ``backward(v, data_t)`` = log sum_j
    exp(log_trans[t, :, j] + v_j), [K] each."""
    if isinstance(log_trans, FactoredTransitions):
        shared = log_trans.shared
        col_max, row_max = jnp.max(shared, axis=0), jnp.max(shared, axis=1)
        e_col = jnp.exp(shared - col_max[None, :])  # forward: columns shifted
        e_row_t = jnp.exp(shared - row_max[:, None]).T  # backward: rows shifted, transposed for the product

        def forward(a, data_t):
            col_t, row_t = data_t
            return _log_matvec(a + row_t, e_col, col_max) + col_t

        def backward(v, data_t):
            col_t, row_t = data_t
            return _log_matvec(col_t + v, e_row_t, row_max) + row_t

        return (log_trans.col, log_trans.row), forward, backward

    def dense_forward(a, trans_t):
        return logsumexp(a[:, None] + trans_t, axis=0)

    def dense_backward(v, trans_t):
        return logsumexp(trans_t + v[None, :], axis=1)

    return _trans_at(log_trans, num_steps), dense_forward, dense_backward


def forward_filter(
    log_init: jax.Array, log_trans: jax.Array | FactoredTransitions, log_lik: jax.Array, mask: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """The forward algorithm.

    Returns:
        (log_normalizer scalar, log_filtered [T, K]) as in :class:`HMMPosterior`.
    """
    num_steps = log_lik.shape[0]
    data, forward, _ = _messages(log_trans, num_steps)
    valid = _mask_of(mask, num_steps)
    first = log_init + jnp.where(valid[0], log_lik[0], 0.0)
    c0 = logsumexp(first)
    # a masked first step (an empty sequence) keeps the prior and contributes nothing
    c0 = jnp.where(valid[0], c0, 0.0)
    alpha0 = first - logsumexp(first)

    def step(carry, inputs):
        alpha, total = carry
        data_t, lik_t, valid_t = inputs
        new = forward(alpha, data_t) + lik_t
        c = logsumexp(new)
        alpha = jnp.where(valid_t, new - c, alpha)
        return (alpha, total + jnp.where(valid_t, c, 0.0)), alpha

    (_, total), alphas = jax.lax.scan(step, (alpha0, c0), (data, log_lik[1:], valid[1:]))
    return total, jnp.concatenate([alpha0[None], alphas], axis=0)


def _pairwise(
    log_alpha: jax.Array, log_trans: jax.Array | FactoredTransitions, right: jax.Array, valid: jax.Array
) -> jax.Array:
    """[T-1, K, K] p(z_t = i, z_{t+1} = j | all) ∝ alpha_t[i] trans_t[i, j] right_t[j] (log alpha and
    log right = lik + beta of step t + 1), zero where step t + 1 is masked. Factored: a product of two
    shifted K-vectors and exp(shared), K^2 products and 2K exponentials per step."""
    if isinstance(log_trans, FactoredTransitions):
        left = log_alpha[:-1] + log_trans.row
        right = right + log_trans.col
        left = jnp.exp(left - jnp.max(left, axis=1, keepdims=True))
        right = jnp.exp(right - jnp.max(right, axis=1, keepdims=True))
        pair = left[:, :, None] * jnp.exp(log_trans.shared - jnp.max(log_trans.shared))[None] * right[:, None, :]
        return pair / jnp.sum(pair, axis=(1, 2), keepdims=True) * valid[1:, None, None]
    log_pair = log_alpha[:-1, :, None] + _trans_at(log_trans, log_alpha.shape[0]) + right[:, None, :]
    log_pair = log_pair - logsumexp(log_pair, axis=(1, 2), keepdims=True)
    return jnp.exp(log_pair) * valid[1:, None, None]


def forward_backward(
    log_init: jax.Array, log_trans: jax.Array | FactoredTransitions, log_lik: jax.Array, mask: jax.Array | None = None
) -> HMMPosterior:
    """Smoothed marginals and pairwise marginals of one chain (see the module conventions)."""
    num_steps = log_lik.shape[0]
    data, _, backward = _messages(log_trans, num_steps)
    valid = _mask_of(mask, num_steps)
    log_norm, log_alpha = forward_filter(log_init, log_trans, log_lik, valid)
    lik = jnp.where(valid[:, None], log_lik, 0.0)

    def back(beta_next, inputs):
        data_t, lik_next, valid_next = inputs
        new = backward(lik_next + beta_next, data_t)
        beta = jnp.where(valid_next, new - logsumexp(new), beta_next)
        return beta, beta

    beta_last = jnp.zeros_like(log_lik[-1])
    _, betas = jax.lax.scan(back, beta_last, (data, lik[1:], valid[1:]), reverse=True)
    log_beta = jnp.concatenate([betas, beta_last[None]], axis=0)
    log_marg = log_alpha + log_beta
    marginals = jnp.exp(log_marg - logsumexp(log_marg, axis=1, keepdims=True)) * valid[:, None]
    pairwise = _pairwise(log_alpha, log_trans, lik[1:] + log_beta[1:], valid)
    return HMMPosterior(log_norm, marginals, pairwise, log_alpha)


def sample_posterior(
    rng_key: jax.Array, log_init: jax.Array, log_trans: jax.Array, log_lik: jax.Array, mask: jax.Array | None = None
) -> jax.Array:
    """One draw of z [T] (int) from the posterior by forward filtering, backward sampling. Masked
    trailing steps repeat the last valid state."""
    num_steps = log_lik.shape[0]
    trans = _trans_at(log_trans, num_steps)
    valid = _mask_of(mask, num_steps)
    _, log_alpha = forward_filter(log_init, trans, log_lik, valid)
    keys = jax.random.split(rng_key, num_steps)
    z_last = jax.random.categorical(keys[-1], log_alpha[-1])

    def back(z_next, inputs):
        key, alpha_t, trans_t, valid_next = inputs
        z = jax.random.categorical(key, alpha_t + trans_t[:, z_next])
        z = jnp.where(valid_next, z, z_next)
        return z, z

    _, zs = jax.lax.scan(back, z_last, (keys[:-1], log_alpha[:-1], trans, valid[1:]), reverse=True)
    return jnp.concatenate([zs, z_last[None]])


def expected_potential(
    marginals: jax.Array,
    pairwise: jax.Array,
    log_init: jax.Array,
    log_trans: jax.Array | FactoredTransitions,
    log_lik: jax.Array,
) -> jax.Array:
    """E_q[potential(z)] of a chain distribution q given by its ``marginals`` [T, K] and ``pairwise``
    [T-1, K, K] (zero at masked steps, as :func:`forward_backward` returns them): the expected log
    initial, transition and likelihood terms. With q the posterior of the same potentials, the
    entropy is ``log_normalizer - expected_potential``."""
    # where(q > 0) so that -inf potentials of impossible states give 0 * -inf = 0, not NaN
    init = jnp.sum(jnp.where(marginals[0] > 0, marginals[0] * log_init, 0.0))
    lik = jnp.sum(jnp.where(marginals > 0, marginals * log_lik, 0.0))
    if isinstance(log_trans, FactoredTransitions):
        # the pairwise mass only through its sums: over steps for the shared part, over one state for the others
        shared = jnp.sum(pairwise, axis=0)
        pair = jnp.sum(jnp.where(shared > 0, shared * log_trans.shared, 0.0))
        pair += jnp.sum(jnp.sum(pairwise, axis=1) * log_trans.col) + jnp.sum(jnp.sum(pairwise, axis=2) * log_trans.row)
        return init + lik + pair
    trans = _trans_at(log_trans, log_lik.shape[0])
    pair = jnp.sum(jnp.where(pairwise > 0, pairwise * trans, 0.0))
    return init + lik + pair
