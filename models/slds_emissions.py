"""The emissions of an SLDS as parts, ``y_t = C x_t + d + N(0, diag(s))``: general (C learned),
identity (C = I) and orthogonal (C^T C = I). Each part owns its sample sites and priors, its log
densities, the start it gives the initialisation (PCA states or the data itself), its statistics
from q(x) and its M-step. ``emissions=None`` in the model is the observed state (no part at all).

The M-steps (conjugate regression; the majorised Procrustes problem) are in :doc:`/models/slds`.
"""

from __future__ import annotations

import warnings
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from jax.scipy.linalg import cho_solve

from navsds.models.slds_params import SLDSParams, outer
from navsds.numerics.constants import LOG_2PI


class RegressionStats(NamedTuple):
    """What a regression M-step (general, identity) reads from q(x) (N outputs, P regressors).

    Attributes:
        total: the number of valid steps.
        s_yy: [N] the weighted sum of squares of the regressed outputs.
        s_pp: [P, P] the regressors' second moments.
        s_yp: [N, P] the outputs' cross moments with the regressors.
    """

    total: jax.Array
    s_yy: jax.Array
    s_pp: jax.Array
    s_yp: jax.Array


class OrthogonalStats(NamedTuple):
    """What the orthogonal M-step reads from q(x) (sums over valid steps; N outputs, D dims).

    Attributes:
        total: the number of valid steps. s_xx: [D, D] E[x x^T]. s_x: [D] E[x]. s_y: [N] y.
        s_yx: [N, D] y E[x]^T. s_yy: [N] y^2.
    """

    total: jax.Array
    s_xx: jax.Array
    s_x: jax.Array
    s_y: jax.Array
    s_yx: jax.Array
    s_yy: jax.Array


def polar_factor(m: jax.Array) -> jax.Array:
    """[..., N, D] the orthonormal polar factor ``U V^T`` of ``m`` [..., N, D] (SVD ``m = U S V^T``, N >= D):
    the orthonormal matrix closest to ``m`` in Frobenius norm."""
    u, _, vt = jnp.linalg.svd(m, full_matrices=False)
    return u @ vt


def emission_log_lik(params: SLDSParams, x: jax.Array, y: jax.Array) -> jax.Array:
    """[T] log N(y_t | C x_t + d, diag(obs_var)) for x [T, D], y [T, N]."""
    resid = y - x @ params.C.T - params.d
    return -0.5 * jnp.sum(LOG_2PI + jnp.log(params.obs_var) + resid**2 / params.obs_var, axis=-1)


def expected_emission_log_lik(params: SLDSParams, mean: jax.Array, cov: jax.Array, y: jax.Array) -> jax.Array:
    """[T] E_q[log N(y_t | C x_t + d, diag(obs_var))] for one sequence with q(x) moments ``mean``
    [T, D], ``cov`` [T, D, D]."""
    resid = y - mean @ params.C.T - params.d
    ccov = jnp.einsum("ni,tij,nj->tn", params.C, cov, params.C)
    return -0.5 * jnp.sum(LOG_2PI + jnp.log(params.obs_var) + (resid**2 + ccov) / params.obs_var, axis=-1)


def noise_from_residual_lag(
    params: SLDSParams, marginals: jax.Array, x0: jax.Array, valid: jax.Array, C: jax.Array
) -> jax.Array:
    """[N] a moment estimate of the emission noise variance from an ARHMM fitted to noisy states
    ``x0`` [B, T, D] (``params`` its fit, ``marginals`` [B, T, K] its q(z), ``valid`` [B, T]).

    For noisy states ``x + e`` the one-step residuals ``r_t = x0_t - A x0_{t-1} - b`` are correlated
    at lag one, ``E[r_t r_{t-1}^T] = -A S`` (S the noise covariance in the latent frame), whatever the
    dynamics noise; so ``S = -A^-1 E[r_t r_{t-1}^T]`` with A the marginals' average dynamics matrix,
    mapped to the observations by ``C`` [N, D] and read on the diagonal. Negative where there is no
    such signature (the caller keeps its floor then)."""
    pred = jnp.einsum("kde,bte->btkd", params.A, x0[:, :-1]) + params.b
    resid = x0[:, 1:] - jnp.einsum("btk,btkd->btd", marginals[:, 1:], pred)  # [B, T-1, D], r_t for t >= 1
    pair = (valid[:, 2:] & valid[:, 1:-1] & valid[:, :-2]).astype(x0.dtype)
    lag = jnp.einsum("bt,btd,bte->de", pair, resid[:, 1:], resid[:, :-1]) / jnp.maximum(jnp.sum(pair), 1.0)
    weights = jnp.einsum("btk,bt->k", marginals[:, 2:], pair)
    a_mean = jnp.einsum("k,kde->de", weights, params.A) / jnp.maximum(jnp.sum(weights), 1.0)
    s_latent = -jnp.linalg.solve(a_mean, lag)
    s_latent = 0.5 * (s_latent + s_latent.T)
    return jnp.einsum("nd,de,ne->n", C, s_latent, C)


