"""SVI on an :class:`~navsds.models.slds.SLDS` with the discrete states summed out exactly.

numpyro 0.22's ``TraceEnum_ELBO`` cannot sum out a ``scan``-enumerated z (it never eliminates the
Markov time dimension and returns a wrong value; see :mod:`navsds.models.slds`), so the SLDS's own
program cannot be fitted by enumerated SVI. :class:`CollapsedSLDS` is the same joint density written
so that no enumeration is needed: the SLDS's parameter sites (the same names and priors), the
continuous path ``<name>/x`` [B, T, D] of the latent-state model (under a flat base measure: the
collapsed model is for inference, not for sampling; sample from the SLDS itself), and one factor
``<name>/log_lik`` holding log p(x, y | θ) = log Σ_z p(z, x | θ) + log p(y | x, θ), the sum over z
by the forward algorithm (:func:`~navsds.inference.guides.slds.observed_log_likelihood`). For the
observed-state model (the ARHMM) there is no x site and the factor is log p(x | θ).

:func:`chain_guide` is the structured guide the SLDS calls for: a Delta at point parameters (MAP of
θ, numpyro's ``AutoDelta`` written out) and, over the whole path x, a Gaussian Markov chain per sequence
(:class:`~navsds.inference.guides.slds.GaussianChain`: mean [B, T, D] and a block-bidiagonal factor of
its precision, so the chain's correlations between neighbouring steps are kept). Started from an
:class:`~navsds.inference.guides.slds.SLDSGuide` state (its initialisation, or a Laplace-EM fit),
it is fitted by plain ``Trace_ELBO``: every draw of x is scored with z summed out exactly. The
resulting ELBO, E_q(x)[log p(y, x | θ)] + H[q(x)] + log p(θ), bounds the same log p(y, θ) as the
Laplace-EM guide's, and at the same q(x) it is the larger one (z exact instead of mean field; tested).

Padded steps (``mask`` False; trailing padding only, as in :func:`~navsds.models.slds.check_sequences`'s
callers) carry no data: the model puts an N(0, I) ghost on their x, which the guide holds at
exactly N(0, I), independent of the valid steps, so the ghosts cancel in every draw's ELBO.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
import optax
from numpyro import handlers
from numpyro.infer import SVI, Trace_ELBO
from numpyro.infer.svi import SVIRunResult

from navsds.inference.guides.slds import GaussianChain, SLDSState, _mask, observed_log_likelihood
from navsds.inference.lds import BlockCholesky
from navsds.models.slds import SLDS, SLDSParams, check_input_shape, emission_log_lik
from navsds.numerics.constants import LOG_2PI


def _log_likelihood_impl(slds: SLDS, params, obs, mask, inputs, x):
    if x is None:
        return observed_log_likelihood(slds, params, obs, mask, inputs)
    valid = _mask(x, mask)
    w = valid.astype(x.dtype)
    lik = observed_log_likelihood(slds, params, x, valid, inputs)
    emit = jnp.sum(w * jax.vmap(lambda xb, yb: emission_log_lik(params, xb, yb))(x, obs), axis=1)
    ghost = -0.5 * jnp.sum((1.0 - w)[..., None] * (x**2 + LOG_2PI), axis=(1, 2))
    return lik + emit + ghost


_log_likelihood = jax.jit(_log_likelihood_impl, static_argnums=0)


@dataclass(frozen=True)
class CollapsedSLDS:
    """An :class:`SLDS` with z summed out (module docstring). Called as ``model(obs, mask, inputs)``:
    ``obs`` [B, T, N] (the states x for the observed-state model), ``mask`` [B, T] bool or None,
    ``inputs`` [B, T, M] of input-driven transitions or None."""

    slds: SLDS

    def __post_init__(self) -> None:
        if not isinstance(self.slds, SLDS):
            raise ValueError(f"CollapsedSLDS.slds must be an SLDS, got {type(self.slds).__name__}")

    @property
    def name(self) -> str:
        return self.slds.name

    @property
    def x_site(self) -> str:
        """The path's site (latent-state model only)."""
        return f"{self.name}/x"

    def _prior(self) -> SLDSParams:
        with handlers.scope(prefix=self.name, divider="/"):
            return self.slds.sample_params()

    def params(self, values: Mapping[str, jax.Array]) -> SLDSParams:
        """The point parameters of one set of parameter-site values (full site names)."""
        with handlers.block():
            return handlers.substitute(handlers.seed(self._prior, 0), data=dict(values))()

    def log_likelihood(
        self,
        params: SLDSParams,
        obs: jax.Array,
        mask: jax.Array | None = None,
        inputs: jax.Array | None = None,
        x: jax.Array | None = None,
    ) -> jax.Array:
        """[B] log p(x_b, y_b | θ) with z summed out: the latent model's (``obs`` = y [B, T, N], the
        path ``x`` [B, T, D], the ghost N(0, I) of padded steps included), or the observed-state
        model's log p(x_b | θ) (``obs`` = x, no ``x``)."""
        if self.slds.observed_state != (x is None):
            raise ValueError("CollapsedSLDS.log_likelihood: the path x is for the latent-state model, and it needs it")
        # jitted: numpyro runs a model eagerly once to set up SVI and NUTS, and an eager forward
        # algorithm compiles op by op (~20 s on 2 CPU cores); inside another jit this one is inlined
        return _log_likelihood(self.slds, params, obs, mask, inputs, x)

    def __call__(self, obs: jax.Array, mask: jax.Array | None = None, inputs: jax.Array | None = None) -> None:
        m = self.slds
        num_sequences, num_steps = obs.shape[0], obs.shape[1]
        check_input_shape(inputs, m.transitions.input_dim, (num_sequences, num_steps), type(self).__name__)
        p = self._prior()
        log_lik, x = 0.0, None
        if not m.observed_state:
            # a flat base measure for x, written as a standard normal whose density the factor takes
            # back out: numpyro runs a model forward to set a guide up, and a flat site cannot be drawn
            base = dist.Normal(jnp.zeros((num_sequences, num_steps, m.latent_dim)), 1.0).to_event(3)
            x = numpyro.sample(self.x_site, base)
            log_lik = -base.log_prob(x)
        numpyro.factor(f"{self.name}/log_lik", log_lik + jnp.sum(self.log_likelihood(p, obs, mask, inputs, x)))


