"""The continuous dynamics of an SLDS as parts: per state k, ``x_0 ~ N(mu0_k, Q0_k)`` and
``x_t = A_k x_{t-1} + b_k + N(0, Q_k)``. :class:`LinearGaussianDynamics` is the protocol with a generic
M-step (L-BFGS over the part's own sample sites), so a new linear-Gaussian dynamics that writes only
``sample`` and ``site_values`` is fitted by the library's guide; :class:`AffineGaussianDynamics`
overrides it with its closed-form conjugate MAP.

The statistics and both M-steps are derived in :doc:`/models/slds`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
from jax.scipy.linalg import cho_solve, solve_triangular
from numpyro.distributions.transforms import biject_to

from navsds.models.slds_params import SLDSParams, log_density_at, outer, spd_inverse
from navsds.numerics.constants import LOG_2PI
from navsds.numerics.lbfgs import minimize_lbfgs


class DynamicsStats(NamedTuple):
    """The expected sufficient statistics of linear-Gaussian dynamics (K states, D dims), from
    q(z) and the moments of q(x).

    Attributes:
        steps: [K, 2D+1, 2D+1] sum over sequences and steps t >= 1 of q(z_t = k) E[phi_t phi_t^T],
            phi_t = [x_{t-1}, 1, x_t].
        initial: [K, D+1, D+1] sum over sequences of q(z_0 = k) E[[x_0, 1] [x_0, 1]^T].
    """

    steps: jax.Array
    initial: jax.Array

    @property
    def step_counts(self) -> jax.Array:
        """[K] sum over steps t >= 1 of q(z_t = k)."""
        d = self.initial.shape[-1] - 1
        return self.steps[:, d, d]

    @property
    def initial_counts(self) -> jax.Array:
        """[K] sum over sequences of q(z_0 = k)."""
        d = self.initial.shape[-1] - 1
        return self.initial[:, d, d]


def dynamics_statistics(marginals: jax.Array, mean: jax.Array, cov: jax.Array, cross: jax.Array) -> DynamicsStats:
    """:class:`DynamicsStats` from q(z_t) ``marginals`` [B, T, K] (zero at padded steps) and the
    moments of q(x): ``mean`` [B, T, D], ``cov`` [B, T, D, D], ``cross`` [B, T-1, D, D] =
    Cov(x_{t+1}, x_t). One weighted reduction of the second moments of phi_t (one kernel, where the
    six blocks apart would be six)."""
    exx = cov + outer(mean, mean)  # [B, T, D, D]
    exx_prev = cross + outer(mean[:, 1:], mean[:, :-1])  # E[x_t x_{t-1}^T]
    ones = jnp.ones((mean.shape[0], mean.shape[1] - 1, 1, 1), mean.dtype)
    m_prev, m_next = mean[:, :-1, :, None], mean[:, 1:, :, None]
    phi2 = jnp.concatenate(
        [
            jnp.concatenate([exx[:, :-1], m_prev, jnp.swapaxes(exx_prev, -1, -2)], axis=-1),
            jnp.concatenate([jnp.swapaxes(m_prev, -1, -2), ones, jnp.swapaxes(m_next, -1, -2)], axis=-1),
            jnp.concatenate([exx_prev, m_next, exx[:, 1:]], axis=-1),
        ],
        axis=-2,
    )  # [B, T-1, 2D+1, 2D+1]
    steps = jnp.einsum("btk,btij->kij", marginals[:, 1:], phi2)
    m_first = mean[:, 0, :, None]
    first2 = jnp.concatenate(
        [
            jnp.concatenate([exx[:, 0], m_first], axis=-1),
            jnp.concatenate([jnp.swapaxes(m_first, -1, -2), jnp.ones_like(m_first[:, :1])], axis=-1),
        ],
        axis=-2,
    )  # [B, D+1, D+1]
    return DynamicsStats(steps, jnp.einsum("bk,bij->kij", marginals[:, 0], first2))


def expected_complete_log_lik(
    stats: DynamicsStats, init_mean: jax.Array, init_cov: jax.Array, A: jax.Array, b: jax.Array, Q: jax.Array
) -> jax.Array:
    """E_q[sum over sequences of log p(x | z, θ)], the dynamics' expected complete-data log likelihood,
    in closed form from ``stats``: per state k, -1/2 (n_k (D log 2 pi + log|Q_k|) + tr(Q_k^-1 E_k)) with
    E_k = S_xx - W_k S_xp^T - S_xp W_k^T + W_k S_pp W_k^T, W_k = [A_k b_k], and likewise for x_0.
    Shapes as :class:`~navsds.models.slds_params.SLDSParams`' fields (K states, D dims)."""
    d = A.shape[-1]
    s = stats.steps
    s_pp, s_xp, s_xx = s[:, : d + 1, : d + 1], s[:, d + 1 :, : d + 1], s[:, d + 1 :, d + 1 :]
    w = jnp.concatenate([A, b[..., None]], axis=-1)  # [K, D, D+1]
    w_t = jnp.swapaxes(w, -1, -2)
    resid = s_xx - w @ jnp.swapaxes(s_xp, -1, -2) - s_xp @ w_t + w @ s_pp @ w_t
    first = stats.initial
    n0, s_x0, s_xx0 = first[:, d, d], first[:, :d, d], first[:, :d, :d]
    resid0 = s_xx0 - outer(init_mean, s_x0) - outer(s_x0, init_mean) + n0[:, None, None] * outer(init_mean, init_mean)

    def gaussian_terms(cov: jax.Array, count: jax.Array, scatter: jax.Array) -> jax.Array:
        chol = jnp.linalg.cholesky(cov)
        logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
        quad = jnp.trace(cho_solve((chol, True), scatter), axis1=-2, axis2=-1)
        return -0.5 * jnp.sum(count * (d * LOG_2PI + logdet) + quad)

    return gaussian_terms(Q, stats.step_counts, resid) + gaussian_terms(init_cov, n0, resid0)


