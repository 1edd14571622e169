"""The conditional GMM (the paper's cGMM): a fitted trajectory GMM whose mixing logits, component
means and log standard deviations shift with linear functions of the agent's standardised
initial-state features (equations and sites: :doc:`/models/mixtures`). The features themselves are
a data transform, :mod:`navsds.datasets.pose_features`."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro import handlers

from navsds.models.mixtures import MixtureParams
from navsds.numerics.tracing import is_concrete

# --- feature standardisation ------------------------------------------------------------------------


class FeatureScaling(NamedTuple):
    """Per-feature standardisation, fitted on the training features.

    Attributes:
        mean: [F].
        std: [F]; a constant feature gets 1 (it is centred to 0 and carries nothing).
    """

    mean: np.ndarray
    std: np.ndarray

    def apply(self, features: np.ndarray) -> np.ndarray:
        """[N, F] standardised with these (train) statistics."""
        features = np.asarray(features, dtype=np.float64)
        if features.ndim != 2 or features.shape[1] != self.mean.shape[0]:
            raise ValueError(f"features must be [N, {self.mean.shape[0]}], got shape {features.shape}")
        return (features - self.mean) / self.std


def standardise(features: np.ndarray, scaling: FeatureScaling | None = None) -> tuple[np.ndarray, FeatureScaling]:
    """Standardised features [N, F] and the scaling used: fitted here when ``scaling`` is None
    (training features), else applied as given (test features use the train statistics)."""
    features = np.asarray(features, dtype=np.float64)
    if scaling is None:
        if features.ndim != 2 or features.shape[0] < 2:
            raise ValueError(f"features must be [N >= 2, F] to fit a scaling, got shape {features.shape}")
        if not np.isfinite(features).all():
            raise ValueError("features: non-finite value; cannot fit a scaling")
        std = features.std(0)
        # relative floor: a column constant up to rounding would otherwise blow up to noise
        constant = std <= 1e-12 * np.maximum(np.abs(features).max(0), 1.0)
        scaling = FeatureScaling(features.mean(0), np.where(constant, 1.0, std))
    return scaling.apply(features), scaling


# --- the model ---------------------------------------------------------------------------------------


class LinearWeights(NamedTuple):
    """The cGMM's linear layers (optionally with leading sample axes [S, ...]).

    Attributes:
        logits: [F, K] added to the base log weights.
        means: [F, K, D] mean residual per unit feature, in units of the base standard deviation.
        log_stds: [F, K, D] added to the base log standard deviations.
    """

    logits: jax.Array
    means: jax.Array
    log_stds: jax.Array


@dataclass(frozen=True)
class ConditionalGMM:
    """The conditional GMM over flattened trajectories ``data`` [N, D] given standardised features
    [N, F]: for agent n and component k, ``logits_nk = log π_k + f_n · A[:, k]``,
    ``mean_nkd = μ_kd + σ_kd (f_n · B[:, k, d])``, ``log σ_nkd = log σ_kd + f_n · C[:, k, d]``,
    ``x_n | z_n = k ~ Normal(mean_nk, σ_nk)`` (diagonal). The mean residual is in units of the base
    standard deviation, so one prior scale means the same for every dimension. With all weights
    zero it is exactly its base mixture.

    Sample sites (under the ``name`` scope): ``logit_weights`` [F, K], ``mean_weights`` [F, K, D],
    ``log_std_weights`` [F, K, D], and per trajectory ``component`` (enumerated) and ``obs``.

    Attributes:
        base: the fitted mixture (e.g. ``GMMGuide.mixture_params(state)``): log weights [K], means
            [K, D], covariances [K, D] (diagonal) or [K, D, D] (full: reduced to its diagonal here,
            since the cGMM's log standard deviations are per dimension). Stored normalised and diagonal.
        num_features: F.
        prior_scale: standard deviation of the Normal prior of every linear weight (all in units of
            one feature standard deviation: logits in nats, log-stds in log units, mean residuals in
            base standard deviations).
        name: scope prefix of the sites.
    """

    base: MixtureParams
    num_features: int
    prior_scale: float = 1.0
    name: str = "cgmm"

    def __post_init__(self) -> None:
        base = self.base
        log_w, means, cov = jnp.asarray(base.log_weights), jnp.asarray(base.means), jnp.asarray(base.covariances)
        if means.ndim != 2:
            raise ValueError(f"base.means must be [K, D] (an unconditional mixture), got shape {means.shape}")
        k, d = means.shape
        if log_w.shape != (k,):
            raise ValueError(f"base.log_weights must be [{k}], got shape {log_w.shape}")
        if cov.shape == (k, d, d):
            cov = jnp.diagonal(cov, axis1=-2, axis2=-1)
        elif cov.shape != (k, d):
            raise ValueError(f"base.covariances must be [{k}, {d}] or [{k}, {d}, {d}], got shape {cov.shape}")
        if is_concrete(cov) and not (np.all(np.isfinite(np.asarray(means))) and np.all(np.asarray(cov) > 0)):
            raise ValueError("base: means must be finite and variances positive")
        if not (isinstance(self.num_features, int | np.integer) and self.num_features >= 1):
            raise ValueError(f"num_features must be a positive integer, got {self.num_features!r}")
        if not self.prior_scale > 0:
            raise ValueError(f"prior_scale must be positive, got {self.prior_scale}")
        # the base is stored normalised so that zero weights reproduce it to rounding
        object.__setattr__(self, "base", MixtureParams(jax.nn.log_softmax(log_w), means, cov))

    @property
    def num_components(self) -> int:
        return self.base.means.shape[0]

    @property
    def dim(self) -> int:
        return self.base.means.shape[1]

    def site(self, short: str) -> str:
        """The full name of a site, e.g. ``site("component") == "cgmm/component"``."""
        return f"{self.name}/{short}"

    def zero_weights(self) -> LinearWeights:
        """All-zero linear layers: the cGMM is then its base mixture."""
        f, k, d = self.num_features, self.num_components, self.dim
        dtype = self.base.means.dtype
        return LinearWeights(jnp.zeros((f, k), dtype), jnp.zeros((f, k, d), dtype), jnp.zeros((f, k, d), dtype))

    def params(self, weights: LinearWeights, features: jax.Array) -> MixtureParams:
        """The per-agent mixture: log weights [N, K], means [N, K, D], variances [N, K, D] — the
        format of :func:`~navsds.models.mixtures.mixture_log_likelihood` and
        :func:`~navsds.models.mixtures.step_mixture` with a leading agent axis."""
        base = self.base
        log_std = 0.5 * jnp.log(base.covariances)  # [K, D]
        logits = base.log_weights + features @ weights.logits  # [N, K]
        means = base.means + jnp.exp(log_std) * jnp.einsum("nf,fkd->nkd", features, weights.means)
        log_std_n = log_std + jnp.einsum("nf,fkd->nkd", features, weights.log_stds)
        return MixtureParams(jax.nn.log_softmax(logits, axis=-1), means, jnp.exp(2.0 * log_std_n))

    def posterior_params(self, weights: LinearWeights, features: jax.Array) -> MixtureParams:
        """The posterior predictive of weight samples (leading axis [S]) as one mixture per agent:
        the S per-sample mixtures pooled with weight 1/S each, [N, S * K, ...] — what an AutoNormal
        (or any sampling) guide predicts, where :meth:`params` at the median is the plug-in."""
        per = jax.vmap(lambda w: self.params(w, features))(weights)  # [S, N, K, ...]
        s = per.log_weights.shape[0]

        def pool(x: jax.Array) -> jax.Array:
            x = jnp.moveaxis(x, 0, 1)  # [N, S, K, ...]
            return x.reshape(x.shape[0], -1, *x.shape[3:])

        return MixtureParams(pool(per.log_weights) - jnp.log(s), pool(per.means), pool(per.covariances))

    def weights_from_sites(self, sites: Mapping[str, jax.Array]) -> LinearWeights:
        """The linear layers from a dict of site values (an AutoDelta's median, posterior samples)."""
        return LinearWeights(sites[self.site("logit_weights")], sites[self.site("mean_weights")],
                             sites[self.site("log_std_weights")])

    def site_values(self, weights: LinearWeights) -> dict[str, jax.Array]:
        """Inverse of :meth:`weights_from_sites` (e.g. to start an autoguide there)."""
        return {self.site("logit_weights"): weights.logits, self.site("mean_weights"): weights.means,
                self.site("log_std_weights"): weights.log_stds}

    def check_input(self, features: jax.Array, data: jax.Array | None = None, mask: jax.Array | None = None) -> None:
        """Clear errors, naming the argument: shapes always; non-finite values in unmasked rows
        where the arrays are concrete (under ``jit`` only the shapes can be checked)."""
        name = type(self).__name__
        if jnp.ndim(features) != 2:
            raise ValueError(f"{name}: features must be [N, {self.num_features}], got shape {jnp.shape(features)}")
        n, f = features.shape
        if f != self.num_features:
            raise ValueError(f"{name}: features have {f} columns, the model was built for {self.num_features}")
        if data is not None:
            if jnp.ndim(data) != 2 or data.shape[1] != self.dim:
                raise ValueError(f"{name}: data must be [N, {self.dim}], got shape {jnp.shape(data)}")
            if data.shape[0] != n:
                raise ValueError(f"{name}: features have {n} rows but data has {data.shape[0]}")
        if mask is not None and jnp.shape(mask) != (n,):
            raise ValueError(f"{name}: mask must be [{n}], got shape {jnp.shape(mask)}")
        rows = np.ones(n, bool) if mask is None or not is_concrete(mask) else np.asarray(mask, bool)
        for arg, value in (("features", features), ("data", data)):
            if value is not None and is_concrete(value):
                bad = ~np.isfinite(np.asarray(value)[rows]).all(1)
                if bad.any():
                    i = int(np.flatnonzero(rows)[np.flatnonzero(bad)[0]])
                    raise ValueError(f"{name}: {arg} has a non-finite value in trajectory {i} (mask it or clean it)")

    def __call__(self, features: jax.Array, data: jax.Array | None = None, mask: jax.Array | None = None) -> None:
        """The generative model: ``features`` [N, F] standardised, ``data`` [N, D] observed (None
        to sample), ``mask`` [N] bool leaves trajectories out of the likelihood (padding)."""
        self.check_input(features, data, mask)
        n = features.shape[0]
        f, k, d = self.num_features, self.num_components, self.dim
        s = self.prior_scale
        if mask is not None:
            # padded rows may hold anything; zeroing them keeps NaN out of the masked-out terms and
            # their gradients (a masked log-density is multiplied out, a NaN gradient is not)
            features = jnp.where(mask[:, None], features, 0.0)
            data = None if data is None else jnp.where(mask[:, None], data, self.base.means[0])
        with handlers.scope(prefix=self.name, divider="/"):
            weights = LinearWeights(
                numpyro.sample("logit_weights", dist.Normal(0.0, s).expand([f, k]).to_event(2)),
                numpyro.sample("mean_weights", dist.Normal(0.0, s).expand([f, k, d]).to_event(3)),
                numpyro.sample("log_std_weights", dist.Normal(0.0, s).expand([f, k, d]).to_event(3)),
            )
            params = self.params(weights, features)
            with numpyro.plate("trajectories", n), handlers.mask(mask=True if mask is None else mask):
                z = numpyro.sample("component", dist.Categorical(logits=params.log_weights),
                                   infer={"enumerate": "parallel"})
                # z is [N] when sampled and [K, 1] when enumerated: both broadcast against [N]
                rows = jnp.arange(n)
                numpyro.sample("obs", dist.Normal(params.means[rows, z], jnp.sqrt(params.covariances[rows, z]))
                               .to_event(1), obs=data)
