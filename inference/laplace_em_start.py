"""Where Laplace-EM starts: a k-means segmentation of the start states into segments of similar
affine dynamics, the parameters the initialisation's ARHMM starts from, and a proper q(x) around the
start states. The guide (:mod:`navsds.inference.guides.laplace_em`) runs the ARHMM from there."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from navsds.inference.kmeans import kmeans
from navsds.inference.lds import BlockCholesky
from navsds.models.slds_params import SLDSParams, spd_inverse


def segmentation(
    key: jax.Array, x0: jax.Array, valid: jax.Array, num_states: int, kmeans_iters: int
) -> tuple[jax.Array, jax.Array]:
    """(one-hot q(z_t) [B, T, K], q(z_t, z_{t+1}) [B, T-1, K, K]) from k-means of the features
    (x_t, x_t - x_{t-1}) of the start states ``x0`` [B, T, D], each feature scaled to unit RMS over
    the valid steps (``valid`` [B, T]; zero rows at padded steps)."""
    k, d = num_states, x0.shape[-1]
    w = valid.astype(x0.dtype)
    vel = jnp.concatenate([jnp.zeros_like(x0[:, :1]), x0[:, 1:] - x0[:, :-1]], axis=1)
    feats = jnp.concatenate([x0, vel], axis=-1).reshape(-1, 2 * d)
    fmask = valid.reshape(-1)
    scale = jnp.sqrt(jnp.sum(fmask[:, None] * feats**2, 0) / jnp.sum(fmask)) + 1e-12
    _, labels = kmeans(key, feats / scale, k, fmask, kmeans_iters)
    marg = jax.nn.one_hot(labels.reshape(valid.shape), k, dtype=x0.dtype) * w[..., None]
    return marg, marg[:, :-1, :, None] * marg[:, 1:, None, :]


def start_params(
    num_states: int, latent_dim: int, input_dim: int, emissions: tuple[jax.Array, jax.Array, jax.Array]
) -> SLDSParams:
    """The parameters the initialisation's ARHMM starts from: uniform pi0, no recurrence (and zero
    input weights when ``input_dim`` > 0), identity dynamics and covariances, and the start's
    emissions (C [N, D], d [N], noise variances [N]). Its first M-step replaces all but the emissions."""
    k, d = num_states, latent_dim
    C, dd, obs_var = emissions
    return SLDSParams(
        log_init=jnp.full(k, -jnp.log(k)),
        trans_logits=jnp.zeros((k, k)),
        R=jnp.zeros((k, d)),
        r=jnp.zeros(k),
        init_mean=jnp.zeros((k, d)),
        init_cov=jnp.broadcast_to(jnp.eye(d), (k, d, d)),
        A=jnp.broadcast_to(jnp.eye(d), (k, d, d)),
        b=jnp.zeros((k, d)),
        Q=jnp.broadcast_to(jnp.eye(d), (k, d, d)),
        C=C,
        d=dd,
        obs_var=obs_var,
        W=jnp.zeros((k, input_dim)) if input_dim else None,
    )


def emission_belief(
    params: SLDSParams, x0: jax.Array, valid: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, BlockCholesky]:
    """(mean, cov, cross, logdet, chol) of a proper Gaussian q(x) centred on the start states ``x0``
    [B, T, D]: independent steps with the emissions' precision C^T S^-1 C (a ghost N(0, I) at padded
    steps). The first sweep's Laplace step replaces it; it keeps a start a belief whose ELBO is a
    finite bound."""
    d = x0.shape[-1]
    prec = params.C.T @ (params.C / params.obs_var[:, None])
    w = valid[..., None, None]
    eye = jnp.eye(d, dtype=x0.dtype)
    chol_diag = jnp.where(w, jnp.linalg.cholesky(prec), eye)
    cov = jnp.where(w, spd_inverse(prec), eye)
    cross = jnp.zeros((*x0.shape[:2], d, d), x0.dtype)[:, 1:]
    logdet = jnp.sum(valid, axis=1) * jnp.linalg.slogdet(prec)[1]
    return x0, cov, cross, logdet, BlockCholesky(chol_diag, cross)


__all__ = ["emission_belief", "segmentation", "start_params"]
