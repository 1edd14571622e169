"""SVI on an :class:`~navsds.models.slds.SLDS` with the discrete states summed out exactly: the
forward algorithm's log likelihood of the observed-state model (:func:`observed_log_likelihood`),
the same joint as a model without enumeration (:class:`CollapsedSLDS`; the ARHMM
:class:`MarginalARHMM`), and a structured guide for it (:func:`chain_guide`, :func:`fit_collapsed_svi`).

Why not numpyro's enumeration: 0.22's ``TraceEnum_ELBO`` never eliminates the Markov time dimension
of a ``scan``-enumerated site and returns a wrong value (:doc:`/models/slds`), so the SLDS's own
program cannot be fitted by enumerated SVI. The collapsed model keeps the SLDS's parameter sites
(names and priors), the latent path ``<name>/x`` [B, T, D] under a flat base measure (it is for
inference, not for sampling), and one factor ``<name>/log_lik`` = log p(x, y | θ), z summed out by
the forward algorithm. Padded steps (trailing padding only) carry an N(0, I) ghost on x, which the
guide holds at exactly N(0, I), so the ghosts cancel in every draw's ELBO.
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

from navsds.inference.guides.laplace_em import SLDSState, _clean_inputs, _mask
from navsds.inference.hmm import forward_filter
from navsds.inference.lds import BlockCholesky, GaussianChain
from navsds.models.slds import SLDS, check_input_shape
from navsds.models.slds_params import SLDSParams
from navsds.numerics.constants import LOG_2PI


def observed_log_likelihood(
    model: SLDS, params: SLDSParams, x: jax.Array, mask: jax.Array | None = None, inputs: jax.Array | None = None
) -> jax.Array:
    """[B] exact log p(x | params) of the observed-state variant (recurrent ARHMM), z summed out by
    the forward algorithm; ``x`` [B, T, D], ``mask`` [B, T], ``inputs`` [B, T, M] (input-driven
    transitions only)."""
    valid = _mask(x, mask)
    u = _clean_inputs(inputs, valid)

    def one(xb, v, ub):
        lik = jnp.where(v[:, None], model.dynamics.log_lik(params, xb), 0.0)
        return forward_filter(params.log_init, model.transitions.log_probs(params, xb, ub), lik, v)[0]

    return jax.vmap(one)(x, valid, u)


def _log_likelihood_impl(slds: SLDS, params, obs, mask, inputs, x):
    if x is None:
        return observed_log_likelihood(slds, params, obs, mask, inputs)
    valid = _mask(x, mask)
    w = valid.astype(x.dtype)
    lik = observed_log_likelihood(slds, params, x, valid, inputs)
    emit = jnp.sum(w * jax.vmap(lambda xb, yb: slds.emissions.log_lik(params, xb, yb))(x, obs), axis=1)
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
        # algorithm compiles op by op (tens of seconds); inside another jit this one is inlined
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


@dataclass(frozen=True)
class MarginalARHMM(CollapsedSLDS):
    """The observed-state SLDS ``slds`` with z summed out (a :class:`CollapsedSLDS` of an ARHMM): its
    parameter sites (the SLDS's own names and priors), then one factor ``<name>/log_lik`` =
    Σ_b log p(x_b | θ) by the forward algorithm. Its log joint equals the SLDS's log p(x, θ) with z
    enumerated, so every algorithm (SVI's ``Trace_ELBO``, NUTS, MAP-EM) scores the same number.

    Called as ``model(obs, mask)``: ``obs`` [B, T, D] the states, ``mask`` [B, T] bool (True = valid;
    trailing padding only) or None.
    """

    def __post_init__(self) -> None:
        if not isinstance(self.slds, SLDS) or not self.slds.observed_state:
            raise ValueError("slds must be an observed-state SLDS (emissions=None): the ARHMM over the measured state")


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
    :class:`~navsds.inference.guides.laplace_em.SLDSGuide` state of the same data: its point parameters and,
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
    a constant step stalls below Laplace-EM's fit on gradient noise, the decaying one with 4
    particles passes it (bench/README.md)."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    if num_particles < 1:
        raise ValueError(f"num_particles must be >= 1, got {num_particles}")
    if optimizer is None:
        optimizer = optax.adam(optax.exponential_decay(0.02, num_steps, 0.025))
    elbo = Trace_ELBO(num_particles=num_particles, vectorize_particles=True)
    svi = SVI(model, chain_guide(model, state, mask), optimizer, elbo)
    # one compiled program: run eagerly (as svi.run does), the set-up's one pass through the model and
    # the guide compiles every operation on its own, most of the set-up's time
    start = jax.jit(svi.init)(rng_key, obs, mask, inputs)
    result = svi.run(rng_key, num_steps, obs, mask, inputs, progress_bar=progress_bar, init_state=start)
    return result, svi


__all__ = ["CollapsedSLDS", "MarginalARHMM", "chain_guide", "fit_collapsed_svi", "observed_log_likelihood"]