def _triangular(raw: jax.Array) -> jax.Array:
    """[..., D, D] lower-triangular blocks with a positive diagonal (softplus) from free ``raw`` ones."""
    d = raw.shape[-1]
    diag = jax.nn.softplus(jnp.diagonal(raw, axis1=-2, axis2=-1))
    return jnp.tril(raw, -1) + diag[..., None] * jnp.eye(d, dtype=raw.dtype)


def _untriangular(blocks: jax.Array) -> jax.Array:
    """The free ``raw`` blocks whose :func:`_triangular` is ``blocks`` (inverse softplus on the diagonal)."""
    d = blocks.shape[-1]
    diag = jnp.diagonal(blocks, axis1=-2, axis2=-1)
    return jnp.tril(blocks, -1) + (diag + jnp.log(-jnp.expm1(-diag)))[..., None] * jnp.eye(d, dtype=blocks.dtype)


def _parameter_sites(model: CollapsedSLDS, values: Mapping[str, jax.Array]) -> dict[str, tuple[Any, int]]:
    """{site: (support, event_dim)} of the model's parameter sites, read off an abstract run of its
    prior (``jax.eval_shape``: nothing is computed, so nothing compiles)."""
    sites: dict[str, tuple[Any, int]] = {}

    def record() -> None:
        prior = handlers.trace(handlers.substitute(handlers.seed(model._prior, 0), data=dict(values))).get_trace()
        for name, site in prior.items():
            if site["type"] == "sample" and not site["is_observed"]:
                sites[name] = (site["fn"].support, site["fn"].event_dim)

    jax.eval_shape(record)
    for name, (support, _) in sites.items():
        if any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(support)):
            raise ValueError(f"chain_guide: the support of {name!r} depends on the data; it needs a fixed one")
    return sites