def pca_states(obs: jax.Array, valid: jax.Array, latent_dim: int) -> tuple[jax.Array, tuple[jax.Array, ...]]:
    """The principal-component start of latent states seen through a linear map: (x0 [B, T, D] the
    projections of ``obs`` [B, T, N] on the top D components, zero at padded steps; (C [N, D] the
    components, d [N] the mean, noise variances [N] the discarded variance per output, floored at a
    thousandth of the mean variance))."""
    d = latent_dim
    w = valid.astype(obs.dtype)
    tot = jnp.sum(w)
    mu = jnp.einsum("bt,btn->n", w, obs) / tot
    centred = (obs - mu) * w[..., None]
    cov_y = jnp.einsum("btn,btm->nm", centred, centred) / tot
    evals, evecs = jnp.linalg.eigh(cov_y)
    C = evecs[:, ::-1][:, :d]
    # sign convention so that the PCA start is deterministic across platforms
    C = C * jnp.sign(C[jnp.argmax(jnp.abs(C), axis=0), jnp.arange(d)])
    x0 = jnp.einsum("btn,nd->btd", obs - mu, C) * w[..., None]
    resid_var = jnp.maximum(jnp.trace(cov_y) - jnp.sum(evals[::-1][:d]), 0.0) / obs.shape[-1]
    obs_var = jnp.full(obs.shape[-1], jnp.maximum(resid_var, 1e-3 * jnp.trace(cov_y) / obs.shape[-1]))
    return x0, (C, mu, obs_var)


