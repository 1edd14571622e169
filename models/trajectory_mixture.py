"""The predictive format every trajectory model produces: per future step, a Gaussian mixture
over the agent's position. Evaluation (ADE, NCE, NLL, coverage) consumes only this."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpyro.distributions as dist

from navsds.numerics.small_linalg import inv2


class TrajectoryMixture(NamedTuple):
    """Per-step Gaussian mixtures over 2-D positions, for a batch of agents.

    Attributes:
        weights: [..., H, K] mixing weights per step (sum to 1 over K).
        means: [..., H, K, 2] metres.
        covariances: [..., H, K, 2, 2] square metres.
    """

    weights: jax.Array
    means: jax.Array
    covariances: jax.Array


def mixture_log_prob(mixture: TrajectoryMixture, positions: jax.Array) -> jax.Array:
    """[..., H] log density of the true positions [..., H, 2] under each step's mixture."""
    comp = dist.MultivariateNormal(mixture.means, covariance_matrix=mixture.covariances)
    log_comp = comp.log_prob(positions[..., None, :])  # [..., H, K]
    return jax.nn.logsumexp(log_comp + jnp.log(mixture.weights), axis=-1)


def mixture_mode(mixture: TrajectoryMixture, iterations: int = 30) -> jax.Array:
    """[..., H, 2] the mode of each step's mixture: its highest-density point (metres).

    Mean-shift from every component's mean (the fixed point ``x = (sum_k r_k P_k)^-1 sum_k r_k P_k mu_k``
    with ``r_k`` the responsibilities at x and ``P_k`` the precisions, whose fixed points are the
    stationary points of the density), ``iterations`` steps, then the highest density among the end
    points and the starting means, so the answer is never less likely than the best component mean.
    A single Gaussian's mode is its mean. Closed-form 2 x 2 inverses: batches of tiny matrices."""
    w, mu, cov = mixture.weights, mixture.means, mixture.covariances
    prec, det = inv2(cov)  # [..., H, K, 2, 2], [..., H, K]
    log_w = jnp.where(w > 0, jnp.log(jnp.where(w > 0, w, 1.0)) - 0.5 * jnp.log(det), -jnp.inf)
    prec_mu = jnp.einsum("...kde,...ke->...kd", prec, mu)

    def log_terms(x: jax.Array) -> jax.Array:  # x [..., H, S, 2] -> [..., H, S, K] (up to a constant)
        d = x[..., :, None, :] - mu[..., None, :, :]
        quad = jnp.einsum("...skd,...kde,...ske->...sk", d, prec, d)
        return log_w[..., None, :] - 0.5 * quad

    def shift(_: int, x: jax.Array) -> jax.Array:
        r = jax.nn.softmax(log_terms(x), axis=-1)  # [..., H, S, K]
        a_inv, _ = inv2(jnp.einsum("...sk,...kde->...sde", r, prec))
        return jnp.einsum("...sde,...se->...sd", a_inv, jnp.einsum("...sk,...kd->...sd", r, prec_mu))

    ends = jax.lax.fori_loop(0, iterations, shift, mu)
    candidates = jnp.concatenate([ends, mu], axis=-2)  # [..., H, 2K, 2]
    density = jax.nn.logsumexp(log_terms(candidates), axis=-1)  # [..., H, 2K]
    best = jnp.argmax(density, axis=-1)
    return jnp.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