def chain_guide(model: CollapsedSLDS, state: SLDSState, mask: jax.Array | None = None):
    """The structured guide of ``model`` (module docstring), started at ``state`` (an
    :class:`~navsds.inference.guides.slds.SLDSGuide` state of the same data: its point parameters and,
    for the latent model, its q(x)). ``mask`` [B, T]: the data's valid steps (the guide pins the
    padded ones to the N(0, I) ghost). Returns a callable with the model's signature.

    The point parameters are numpyro's ``AutoDelta`` written out (the same ``<site>_auto_loc``
    parameters, constrained to each site's support): the guide keeps no state of its own, so SVI's
    set-up can be compiled (:func:`fit_collapsed_svi`), where an autoguide sets itself up by running
    the model eagerly."""
    m = model.slds
    start = m.site_values(state.params)
    sites = _parameter_sites(model, start)

    def point_parameters() -> None:
        for name, (support, event_dim) in sites.items():
            loc = numpyro.param(f"{name}_auto_loc", start[name], constraint=support, event_dim=event_dim)
            numpyro.sample(name, dist.Delta(loc, event_dim=event_dim))

    if m.observed_state:
        return lambda obs=None, mask=None, inputs=None: point_parameters()
    valid = _mask(state.x_mean, mask)
    eye = jnp.eye(m.latent_dim, dtype=state.x_mean.dtype)
    # a block connects steps t and t+1: it must vanish when either is padding, so ghosts stay independent
    link = (valid[:, 1:] & valid[:, :-1])[..., None, None]
    pad = ~valid[..., None, None]

    def guide(obs=None, mask=None, inputs=None):
        point_parameters()
        mean = numpyro.param(f"{model.x_site}_loc", state.x_mean)
        raw = numpyro.param(f"{model.x_site}_chol_diag", _untriangular(state.x_chol.diag))
        lower = numpyro.param(f"{model.x_site}_chol_lower", state.x_chol.lower)
        factor = BlockCholesky(jnp.where(pad, eye, _triangular(raw)), jnp.where(link, lower, 0.0))
        numpyro.sample(model.x_site, GaussianChain(jnp.where(pad[..., 0], 0.0, mean), factor))

    return guide


def fit_collapsed_svi(
    rng_key: jax.Array,
    model: CollapsedSLDS,
    state: SLDSState,
    obs: jax.Array,
    mask: jax.Array | None = None,
    inputs: jax.Array | None = None,
    num_steps: int = 3000,
    optimizer: optax.GradientTransformation | None = None,
    num_particles: int = 4,
    progress_bar: bool = True,
) -> tuple[SVIRunResult, SVI]:
    """SVI of ``model`` with :func:`chain_guide` started at ``state``: ``num_steps`` steps of
    ``optimizer`` on ``Trace_ELBO(num_particles)``, numpyro's progress bar while it runs. Returns
    numpyro's run result (``params``, ``losses`` = -ELBO per step) and the SVI object
    (``svi.evaluate``, ``svi.guide``).

    The default optimiser is Adam with a step decaying exponentially from 0.02 to 0.0005 over the run:
    on a two-state rSLDS (12 sequences x 30 steps, from the Laplace-EM initialisation) a constant 0.01
    stalled 0.07 nats per step below 20 Laplace-EM sweeps after 4000 steps (gradient noise: a
    constant 0.03 stalled lower still), the decaying step with 4 particles passed them after 3000."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    if num_particles < 1:
        raise ValueError(f"num_particles must be >= 1, got {num_particles}")
    if optimizer is None:
        optimizer = optax.adam(optax.exponential_decay(0.02, num_steps, 0.025))
    elbo = Trace_ELBO(num_particles=num_particles, vectorize_particles=True)
    svi = SVI(model, chain_guide(model, state, mask), optimizer, elbo)
    # one compiled program: run eagerly (as svi.run does), the set-up's one pass through the model and
    # the guide compiles every operation on its own (~17 s of a 25 s set-up on 2 CPU cores)
    start = jax.jit(svi.init)(rng_key, obs, mask, inputs)
    result = svi.run(rng_key, num_steps, obs, mask, inputs, progress_bar=progress_bar, init_state=start)
    return result, svi


__all__ = ["CollapsedSLDS", "chain_guide", "fit_collapsed_svi"]
