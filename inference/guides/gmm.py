"""Closed-form variational Bayes (CAVI) and MAP-EM for :class:`~navsds.models.mixtures.GMM`: a
mean-field guide over the model's sites whose every block update maximises the ELBO (so it never
decreases), in log space with Cholesky factors and no jitter; ``point_estimate=True`` is MAP-EM.
The family and the updates: :doc:`/models/mixtures`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
from jax.scipy.linalg import solve_triangular
from jax.scipy.special import digamma, gammaln, multigammaln, xlogy
from numpyro import handlers

from navsds.inference.kmeans import kmeans
from navsds.models.mixtures import GMM, MixtureParams, check_trajectories
from navsds.numerics import small_linalg
from navsds.numerics.constants import LOG_2PI


class GMMState(NamedTuple):
    """Variational state.

    Attributes:
        log_resp: [N, K] log responsibilities (rows sum to 1 in probability).
        concentration: [K] α of q(weights).
        mean: [K, D] m_k.
        kappa: [K] β_k.
        dof: [K] ν_k.
        scale_inv: [K, D, D] lower Cholesky factor of W_k^-1 (full), or [K, D] the diagonal of W_k^-1 (diag).
    """

    log_resp: jax.Array
    concentration: jax.Array
    mean: jax.Array
    kappa: jax.Array
    dof: jax.Array
    scale_inv: jax.Array


def _mask(data: jax.Array, mask: jax.Array | None) -> jax.Array:
    return jnp.ones(data.shape[0], data.dtype) if mask is None else jnp.asarray(mask, data.dtype)


@dataclass(frozen=True)
class GMMGuide:
    """CAVI guide of a :class:`GMM` (see the module docstring); ``point_estimate=True`` for MAP-EM.

    Attributes:
        model: the GMM whose prior and sites the guide matches.
        point_estimate: MAP-EM instead of variational Bayes.
        kmeans_iters: Lloyd iterations of the k-means initialisation.
    """

    model: GMM
    point_estimate: bool = False
    kmeans_iters: int = 10

    @property
    def full(self) -> bool:
        return self.model.covariance == "full"

    # --- prior pieces ----------------------------------------------------------------------------

    def _prior_chol(self) -> jax.Array:
        """Lower Cholesky factor of W_0^-1 (full covariance only)."""
        return jnp.linalg.cholesky(self.model.prior.scale_inv)

    # --- the sweep ---------------------------------------------------------------------------------

    def init(self, rng_key: jax.Array, data: jax.Array, mask: jax.Array | None = None) -> GMMState:
        """k-means++ and Lloyd on the unmasked trajectories; one-hot responsibilities, then one
        parameter update so the state is a consistent point of the sweep."""
        k = self.model.num_components
        _, labels = kmeans(rng_key, data, k, mask, self.kmeans_iters)
        log_resp = jnp.log(jax.nn.one_hot(labels, k, dtype=data.dtype))
        params = self._update_params(log_resp, data, mask)
        return params._replace(log_resp=self._responsibilities(params, data))

    def update(self, state: GMMState, data: jax.Array, mask: jax.Array | None = None) -> GMMState:
        """One sweep: every parameter factor from the responsibilities, then the responsibilities
        from the new factors (for MAP-EM, the M-step then the E-step)."""
        params = self._update_params(state.log_resp, data, mask)
        return params._replace(log_resp=self._responsibilities(params, data))

    def sweep(self, state: GMMState, data: jax.Array, mask: jax.Array | None = None) -> tuple[GMMState, jax.Array]:
        """:meth:`update` and the loss (-ELBO; for MAP-EM -log p(data, θ)) of the new state in one pass.

        With r = softmax(log ρ) the ELBO's data term Σ r (log ρ - log r) is Σ_n logsumexp_k log ρ_nk,
        which the E-step has just computed (the same holds for MAP-EM's log-likelihood), so the loss
        costs no second E-step."""
        params = self._update_params(state.log_resp, data, mask)
        white = self._whiten(params, data) if self.full else None
        # tr(W0^-1 W_k) from the whitened data the E-step needs anyway, not a K D^3 solve
        trace = self._prior_trace(params, state.log_resp, data, mask, white) if self.full else None
        log_rho = self._log_rho(params, data, white)
        lse = jax.nn.logsumexp(log_rho, axis=1, keepdims=True)
        new = params._replace(log_resp=log_rho - lse)
        data_term = jnp.sum(_mask(data, mask) * lse[:, 0])
        if self.point_estimate:
            # at the mode Λ_k = (ν_k - D) W_k, so tr(W0^-1 Λ_k) = (ν_k - D) tr(W0^-1 W_k)
            mode_trace = None if trace is None else (new.dof - data.shape[1]) * trace
            return new, -(data_term + self._log_prior(self.params_at_mode(new), mode_trace))
        return new, -(data_term - self._kl_weights(new) - jnp.sum(self._kl_components(new, trace)))

    def _whiten(self, state: GMMState, data: jax.Array) -> jax.Array:
        """[K, D, N] L_k^-1 (x_n - m_k), with W_k^-1 = L_k L_k^T (full covariance)."""
        centred = data[None, :, :] - state.mean[:, None, :]  # [K, N, D]
        return small_linalg.lower_solve(state.scale_inv, jnp.swapaxes(centred, 1, 2))

    def _prior_trace(
        self, state: GMMState, log_resp: jax.Array, data: jax.Array, mask: jax.Array | None, white: jax.Array
    ) -> jax.Array:
        """[K] tr(W0^-1 W_k) for a state made by ``_update_params(log_resp, data, mask)``.

        There W_k^-1 = W0^-1 + S_k with S_k = Σ_n r_nk (x_n - x̄_k)(x_n - x̄_k)^T + shrink_k (x̄_k - m0)(x̄_k - m0)^T,
        so tr(W0^-1 W_k) = D - tr(S_k W_k), and with L_k^-1 (x_n - x̄_k) = white_nk + u_k,
        u_k = L_k^-1 (m_k - x̄_k), every term is a sum over the whitened data (K N D)."""
        p = self.model.prior
        resp = jnp.exp(log_resp) * _mask(data, mask)[:, None]
        counts = jnp.sum(resp, 0)
        xbar = (resp.T @ data) / jnp.maximum(counts, jnp.finfo(data.dtype).tiny)[:, None]
        shrink = p.kappa * counts / (p.kappa + counts)
        u = small_linalg.vector_lower_solve(state.scale_inv, state.mean - xbar)
        v = small_linalg.vector_lower_solve(state.scale_inv, xbar - p.mean)
        weighted = jnp.einsum("nk,kdn->kd", resp, white)  # Σ_n r_nk white_nk
        tr_sw = (jnp.einsum("nk,kn->k", resp, jnp.sum(white**2, 1)) + 2.0 * jnp.sum(u * weighted, 1)
                 + counts * jnp.sum(u**2, 1) + shrink * jnp.sum(v**2, 1))
        return data.shape[1] - tr_sw

    def _update_params(self, log_resp: jax.Array, data: jax.Array, mask: jax.Array | None) -> GMMState:
        p = self.model.prior
        w = _mask(data, mask)
        resp = jnp.exp(log_resp) * w[:, None]  # [N, K]
        counts = jnp.sum(resp, 0)  # [K]
        sums = resp.T @ data  # [K, D]
        xbar = sums / jnp.maximum(counts, jnp.finfo(data.dtype).tiny)[:, None]
        kappa = p.kappa + counts
        mean = (p.kappa * p.mean + sums) / kappa[:, None]
        dof = p.dof + counts
        shrink = p.kappa * counts / kappa  # [K]
        diff0 = xbar - p.mean
        if self.full:
            centred = data[None, :, :] - xbar[:, None, :]  # [K, N, D]
            scatter = jnp.einsum("kn,kni,knj->kij", resp.T, centred, centred)
            scale_inv = p.scale_inv[None] + scatter + shrink[:, None, None] * diff0[:, :, None] * diff0[:, None, :]
            scale_inv = small_linalg.cholesky(scale_inv)
        else:
            # Σ_n r (x - x̄)² as matrix products (no [K, N, D] array), about the prior mean (the data
            # mean) to keep the cancellation small; clipped at 0 against rounding
            x0 = data - p.mean
            scatter = jnp.maximum(resp.T @ x0**2 - counts[:, None] * diff0**2, 0.0)
            scale_inv = p.scale_inv[None] + scatter + shrink[:, None] * diff0**2
        return GMMState(log_resp, p.concentration + counts, mean, kappa, dof, scale_inv)

    def _log_rho(self, state: GMMState, data: jax.Array, white: jax.Array | None = None) -> jax.Array:
        """[N, K] expected log joint of each (trajectory, component) under the parameter factors
        (or at their modes, for MAP-EM). ``white``: :meth:`_whiten` of the state, if already computed."""
        d = data.shape[1]
        if self.full:
            white = self._whiten(state, data) if white is None else white
            sq = jnp.sum(white**2, 1)  # [K, N]
            logdet_l = jnp.sum(jnp.log(jnp.diagonal(state.scale_inv, axis1=1, axis2=2)), 1)
        if self.point_estimate:
            log_w = self.params_at_mode(state)[0]
            if not self.full:
                return self._log_joint_terms(self.params_at_mode(state), data)
            # N(x | m, Σ) at the mode Σ = W^-1 / (ν - D) = L L^T / (ν - D)
            c = state.dof - d
            return (log_w + 0.5 * d * jnp.log(c) - logdet_l - 0.5 * d * LOG_2PI)[None, :] - 0.5 * (c[:, None] * sq).T
        e_log_w = digamma(state.concentration) - digamma(jnp.sum(state.concentration))
        if self.full:
            digammas = jnp.sum(digamma(0.5 * (state.dof[:, None] - jnp.arange(d)[None, :])), 1)
            e_logdet = digammas + d * jnp.log(2.0) - 2.0 * logdet_l
            maha = state.dof[:, None] * sq  # [K, N]
        else:
            e_logdet = d * digamma(0.5 * state.dof) - jnp.sum(jnp.log(0.5 * state.scale_inv), 1)
            e_prec = state.dof[:, None] / state.scale_inv  # [K, D]
            maha = self._diag_mahalanobis(e_prec, state.mean, data).T
        quad = d / state.kappa[:, None] + maha  # [K, N]
        return (e_log_w + 0.5 * e_logdet - 0.5 * d * LOG_2PI)[None, :] - 0.5 * quad.T

    def _responsibilities(self, state: GMMState, data: jax.Array) -> jax.Array:
        log_rho = self._log_rho(state, data)
        return log_rho - jax.nn.logsumexp(log_rho, axis=1, keepdims=True)

    # --- objectives --------------------------------------------------------------------------------

    def elbo(self, state: GMMState, data: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        """The exact ELBO of ``state`` (for MAP-EM: the log joint log p(data, θ̂))."""
        w = _mask(data, mask)
        if self.point_estimate:
            theta = self.params_at_mode(state)
            log_lik = jax.nn.logsumexp(self._log_rho(state, data), axis=1)
            return jnp.sum(w * log_lik) + self._log_prior(theta)
        log_rho = self._log_rho(state, data)
        resp = jnp.exp(state.log_resp)
        # 0 * log 0 = 0 for components a trajectory has no share in
        data_term = jnp.sum(w[:, None] * jnp.where(resp > 0, resp * (log_rho - state.log_resp), 0.0))
        return data_term - self._kl_weights(state) - jnp.sum(self._kl_components(state))

    def _kl_weights(self, state: GMMState) -> jax.Array:
        a, a0 = state.concentration, self.model.prior.concentration
        return (
            gammaln(jnp.sum(a)) - jnp.sum(gammaln(a)) - gammaln(jnp.sum(a0)) + jnp.sum(gammaln(a0))
            + jnp.sum((a - a0) * (digamma(a) - digamma(jnp.sum(a))))
        )

    def _kl_components(self, state: GMMState, trace: jax.Array | None = None) -> jax.Array:
        """[K] KL(q(μ_k, Λ_k) || p(μ_k, Λ_k)); ``trace`` [K] tr(W0^-1 W_k) where already known."""
        p = self.model.prior
        d = state.mean.shape[1]
        nu, nu0, beta, beta0 = state.dof, p.dof, state.kappa, p.kappa
        dm = state.mean - p.mean
        if self.full:
            chol = state.scale_inv
            logdet_w = -2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=1, axis2=2)), 1)
            prior_chol = self._prior_chol()
            logdet_w0 = -2.0 * jnp.sum(jnp.log(jnp.diagonal(prior_chol)))
            e_logdet = jnp.sum(digamma(0.5 * (nu[:, None] - jnp.arange(d)[None, :])), 1) + d * jnp.log(2.0) + logdet_w
            if trace is None:
                # tr(W0^-1 W_k) = || L_k^-1 L0 ||_F^2 with W_k^-1 = L_k L_k^T, W0^-1 = L0 L0^T
                trace = jax.vmap(lambda f: jnp.sum(solve_triangular(f, prior_chol, lower=True) ** 2))(chol)
            # (m - m0)^T W_k (m - m0) = || L_k^-1 (m - m0) ||^2
            quad = jnp.sum(small_linalg.vector_lower_solve(chol, dm) ** 2, 1)
            kl_wishart = (
                0.5 * (nu - nu0) * e_logdet - 0.5 * nu * d + 0.5 * nu * trace
                + 0.5 * (nu0 - nu) * d * jnp.log(2.0) - 0.5 * nu * logdet_w + 0.5 * nu0 * logdet_w0
                - multigammaln(0.5 * nu, d) + multigammaln(0.5 * nu0, d)
            )
            kl_mean = 0.5 * (d * beta0 / beta + beta0 * nu * quad - d + d * jnp.log(beta / beta0))
            return kl_wishart + kl_mean
        # diagonal: per dimension Gamma(a = ν/2, rate b = W^-1 / 2) against Gamma(ν0/2, 1/(2 W0))
        a, a0 = 0.5 * nu[:, None], 0.5 * nu0
        b, b0 = 0.5 * state.scale_inv, 0.5 * p.scale_inv[None]
        kl_gamma = (a - a0) * digamma(a) - gammaln(a) + gammaln(a0) + a0 * (jnp.log(b) - jnp.log(b0)) + a * (b0 - b) / b
        e_prec = a / b
        kl_mean = 0.5 * (beta0 / beta[:, None] + beta0 * e_prec * dm**2 - 1.0 + jnp.log(beta / beta0)[:, None])
        return jnp.sum(kl_gamma + kl_mean, 1)

    # --- point parameters --------------------------------------------------------------------------

    def params_at_mode(self, state: GMMState) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(log weights [K], means [K, D], covariance factors) at the joint mode of the factors — the
        M-step of MAP-EM. The factors are lower Cholesky factors [K, D, D] of the covariances (full)
        or the variances [K, D] (diag). The joint mode of a Normal-Wishart is μ = m and
        Λ = (ν - D) W (one more power of ``|Λ|`` than the Wishart's own mode, from the mean's factor);
        per dimension, λ = (ν - 1) / W^-1."""
        d = state.mean.shape[1]
        k = state.concentration.shape[0]
        log_w = jnp.log(jnp.maximum(state.concentration - 1.0, 0.0)) - jnp.log(jnp.sum(state.concentration) - k)
        if self.full:
            factor = state.scale_inv * jax.lax.rsqrt(state.dof - d)[:, None, None]
        else:
            factor = state.scale_inv / (state.dof[:, None] - 1.0)
        return log_w, state.mean, factor

    def _diag_mahalanobis(self, precision: jax.Array, mean: jax.Array, data: jax.Array) -> jax.Array:
        """[N, K] Σ_d precision_kd (x_nd - mean_kd)² as [N, D] x [D, K] products (what sklearn does),
        about the prior mean to keep the cancellation small."""
        x0 = data - self.model.prior.mean
        m0 = mean - self.model.prior.mean
        return x0**2 @ precision.T - 2.0 * x0 @ (precision * m0).T + jnp.sum(precision * m0**2, 1)[None, :]

    def _log_joint_terms(self, theta: tuple[jax.Array, jax.Array, jax.Array], data: jax.Array) -> jax.Array:
        log_w, mean, factor = theta
        if self.full:
            return log_w[None, :] + dist.MultivariateNormal(mean, scale_tril=factor).log_prob(data[:, None, :])
        d = data.shape[1]
        log_norm = -0.5 * (d * LOG_2PI + jnp.sum(jnp.log(factor), 1))  # factor: variances [K, D]
        return log_w[None, :] + log_norm[None, :] - 0.5 * self._diag_mahalanobis(1.0 / factor, mean, data)

    def _log_prior(self, theta: tuple[jax.Array, jax.Array, jax.Array], trace: jax.Array | None = None) -> jax.Array:
        """log p(θ) for θ from :meth:`params_at_mode`, through Cholesky solves only; ``trace`` [K]
        tr(W0^-1 Λ_k) where already known."""
        p = self.model.prior
        log_w, mean, factor = theta
        d = mean.shape[1]
        a0 = p.concentration
        # Dirichlet log density by hand: a component emptied by EM has weight exactly 0, and with
        # a0 = 1 its term must be 0 * log 0 = 0, where dist.Dirichlet gives NaN
        lp = gammaln(jnp.sum(a0)) - jnp.sum(gammaln(a0)) + jnp.sum(xlogy(a0 - 1.0, jnp.exp(log_w)))
        dm = mean - p.mean
        if self.full:
            # Λ = (C C^T)^-1 with C = factor: log|Λ| = -2 Σ log diag C, tr(W0^-1 Λ) = ||C^-1 L0||_F^2
            prior_chol = self._prior_chol()
            logdet_prec = -2.0 * jnp.sum(jnp.log(jnp.diagonal(factor, axis1=1, axis2=2)), 1)
            if trace is None:
                trace = jax.vmap(lambda f: jnp.sum(solve_triangular(f, prior_chol, lower=True) ** 2))(factor)
            quad = jnp.sum(small_linalg.vector_lower_solve(factor, dm) ** 2, 1)
            logdet_w0 = -2.0 * jnp.sum(jnp.log(jnp.diagonal(prior_chol)))
            log_wishart = (
                0.5 * (p.dof - d - 1.0) * logdet_prec - 0.5 * trace - 0.5 * p.dof * d * jnp.log(2.0)
                - 0.5 * p.dof * logdet_w0 - multigammaln(0.5 * p.dof, d)
            )
            log_mean = -0.5 * d * LOG_2PI + 0.5 * d * jnp.log(p.kappa) + 0.5 * logdet_prec - 0.5 * p.kappa * quad
            return lp + jnp.sum(log_wishart + log_mean)
        precision = 1.0 / factor
        lp += jnp.sum(dist.Gamma(0.5 * p.dof, 0.5 * p.scale_inv).log_prob(precision))
        lp += jnp.sum(dist.Normal(p.mean, jnp.sqrt(factor / p.kappa)).log_prob(mean))
        return lp

    def mixture_params(self, state: GMMState) -> MixtureParams:
        """A plug-in mixture: the posterior mean weights, means m_k and covariances E[Λ_k]^-1 =
        W_k^-1 / ν_k (for MAP-EM: the modes), with their Cholesky factors — no matrix is inverted."""
        if self.point_estimate:
            log_w, mean, factor = self.params_at_mode(state)
        else:
            log_w = jnp.log(state.concentration) - jnp.log(jnp.sum(state.concentration))
            mean = state.mean
            if self.full:
                factor = state.scale_inv * jax.lax.rsqrt(state.dof)[:, None, None]
            else:
                factor = state.scale_inv / state.dof[:, None]
        if self.full:
            return MixtureParams(log_w, mean, factor @ jnp.swapaxes(factor, 1, 2), scale_tril=factor)
        return MixtureParams(log_w, mean, factor)

    def site_values(self, state: GMMState) -> dict[str, jax.Array]:
        """The model's continuous sites at the state's point parameters (posterior mean weights and
        means, mode precisions for MAP-EM or E[Λ] for VB) — e.g. to start an SVI autoguide there."""
        params = self.mixture_params(state)
        if self.full:
            precision = small_linalg.cholesky_inverse(params.scale_tril)
        else:
            precision = 1.0 / params.covariances
        name = self.model.name
        return {f"{name}/weights": jnp.exp(params.log_weights), f"{name}/precision": precision,
                f"{name}/mean": params.means}

    def check_input(self, data: jax.Array, mask: jax.Array | None = None) -> None:
        """Clear errors before fitting: shape, NaN, all-masked data, more components than trajectories."""
        name = type(self.model).__name__
        check_trajectories(data, mask, self.model.num_components, name)
        if data.shape[1] != self.model.dim:
            raise ValueError(f"{name}: data has {data.shape[1]} features, the prior {self.model.dim}")
        if self.full and not bool(jnp.all(jnp.isfinite(self._prior_chol()))):
            # Long smooth trajectories have covariance condition numbers near 1e7, past what a float32
            # Cholesky resolves; say so rather than let NaN travel through every sweep.
            dtype = self.model.prior.scale_inv.dtype
            raise ValueError(
                f"{name}: the prior scatter W_0^-1 ({self.model.dim} x {self.model.dim}) is not positive definite "
                f"in {dtype}; fit full covariances in float64 (jax.config.update('jax_enable_x64', True)) "
                "or use covariance='diag'"
            )

    # --- the numpyro guide -------------------------------------------------------------------------

    def bind(self, state: GMMState):
        """A numpyro guide sampling from ``state`` (variational Bayes only)."""
        if self.point_estimate:
            raise ValueError("a MAP-EM state is a point estimate; score it with an AutoDelta guide instead")
        model = self.model

        def guide(data: jax.Array | None = None, mask: jax.Array | None = None, num: int | None = None):
            n = state.log_resp.shape[0]
            with handlers.scope(prefix=model.name, divider="/"):
                numpyro.sample("weights", dist.Dirichlet(state.concentration))
                with numpyro.plate("components", model.num_components):
                    if model.covariance == "full":
                        rate = state.scale_inv @ jnp.swapaxes(state.scale_inv, 1, 2)
                        precision = numpyro.sample("precision", dist.Wishart(state.dof, rate_matrix=rate))
                        mean_precision = state.kappa[:, None, None] * precision
                        numpyro.sample("mean", dist.MultivariateNormal(state.mean, precision_matrix=mean_precision))
                    else:
                        precision = numpyro.sample(
                            "precision", dist.Gamma(0.5 * state.dof[:, None], 0.5 * state.scale_inv).to_event(1)
                        )
                        scale = jax.lax.rsqrt(state.kappa[:, None] * precision)
                        numpyro.sample("mean", dist.Normal(state.mean, scale).to_event(1))
                with numpyro.plate("trajectories", n), handlers.mask(mask=True if mask is None else mask):
                    numpyro.sample("component", dist.Categorical(logits=state.log_resp))

        return guide