def _whitening(cov: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(W [K, D, D], log det [K]) of covariances [K, D, D]: W = L^-1 for cov = L L^T, so that
    ||W e||^2 = e^T cov^-1 e. One Cholesky per state, shared by every step."""
    chol = jnp.linalg.cholesky(cov)
    eye = jnp.broadcast_to(jnp.eye(cov.shape[-1], dtype=cov.dtype), cov.shape)
    inv = solve_triangular(chol, eye, lower=True)
    return inv, 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)


def dynamics_log_lik(params: SLDSParams, x: jax.Array) -> jax.Array:
    """[T, K] log N(x_t | A_k x_{t-1} + b_k, Q_k) (and the initial N(mu0_k, Q0_k) at t = 0) for x [T, D].

    In whitened form, W_k x_t - (W_k A_k) x_{t-1} - W_k b_k with W_k = chol(Q_k)^-1: the
    per-step work is two small matmuls, and its gradient in x (the Laplace step's) is as cheap."""
    d = x.shape[-1]
    w0, logdet0 = _whitening(params.init_cov)
    white0 = jnp.einsum("kij,kj->ki", w0, x[0] - params.init_mean)
    first = -0.5 * (d * LOG_2PI + logdet0 + jnp.sum(white0**2, axis=-1))  # [K]
    w, logdet = _whitening(params.Q)
    white = (
        jnp.einsum("kij,tj->tki", w, x[1:])
        - jnp.einsum("kij,tj->tki", w @ params.A, x[:-1])
        - jnp.einsum("kij,kj->ki", w, params.b)
    )  # [T-1, K, D]
    rest = -0.5 * (d * LOG_2PI + logdet + jnp.sum(white**2, axis=-1))
    return jnp.concatenate([first[None], rest], axis=0)


def expected_dynamics_log_lik(params: SLDSParams, mean: jax.Array, cov: jax.Array, cross: jax.Array) -> jax.Array:
    """[T, K] E_q[log N(x_t | A_k x_{t-1} + b_k, Q_k)] (t = 0: the initial N(mu0_k, Q0_k)) for one
    sequence with q(x) moments ``mean`` [T, D], ``cov`` [T, D, D], ``cross`` [T-1, D, D].

    The log density at the mean (:func:`dynamics_log_lik`) minus half the expected quadratic form of
    the deviations, tr(Q_k^-1 E[e e^T]) with e = (x_t - m_t) - A_k (x_{t-1} - m_{t-1}):
    <Q_k^-1, cov_t> + <A_k^T Q_k^-1 A_k, cov_{t-1}> - 2 <Q_k^-1 A_k, cross_t>, each an inner product of
    flattened D x D blocks, so one plain [T, D^2] x [D^2, K] product per term."""
    d = params.A.shape[-1]
    q_inv = spd_inverse(params.Q)
    flat = lambda a: a.reshape(*a.shape[:-2], d * d)  # noqa: E731
    per_state = lambda blocks, maps: flat(blocks) @ flat(maps).T  # noqa: E731  [T, K]
    first = per_state(cov[0], spd_inverse(params.init_cov))  # [K]
    rest = (
        per_state(cov[1:], q_inv)
        + per_state(cov[:-1], jnp.swapaxes(params.A, -1, -2) @ q_inv @ params.A)
        - 2.0 * per_state(cross, q_inv @ params.A)
    )
    trace = jnp.concatenate([first[None], rest], axis=0)
    return dynamics_log_lik(params, mean) - 0.5 * trace


class LinearGaussianDynamics(ABC):
    """The dynamics part of an :class:`~navsds.models.slds.SLDS`: any per-state linear-Gaussian
    dynamics, whatever its parameterisation. A subclass (a frozen dataclass of hyperparameters)
    writes :meth:`sample` and :meth:`site_values`; the log densities, the statistics and a generic
    :meth:`m_step` come with the protocol.
    """

    @abstractmethod
    def sample(
        self, num_states: int, latent_dim: int
    ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, jax.Array]:
        """Emit the part's sample sites (inside the model's ``dynamics`` scope) and return
        (init_mean [K, D], init_cov [K, D, D], A [K, D, D], b [K, D], Q [K, D, D])."""

    @abstractmethod
    def site_values(self, params: SLDSParams) -> dict[str, jax.Array]:
        """The inverse of :meth:`sample`: the part's sites (short names) whose parameters are
        ``params`` (used to score point estimates and to start fits)."""

    def log_lik(self, params: SLDSParams, x: jax.Array) -> jax.Array:
        """[T, K] :func:`dynamics_log_lik` of one sequence x [T, D]."""
        return dynamics_log_lik(params, x)

    def expected_log_lik(self, params: SLDSParams, mean: jax.Array, cov: jax.Array, cross: jax.Array) -> jax.Array:
        """[T, K] :func:`expected_dynamics_log_lik` of one sequence's q(x) moments."""
        return expected_dynamics_log_lik(params, mean, cov, cross)

    def statistics(self, marginals: jax.Array, mean: jax.Array, cov: jax.Array, cross: jax.Array) -> DynamicsStats:
        """:func:`dynamics_statistics`: what :meth:`m_step` reads from q(z) and q(x)."""
        return dynamics_statistics(marginals, mean, cov, cross)

    def m_step(self, stats: DynamicsStats, params: SLDSParams, lbfgs_steps: int) -> SLDSParams:
        """``params`` with the dynamics raised towards the MAP: ``lbfgs_steps`` L-BFGS steps, from the
        sites of ``params``, on :func:`expected_complete_log_lik` plus the log density of the part's
        own sample sites, over the sites mapped to unconstrained space by numpyro's transforms (each
        site's support). A generalised EM step: it raises the objective, warm-started every sweep.
        The MAP is that of the sites' density (no Jacobian), as the ELBO scores it. Each site's support
        must be fixed by the hyperparameters (not move with another site's value)."""
        k, d = params.A.shape[0], params.A.shape[-1]
        values = self.site_values(params)
        transforms = self._site_transforms(values, k, d)
        total = jnp.maximum(jnp.sum(stats.initial_counts) + jnp.sum(stats.step_counts), 1.0)

        def at(free):
            return log_density_at(self.sample, {n: t(free[n]) for n, t in transforms.items()}, k, d)

        def loss(free):
            (init_mean, init_cov, A, b, Q), log_prior = at(free)
            # scaled per step so that L-BFGS's first step has a sensible length
            return -(expected_complete_log_lik(stats, init_mean, init_cov, A, b, Q) + log_prior) / total

        start = {n: t.inv(jnp.asarray(values[n])) for n, t in transforms.items()}
        # a deep line search: a user's sites can be scaled very differently (a turn rate known to 0.01
        # beside a noise scale known to 10 %), and the first, steepest-descent step of unit length
        # then overshoots the sharp direction by orders of magnitude
        fit = minimize_lbfgs(loss, start, lbfgs_steps, max_backtracks=30, shrink=0.5)
        (init_mean, init_cov, A, b, Q), _ = at(fit.params)
        return params._replace(init_mean=init_mean, init_cov=init_cov, A=A, b=b, Q=Q)

    def _site_transforms(self, values: dict[str, jax.Array], num_states: int, latent_dim: int) -> dict:
        """{site: numpyro's bijection from the reals onto its support} for every sample site of
        :meth:`sample` (read off one trace at ``values``); a site ``site_values`` does not give is an
        error."""
        with numpyro.validation_enabled(False), numpyro.handlers.trace() as tr:
            numpyro.handlers.substitute(numpyro.handlers.seed(self.sample, 0), data=values)(num_states, latent_dim)
        sites = {name: s for name, s in tr.items() if s["type"] == "sample" and not s["is_observed"]}
        missing = sorted(set(sites) - set(values))
        if missing:
            raise ValueError(f"{type(self).__name__}.site_values gives no value for the sample sites {missing}")
        return {name: biject_to(s["fn"].support) for name, s in sites.items()}


@dataclass(frozen=True)
class AffineGaussianDynamics(LinearGaussianDynamics):
    """Per-state affine Gaussian dynamics ``x_t = A_k x_{t-1} + b_k + N(0, Q_k)`` and the initial
    state ``x_0 ~ N(mu0_k, Q0_k)``, with matrix-normal-Wishart priors and a closed-form M-step.

    Prior: ``Q_k^-1 ~ Wishart(dof, scale = (dof noise_var I)^-1)`` (dof pseudo-steps of variance
    ``noise_var``); ``[A_k b_k] | Q_k ~ MN([weight_mean I, 0], Q_k, diag(1/weight_precision,
    1/bias_precision))``. Initial state: ``Q0_k^-1 ~ Wishart(dof, (dof init_var I)^-1)``,
    ``mu0_k | Q0_k ~ N(0, Q0_k / init_precision)``.

    Attributes (units of x, per step): noise_var, dof (default D + 2 when None), weight_mean,
    weight_precision, bias_precision, init_var, init_precision.
    """

    noise_var: float = 0.01
    dof: float | None = None
    weight_mean: float = 1.0
    weight_precision: float = 1.0
    bias_precision: float = 1.0
    init_var: float = 1.0
    init_precision: float = 1e-2

    def __post_init__(self) -> None:
        for name in ("noise_var", "weight_precision", "bias_precision", "init_var", "init_precision"):
            if getattr(self, name) <= 0:
                raise ValueError(f"AffineGaussianDynamics.{name} must be positive, got {getattr(self, name)}")

    def prior_dof(self, latent_dim: int) -> float:
        return float(latent_dim + 2 if self.dof is None else self.dof)

    def weight_prior(self, latent_dim: int) -> tuple[jax.Array, jax.Array]:
        """(M0 [D, D+1], column precision V0^-1 [D+1, D+1]) of the matrix-normal prior on [A b]."""
        d = latent_dim
        m0 = jnp.concatenate([self.weight_mean * jnp.eye(d), jnp.zeros((d, 1))], axis=1)
        v0_inv = jnp.diag(jnp.concatenate([jnp.full(d, self.weight_precision), jnp.array([self.bias_precision])]))
        return m0, v0_inv

    def sample(self, num_states: int, latent_dim: int):
        k, d = num_states, latent_dim
        nu = self.prior_dof(d)
        m0, v0_inv = self.weight_prior(d)
        with numpyro.plate("states", k):
            init_scale = jnp.eye(d) / (nu * self.init_var)
            init_prec = numpyro.sample("init_precision", dist.Wishart(nu, scale_matrix=init_scale))
            init_mean = numpyro.sample(
                "init_mean", dist.MultivariateNormal(jnp.zeros(d), precision_matrix=self.init_precision * init_prec)
            )
            prec = numpyro.sample("precision", dist.Wishart(nu, scale_matrix=jnp.eye(d) / (nu * self.noise_var)))
            Q = spd_inverse(prec)
            weights = numpyro.sample(
                "weights",
                dist.MatrixNormal(m0, jnp.linalg.cholesky(Q), jnp.linalg.cholesky(spd_inverse(v0_inv))),
            )
        return init_mean, spd_inverse(init_prec), weights[..., :d], weights[..., d], Q

    def site_values(self, params: SLDSParams) -> dict[str, jax.Array]:
        return {
            "init_precision": spd_inverse(params.init_cov),
            "init_mean": params.init_mean,
            "precision": spd_inverse(params.Q),
            "weights": jnp.concatenate([params.A, params.b[..., None]], axis=-1),
        }

    def m_step(self, stats: DynamicsStats, params: SLDSParams, lbfgs_steps: int = 0) -> SLDSParams:
        """The MAP of the initial state and the per-state dynamics under the conjugate priors, in
        closed form (``lbfgs_steps`` unused)."""
        d = params.A.shape[-1]
        s = stats.steps
        s_pp, s_xp, s_xx = s[:, : d + 1, : d + 1], s[:, d + 1 :, : d + 1], s[:, d + 1 :, d + 1 :]
        n_k = s[:, d, d]
        m0, v0_inv = self.weight_prior(d)
        nu = self.prior_dof(d)
        psi0 = nu * self.noise_var * jnp.eye(d)
        post_prec = s_pp + v0_inv
        rhs = jnp.swapaxes(s_xp + m0 @ v0_inv, 1, 2)
        weights = cho_solve((jnp.linalg.cholesky(post_prec), True), rhs).swapaxes(1, 2)  # SPD: no pivoted LU
        scatter = psi0 + s_xx + m0 @ v0_inv @ m0.T - weights @ post_prec @ jnp.swapaxes(weights, 1, 2)
        Q = scatter / (nu - d - 1 + (d + 1) + n_k)[:, None, None]
        Q = 0.5 * (Q + jnp.swapaxes(Q, 1, 2))
        A, b = weights[..., :d], weights[..., d]
        # initial state (Normal-Wishart, prior mean 0)
        first = stats.initial
        n0, s0 = first[:, d, d], first[:, :d, d]
        kap = self.init_precision + n0
        init_mean = s0 / kap[:, None]
        init_outer = kap[:, None, None] * outer(init_mean, init_mean)
        init_scatter = nu * self.init_var * jnp.eye(d) + first[:, :d, :d] - init_outer
        init_cov = init_scatter / (nu - d - 1 + 1 + n0)[:, None, None]
        init_cov = 0.5 * (init_cov + jnp.swapaxes(init_cov, 1, 2))
        return params._replace(init_mean=init_mean, init_cov=init_cov, A=A, b=b, Q=Q)


__all__ = [
    "AffineGaussianDynamics",
    "DynamicsStats",
    "LinearGaussianDynamics",
    "dynamics_log_lik",
    "dynamics_statistics",
    "expected_complete_log_lik",
    "expected_dynamics_log_lik",
]
