"""Gaussian mixtures over whole future trajectories, the paper's GMM baseline: each trajectory is one
flat vector of future positions in its own frame (:func:`flatten_future`), a component a Gaussian
over whole futures (discrete intents: straight, turn, stop), conjugate priors so the CAVI guide is
closed form. The model, its priors and sites: :doc:`/models/mixtures`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro import handlers

from navsds.models.trajectory_mixture import TrajectoryMixture

Covariance = Literal["full", "diag"]


class GMMPrior(NamedTuple):
    """Conjugate prior hyperparameters of a K-component GMM over D-dimensional vectors.

    Full covariance: precision ``Λ_k ~ Wishart(dof, W_0)`` with ``W_0^-1 = scale_inv`` (so
    ``E[Λ_k] = dof W_0`` and the prior mean of the covariance is ``scale_inv / (dof - D - 1)``), mean
    ``μ_k | Λ_k ~ N(mean, (kappa Λ_k)^-1)``. Diagonal: per dimension ``λ_kd ~ Gamma(dof / 2, rate =
    scale_inv_d / 2)`` (the 1-D Wishart), mean as above with ``λ_kd``. Weights ``~ Dirichlet(concentration)``.
    The prior is kept as ``W_0^-1`` (a scatter matrix) so that no step of a fit inverts a matrix.

    Attributes:
        concentration: [K] Dirichlet concentration.
        mean: [D] prior mean of the component means.
        kappa: scalar, prior precision scale of the means (pseudo-observations).
        dof: scalar, Wishart degrees of freedom (> D - 1 for full covariance).
        scale_inv: [D, D] the inverse Wishart scale ``W_0^-1`` (full) or [D] its diagonal (diag).
    """

    concentration: jax.Array
    mean: jax.Array
    kappa: jax.Array
    dof: jax.Array
    scale_inv: jax.Array


#: Defaults of :func:`empirical_prior` per covariance type: (pseudo-observations, fraction of the data
#: covariance that is the prior mean of a component covariance), chosen on held-out log-likelihood of
#: synthetic vehicle futures (bench/README.md). Full covariance needs a firm prior (D^2 / 2 parameters
#: per component from a few tens of trajectories); a diagonal one needs only a floor, like sklearn's
#: reg_covar.
PRIOR_DEFAULTS: dict[str, tuple[float, float]] = {"full": (10.0, 1.0), "diag": (1.0, 1e-6)}


def empirical_prior(
    data: jax.Array,
    num_components: int,
    covariance: Covariance = "full",
    concentration: float = 1.0,
    kappa: float = 1e-2,
    pseudo_counts: float | None = None,
    covariance_fraction: float | None = None,
    mask: jax.Array | None = None,
) -> GMMPrior:
    """A conjugate prior centred on the data: component means around the data mean (``kappa``
    pseudo-observations), and component covariances whose prior mean is ``covariance_fraction``
    times the data covariance, worth ``pseudo_counts`` observations (Wishart dof = D + 1 +
    pseudo_counts; per dimension, Gamma shape (2 + pseudo_counts) / 2). The data covariance is floored
    at 1e-6 of its mean variance (100 machine epsilons in float32), so a constant dimension stays regular. Defaults:
    :data:`PRIOR_DEFAULTS`.

    Args:
        data: [N, D] flattened trajectories.
        mask: [N] bool, the trajectories to use (default all).
    """
    if covariance not in PRIOR_DEFAULTS:
        raise ValueError(f"covariance must be 'full' or 'diag', got {covariance!r}")
    m_default, c_default = PRIOR_DEFAULTS[covariance]
    m = m_default if pseudo_counts is None else pseudo_counts
    c = c_default if covariance_fraction is None else covariance_fraction
    if not (m > 0 and c > 0):
        raise ValueError(f"pseudo_counts and covariance_fraction must be positive, got {m}, {c}")
    data = jnp.asarray(data)
    n, d = data.shape
    w = jnp.ones(n) if mask is None else jnp.asarray(mask, data.dtype)
    total = jnp.sum(w)
    mean = jnp.sum(w[:, None] * data, 0) / total
    centred = (data - mean) * jnp.sqrt(w)[:, None]
    # The floor keeps W_0^-1 well conditioned for the working precision (float32 needs more room).
    floor = max(1e-6, 100.0 * float(jnp.finfo(data.dtype).eps))
    if covariance == "full":
        cov = centred.T @ centred / total
        cov = cov + (floor * jnp.trace(cov) / d + jnp.finfo(data.dtype).tiny) * jnp.eye(d)
        dof = d + 1.0 + m
        scale_inv = m * c * cov
    else:
        var = jnp.sum(centred**2, 0) / total
        var = var + floor * jnp.mean(var) + jnp.finfo(data.dtype).tiny
        dof = 2.0 + m
        scale_inv = m * c * var
    return GMMPrior(
        concentration=jnp.full(num_components, concentration, data.dtype),
        mean=mean,
        kappa=jnp.asarray(kappa, data.dtype),
        dof=jnp.asarray(dof, data.dtype),
        scale_inv=scale_inv,
    )


def flatten_future(positions: jax.Array, velocities: jax.Array | None = None, start: int = 1) -> jax.Array:
    """Trajectories as the flat vectors the mixtures model: [N, H * F] from positions [N, T, 2]
    (and velocities [N, T, 2]) in each agent's own frame, steps ``start:`` (H = T - start; step 0 of
    an egocentric track is the origin, so it carries no information), F = 2 or 4 per step."""
    parts = [positions[:, start:]] if velocities is None else [positions[:, start:], velocities[:, start:]]
    steps = jnp.concatenate(parts, axis=-1)
    return steps.reshape(steps.shape[0], -1)


def check_trajectories(data: jax.Array, mask: jax.Array | None, num_components: int, name: str) -> None:
    """Clear errors for input a mixture cannot be fitted to (host-side check, outside jit)."""
    data = np.asarray(data)
    if data.ndim != 2:
        raise ValueError(f"{name}: data must be [trajectories, features], got shape {data.shape}")
    rows = np.ones(data.shape[0], bool) if mask is None else np.asarray(mask, bool)
    if rows.shape != (data.shape[0],):
        raise ValueError(f"{name}: mask must be [{data.shape[0]}], got shape {rows.shape}")
    bad = ~np.isfinite(data[rows])
    if bad.any():
        i = int(np.flatnonzero(rows)[np.flatnonzero(bad.any(1))[0]])
        raise ValueError(f"{name}: data has a non-finite value in trajectory {i} (mask it or clean it)")
    used = int(rows.sum())
    if used == 0:
        raise ValueError(f"{name}: every trajectory is masked out; nothing to fit")
    if num_components > used:
        raise ValueError(f"{name}: {num_components} components but only {used} unmasked trajectories")


@dataclass(frozen=True)
class GMM:
    """K-component Gaussian mixture over flattened trajectories ``data [N, D]``.

    Sample sites (under the ``name`` scope): ``weights`` [K], ``precision`` [K, D, D] (full) or
    [K, D] (diag), ``mean`` [K, D], and per trajectory ``component`` (enumerated) and ``obs``.

    Attributes:
        prior: the conjugate prior (see :func:`empirical_prior`).
        covariance: "full" or "diag".
        name: scope prefix of the sites, so two mixtures can live in one composite.
    """

    prior: GMMPrior
    covariance: Covariance = "full"
    name: str = "gmm"

    def __post_init__(self) -> None:
        if self.covariance not in ("full", "diag"):
            raise ValueError(f"covariance must be 'full' or 'diag', got {self.covariance!r}")
        d = self.prior.mean.shape[-1]
        expected = (d, d) if self.covariance == "full" else (d,)
        if self.prior.scale_inv.shape != expected:
            raise ValueError(f"prior.scale_inv has shape {self.prior.scale_inv.shape}, expected {expected}")

    @property
    def num_components(self) -> int:
        return self.prior.concentration.shape[0]

    @property
    def dim(self) -> int:
        return self.prior.mean.shape[0]

    def __call__(self, data: jax.Array | None = None, mask: jax.Array | None = None, num: int | None = None):
        """The generative model. ``data`` [N, D] observed (or None with ``num`` to sample);
        ``mask`` [N] bool leaves trajectories out of the likelihood (padding)."""
        p = self.prior
        n = data.shape[0] if data is not None else num
        if n is None:
            raise ValueError("GMM needs data or num")
        with handlers.scope(prefix=self.name, divider="/"):
            weights = numpyro.sample("weights", dist.Dirichlet(p.concentration))
            with numpyro.plate("components", self.num_components):
                if self.covariance == "full":
                    precision = numpyro.sample("precision", dist.Wishart(p.dof, rate_matrix=p.scale_inv))
                    mean = numpyro.sample("mean", dist.MultivariateNormal(p.mean, precision_matrix=p.kappa * precision))
                else:
                    precision = numpyro.sample("precision", dist.Gamma(0.5 * p.dof, 0.5 * p.scale_inv).to_event(1))
                    mean = numpyro.sample("mean", dist.Normal(p.mean, jax.lax.rsqrt(p.kappa * precision)).to_event(1))
            with numpyro.plate("trajectories", n), handlers.mask(mask=True if mask is None else mask):
                z = numpyro.sample("component", dist.Categorical(weights), infer={"enumerate": "parallel"})
                numpyro.sample("obs", component_distribution(mean[z], precision[z], self.covariance), obs=data)


def component_distribution(mean: jax.Array, precision: jax.Array, covariance: Covariance) -> dist.Distribution:
    """The Gaussian of a component with ``mean`` [..., D] and ``precision`` [..., D, D] or [..., D]."""
    if covariance == "full":
        return dist.MultivariateNormal(mean, precision_matrix=precision)
    return dist.Normal(mean, jax.lax.rsqrt(precision)).to_event(1)


class MixtureParams(NamedTuple):
    """Point parameters of a Gaussian mixture over D-dimensional trajectories.

    Attributes:
        log_weights: [K] (or [N, K] when conditional) log mixing weights, normalised.
        means: [K, D] (or [N, K, D]).
        covariances: [K, D, D] full or [K, D] diagonal (or with a leading [N]).
        scale_tril: the lower Cholesky factors of full ``covariances`` where the fit has them
            (densities then use them rather than factorising again), or None.
    """

    log_weights: jax.Array
    means: jax.Array
    covariances: jax.Array
    scale_tril: jax.Array | None = None


def mixture_log_likelihood(params: MixtureParams, data: jax.Array) -> jax.Array:
    """[N] log density of each trajectory ``data`` [N, D] under the mixture (log-sum-exp over K)."""
    full = params.covariances.ndim == params.means.ndim + 1
    means = params.means
    if full:
        chol = jnp.linalg.cholesky(params.covariances) if params.scale_tril is None else params.scale_tril
        comp = dist.MultivariateNormal(means, scale_tril=chol)
    else:
        comp = dist.Normal(means, jnp.sqrt(params.covariances)).to_event(1)
    log_comp = comp.log_prob(data[:, None, :])  # [N, K]
    return jax.nn.logsumexp(log_comp + params.log_weights, axis=-1)


def step_mixture(params: MixtureParams, steps: int, step_dim: int = 2) -> TrajectoryMixture:
    """The per-step predictive of a trajectory mixture: at each of ``steps`` future steps, the mixture
    of the components' marginals over that step's first two features (the position).

    The flattened layout is ``[step, feature]`` with ``step_dim`` features per step (2 for positions,
    4 for positions and velocities). Weights are the trajectory-level weights, the same at every step.
    Shapes follow ``params``: [K, ...] gives [H, K, ...], [N, K, ...] gives [N, H, K, ...].
    """
    lead = params.means.shape[:-1]  # (..., K)
    means = params.means.reshape(*lead, steps, step_dim)[..., :2]  # [..., K, H, 2]
    if params.covariances.ndim == params.means.ndim + 1:
        cov = params.covariances.reshape(*lead, steps, step_dim, steps, step_dim)
        blocks = jnp.diagonal(cov, axis1=-4, axis2=-2)  # [..., K, F, F, H]
        covs = jnp.moveaxis(blocks, -1, -3)[..., :2, :2]  # [..., K, H, 2, 2]
    else:
        var = params.covariances.reshape(*lead, steps, step_dim)[..., :2]
        covs = var[..., None] * jnp.eye(2)
    weights = jnp.exp(params.log_weights)[..., None, :]  # [..., 1, K]
    weights = jnp.broadcast_to(weights, (*weights.shape[:-2], steps, weights.shape[-1]))
    return TrajectoryMixture(
        weights=weights,
        means=jnp.swapaxes(means, -3, -2),  # [..., H, K, 2]
        covariances=jnp.swapaxes(covs, -4, -3),  # [..., H, K, 2, 2]
    )