@dataclass(frozen=True)
class LinearGaussianEmissions(ABC):
    """The emissions part of an :class:`~navsds.models.slds.SLDS`, ``y_t = C x_t + d + N(0, diag(s))``.

    Prior: per output ``1/s_n ~ Gamma(noise_shape, noise_shape * noise_var)`` (mean 1/noise_var) and
    the regression weights ``| s_n ~ N(0, s_n / weight_precision I)`` (``[C_n d_n]`` for general
    emissions, ``d_n`` alone otherwise). Subclasses fix the form of C.

    Attributes:
        noise_var: prior mean of the noise variance (units of y squared).
        noise_shape: Gamma shape of the noise precision.
        weight_precision: prior precision of the regression weights, relative to the noise's.
    """

    noise_var: float = 0.1
    noise_shape: float = 1.0
    weight_precision: float = 1e-2

    #: Whether the initialisation raises the noise to the lag-one estimate of the ARHMM's residuals
    #: (:func:`noise_from_residual_lag`): for states that are projections of noisy observations.
    noise_from_residuals: ClassVar[bool] = False

    def __post_init__(self) -> None:
        for name in ("noise_var", "noise_shape", "weight_precision"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{type(self).__name__}.{name} must be positive, got {getattr(self, name)}")

    def check_dims(self, obs_dim: int, latent_dim: int) -> None:  # noqa: B027  (most parts take any sizes)
        """A ValueError if the part cannot map D = ``latent_dim`` states to N = ``obs_dim`` outputs."""

    # --- sites ------------------------------------------------------------------------------------

    def _sample_noise_and_weights(self, obs_dim: int, cols: int) -> tuple[jax.Array, jax.Array]:
        """Sites ``precision`` [N] and ``weights`` [N, cols] (plate ``outputs``)."""
        with numpyro.plate("outputs", obs_dim):
            prec = numpyro.sample("precision", dist.Gamma(self.noise_shape, self.noise_shape * self.noise_var))
            scale = jax.lax.rsqrt(self.weight_precision * prec)[:, None] * jnp.ones(cols)
            w = numpyro.sample("weights", dist.Normal(0.0, scale).to_event(1))
        return prec, w

    @abstractmethod
    def sample(self, obs_dim: int, latent_dim: int) -> tuple[jax.Array, jax.Array, jax.Array]:
        """Emit the part's sample sites; returns (C [N, D], d [N], obs_var [N])."""

    def site_values(self, params: SLDSParams) -> dict[str, jax.Array]:
        """The part's sites (short names) at point parameters."""
        return {"precision": 1.0 / params.obs_var, "weights": params.d[:, None]}

    # --- log densities ----------------------------------------------------------------------------

    def log_lik(self, params: SLDSParams, x: jax.Array, y: jax.Array) -> jax.Array:
        """[T] :func:`emission_log_lik` of one sequence."""
        return emission_log_lik(params, x, y)

    def expected_log_lik(self, params: SLDSParams, mean: jax.Array, cov: jax.Array, y: jax.Array) -> jax.Array:
        """[T] :func:`expected_emission_log_lik` of one sequence."""
        return expected_emission_log_lik(params, mean, cov, y)

    # --- initialisation ---------------------------------------------------------------------------

    def initial_states(
        self, obs: jax.Array, valid: jax.Array, latent_dim: int
    ) -> tuple[jax.Array, tuple[jax.Array, jax.Array, jax.Array]]:
        """The initialisation's states x0 [B, T, D] of ``obs`` [B, T, N] (zero at padded steps) and
        the emissions (C [N, D], d [N], noise variances [N]) they imply: the PCA start
        (:func:`pca_states`)."""
        return pca_states(obs, valid, latent_dim)

    def start_noise(self, params: SLDSParams, marginals: jax.Array, x0: jax.Array, valid: jax.Array) -> jax.Array:
        """[N] the initial noise variances raised to the lag-one estimate of an ARHMM's residuals on
        the start states ``x0`` (:func:`noise_from_residual_lag`; ``params`` and ``marginals`` the
        ARHMM's fit). Without it the dynamics noise absorbs the observation noise, and Laplace-EM
        takes tens of sweeps to move it back."""
        return jnp.maximum(params.obs_var, noise_from_residual_lag(params, marginals, x0, valid, params.C))

    def in_observation_frame(self, params: SLDSParams) -> SLDSParams:
        """``params`` rewritten so that the state is the noise-free observation ``y - e``: only where
        that is a state of the model's own form (identity emissions); a ValueError otherwise."""
        raise ValueError(f"{type(self).__name__}: the latent state is not the observation (C is not fixed to I)")

    # --- the M-step -------------------------------------------------------------------------------

    @abstractmethod
    def statistics(self, mean: jax.Array, cov: jax.Array, y: jax.Array, weights: jax.Array):
        """What :meth:`m_step` reads: sums over the steps of q(x)'s moments ``mean`` [B, T, D],
        ``cov`` [B, T, D, D] and the data ``y`` [B, T, N], weighted by ``weights`` [B, T] (1 at valid
        steps, 0 at padding)."""

    @abstractmethod
    def m_step(self, stats, params: SLDSParams, num_steps: int) -> SLDSParams:
        """``params`` with C, d and obs_var raised to (or towards) their MAP given :meth:`statistics`
        (``num_steps`` iterations where it is not closed form)."""

    def _regression_m_step(self, stats: RegressionStats) -> tuple[jax.Array, jax.Array]:
        """(weights [N, P], obs_var [N]): the conjugate Normal-Gamma MAP of the regression."""
        cols = stats.s_pp.shape[-1]
        post_prec = stats.s_pp + self.weight_precision * jnp.eye(cols)
        weights = cho_solve((jnp.linalg.cholesky(post_prec), True), stats.s_yp.T).T  # [N, cols]
        psi = stats.s_yy - jnp.einsum("ni,ij,nj->n", weights, post_prec, weights)
        a0, b0 = self.noise_shape, self.noise_shape * self.noise_var
        prec = (a0 - 1.0 + 0.5 * (cols + stats.total)) / (b0 + 0.5 * psi)
        return weights, 1.0 / prec


@dataclass(frozen=True)
class GeneralEmissions(LinearGaussianEmissions):
    """C [N, D] learned: ``[C_n d_n] | s_n ~ N(0, s_n / weight_precision I)``. The latent frame is
    identifiable up to an invertible affine map. Fields: ``noise_var``, ``noise_shape``,
    ``weight_precision`` (see :class:`LinearGaussianEmissions`)."""

    noise_from_residuals = True

    def sample(self, obs_dim, latent_dim):
        prec, w = self._sample_noise_and_weights(obs_dim, latent_dim + 1)
        return w[..., :latent_dim], w[..., -1], 1.0 / prec

    def site_values(self, params):
        return {"precision": 1.0 / params.obs_var, "weights": jnp.concatenate([params.C, params.d[:, None]], 1)}

    def statistics(self, mean, cov, y, weights) -> RegressionStats:
        w = weights
        exx = cov + outer(mean, mean)
        tot = jnp.sum(w)
        s_yy = jnp.einsum("bt,btn->n", w, y**2)
        s_pp = jnp.concatenate(
            [
                jnp.concatenate([jnp.einsum("bt,btij->ij", w, exx), jnp.einsum("bt,bti->i", w, mean)[:, None]], 1),
                jnp.concatenate([jnp.einsum("bt,bti->i", w, mean), tot[None]])[None, :],
            ],
            0,
        )
        s_yx = jnp.einsum("bt,btn,bti->ni", w, y, mean)
        s_yp = jnp.concatenate([s_yx, jnp.einsum("bt,btn->n", w, y)[:, None]], 1)
        return RegressionStats(tot, s_yy, s_pp, s_yp)

    def m_step(self, stats, params, num_steps=0):
        """Closed form (``num_steps`` unused)."""
        d = params.C.shape[-1]
        weights, obs_var = self._regression_m_step(stats)
        return params._replace(C=weights[:, :d], d=weights[:, -1], obs_var=obs_var)


@dataclass(frozen=True)
class IdentityEmissions(LinearGaussianEmissions):
    """C = I (needs N = D), d learned: the state keeps the observations' units; with noise it is the
    denoised observation. Fields: ``noise_var``, ``noise_shape``, ``weight_precision`` (see
    :class:`LinearGaussianEmissions`)."""

    def check_dims(self, obs_dim, latent_dim):
        if obs_dim != latent_dim:
            raise ValueError("identity emissions need obs_dim == latent_dim")

    def sample(self, obs_dim, latent_dim):
        prec, w = self._sample_noise_and_weights(obs_dim, 1)
        # w is [..., N, 1]: C = I for every leading batch index, not for every output
        C = jnp.broadcast_to(jnp.eye(obs_dim, latent_dim), (*w.shape[:-2], obs_dim, latent_dim))
        return C, w[..., -1], 1.0 / prec

    def initial_states(self, obs, valid, latent_dim):
        """The data themselves, C = I, d = 0, the prior's noise variance."""
        d = latent_dim
        return obs, (jnp.eye(d), jnp.zeros(d), jnp.full(d, self.noise_var))

    def in_observation_frame(self, params):
        """``y - e = x + d``: ``b_k + (I - A_k) d`` and ``r - R d`` (the emission noise, e.g. the
        tracks' measurement noise, is left out). Host-side, numpy arrays."""
        d = params.d
        b = params.b + d - np.einsum("kij,j->ki", params.A, d)
        return params._replace(b=b, r=params.r - params.R @ d)

    def statistics(self, mean, cov, y, weights) -> RegressionStats:
        """y - x regressed on the constant alone; E[(y - x)^2] needs E[x^2]."""
        w = weights
        exx = cov + outer(mean, mean)
        tot = jnp.sum(w)
        resid_mean = jnp.einsum("bt,btn->n", w, y - mean)
        s_yy = jnp.einsum("bt,btn->n", w, y**2 - 2 * y * mean) + jnp.einsum("bt,btnn->n", w, exx)
        return RegressionStats(tot, s_yy, tot[None, None], resid_mean[:, None])

    def m_step(self, stats, params, num_steps=0):
        """Closed form (``num_steps`` unused)."""
        weights, obs_var = self._regression_m_step(stats)
        return params._replace(C=jnp.eye(*params.C.shape), d=weights[:, -1], obs_var=obs_var)


@dataclass(frozen=True)
class OrthogonalEmissions(LinearGaussianEmissions):
    """C [N, D] with orthonormal columns (C^T C = I, needs N >= D): the latent state keeps the
    observations' units and scale, and is identifiable up to a rotation only. C is uniform (Haar) on
    the orthonormal matrices, as the polar factor ``C = M (M^T M)^-1/2`` of a site ``frame`` M [N, D]
    of independent standard normals; at point parameters the site's value is C itself (its own polar
    factor). Fields: ``noise_var``, ``noise_shape``, ``weight_precision`` (see
    :class:`LinearGaussianEmissions`)."""

    noise_from_residuals = True

    def check_dims(self, obs_dim, latent_dim):
        if obs_dim < latent_dim:
            raise ValueError(
                f"orthogonal emissions need obs_dim >= latent_dim (orthonormal columns), got N = {obs_dim}, "
                f"D = {latent_dim}"
            )

    def sample(self, obs_dim, latent_dim):
        prec, w = self._sample_noise_and_weights(obs_dim, 1)
        frame = numpyro.sample("frame", dist.Normal(jnp.zeros((obs_dim, latent_dim)), 1.0).to_event(2))
        return polar_factor(frame), w[..., -1], 1.0 / prec

    def site_values(self, params):
        sites = super().site_values(params)
        sites["frame"] = params.C
        return sites

    def statistics(self, mean, cov, y, weights) -> OrthogonalStats:
        w = weights
        exx = cov + outer(mean, mean)
        return OrthogonalStats(
            total=jnp.sum(w),
            s_xx=jnp.einsum("bt,btij->ij", w, exx),
            s_x=jnp.einsum("bt,bti->i", w, mean),
            s_y=jnp.einsum("bt,btn->n", w, y),
            s_yx=jnp.einsum("bt,btn,bti->ni", w, y, mean),
            s_yy=jnp.einsum("bt,btn->n", w, y**2),
        )

    def m_step(self, stats, params, num_steps):
        """Orthonormal C by ``num_steps`` majorisation sweeps from the current C (each lowers the
        weighted Procrustes objective at the current noise), d exact given C, then the noise."""
        s = stats
        noise_prec = 1.0 / params.obs_var
        curvature = jnp.max(noise_prec) * jnp.linalg.eigvalsh(s.s_xx)[-1]
        prior_prec = self.weight_precision

        def offset(C):
            return (s.s_y - C @ s.s_x) / (s.total + prior_prec)

        def sweep(C, _):
            b = s.s_yx - offset(C)[:, None] * s.s_x[None, :]
            half_gradient = noise_prec[:, None] * (C @ s.s_xx - b)
            return polar_factor(curvature * C - half_gradient), None

        C, _ = jax.lax.scan(sweep, params.C, None, length=num_steps)
        dd = offset(C)
        c_x = C @ s.s_x
        psi = (
            s.s_yy
            - 2.0 * jnp.einsum("ni,ni->n", C, s.s_yx)
            - 2.0 * dd * s.s_y
            + jnp.einsum("ni,ij,nj->n", C, s.s_xx, C)
            + 2.0 * dd * c_x
            + (s.total + prior_prec) * dd**2
        )
        a0, b0 = self.noise_shape, self.noise_shape * self.noise_var
        prec = (a0 - 1.0 + 0.5 * (1.0 + s.total)) / (b0 + 0.5 * psi)
        return params._replace(C=C, d=dd, obs_var=1.0 / prec)


_BY_KIND: dict[str, type[LinearGaussianEmissions]] = {
    "general": GeneralEmissions,
    "identity": IdentityEmissions,
    "orthogonal": OrthogonalEmissions,
}


def GaussianEmissions(kind: str = "general", **kwargs) -> LinearGaussianEmissions:
    """Deprecated: the emissions part of ``kind`` — ``GaussianEmissions(kind="general", ...)`` is
    :class:`GeneralEmissions`, ``"identity"`` :class:`IdentityEmissions`, ``"orthogonal"``
    :class:`OrthogonalEmissions`, with the same keyword arguments. Kept for one release; build the
    parts themselves."""
    warnings.warn(
        "GaussianEmissions(kind=...) is deprecated: use GeneralEmissions, IdentityEmissions or "
        "OrthogonalEmissions (navsds.models.slds_emissions)",
        DeprecationWarning,
        stacklevel=2,
    )
    if kind not in _BY_KIND:
        raise ValueError(f"emissions kind must be 'general', 'identity' or 'orthogonal', got {kind!r}")
    return _BY_KIND[kind](**kwargs)


__all__ = [
    "GaussianEmissions",
    "GeneralEmissions",
    "IdentityEmissions",
    "LinearGaussianEmissions",
    "OrthogonalEmissions",
    "OrthogonalStats",
    "RegressionStats",
    "emission_log_lik",
    "expected_emission_log_lik",
    "noise_from_residual_lag",
    "pca_states",
    "polar_factor",
]
