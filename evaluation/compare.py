"""Comparing inference algorithms on one model and one data set (issue 8).

:func:`run_comparison` fits the same model with several algorithms — the hand-written CAVI guide,
MAP-EM, numpyro SVI with AutoDelta / AutoNormal / AutoLowRankMultivariateNormal, NUTS with the
discrete sites summed out — and scores every fit the same way:

- ``loss_own``: the algorithm's own final objective (CAVI: the closed-form -ELBO; MAP-EM and
  AutoDelta: -log p(data, θ̂); SVI: the mean of the last steps' one-particle losses).
- ``neg_elbo_mc`` (± ``neg_elbo_mc_se``): numpyro's Monte-Carlo -ELBO of the fitted variational
  family against the *same* model — CAVI through ``guide.bind(state)`` and ``Trace_ELBO`` (its
  q(component) sampled), SVI through the ELBO it was trained with (``TraceEnum_ELBO``: q(component |
  θ) is then the exact conditional). Both are -E_q[log p(data, z, θ) - log q(z, θ)] of one model, so
  the numbers compare; for point estimates it is -log p(data, θ̂) (no entropy, not a bound).
- ``log_evidence_is``: the importance-sampling estimate log mean_s p(data, θ_s) / q(θ_s) from the
  posterior draws (components summed out), with ``psis_khat``, arviz's Pareto-k of those weights
  (k > 0.7: the estimate, and q as a posterior, are unreliable).
- ``heldout_ll``: the posterior predictive log density per held-out item,
  mean_n log mean_s p(x_n | θ_s) (for a point estimate, the plug-in density).
- the task metric of the model (for the trajectory mixtures: ADE, the mixture-weighted
  displacement error of the per-step component means against the held-out futures, averaged over
  steps and agents, with every posterior draw's mixture pooled), or one passed in.
- ``elpd_loo`` / ``loo_khat_max``: PSIS-LOO (``az.loo``) for MCMC; for VI draws the
  approximate-posterior PSIS-LOO (``az.loo_approximate_posterior``), both from the pointwise
  log-likelihood of each training item with the components summed out.
- ``rhat_max`` / ``ess_bulk_min``: arviz r-hat and bulk ESS over every parameter (MCMC only).
- ``compile_s`` apart from ``run_s``: VI's jitted functions are compiled ahead of time
  (``jax.jit(f).lower(...).compile()``) and timed on their own (with SVI's one-off ``svi.init``
  tracing); NUTS compiles inside :meth:`~numpyro.infer.MCMC.run`, so its compile time is what JAX
  reports (``jax.monitoring``) tracing, lowering and compiling during the run, and run time the rest
  (chains run with chain_method "sequential").
- ``-ELBO`` traces against iterations and wall-clock time: VI runs in chunks of compiled
  ``lax.scan`` steps, and the clock is read between chunks only (no Python loop per step).

A model enters through the registry :data:`MODELS` (``name -> builder(train, test, **options) ->``
:class:`ModelSpec`): the numpyro model, its data as arguments, its discrete sites, a pointwise
log-likelihood, the algorithms it supports and, optionally, a CAVI guide, initial values and a task
metric. ``gmm`` and ``cgmm`` are registered here; ``rslds`` and ``slots`` in their own modules
(``MODEL_MODULES``, imported on first use); users add theirs with :func:`register_model`.

numpyro / funsor / arviz limitations worked around here, each where it bites:

- ``TraceEnum_ELBO`` does not support AutoContinuous guides (AutoLowRankMultivariateNormal; numpyro
  #1713, documented in #1796), and its funsor contraction mis-shapes a plate of size 1 (numpyro
  #1448: a GMM with K = 1). There SVI maximises ``Trace_ELBO`` of the *collapsed* model
  (:func:`collapsed_model`): the continuous sites as improper sites with the model's supports, plus
  one factor log p(data, θ) with the discrete sites summed out — the same objective TraceEnum_ELBO
  computes for a guide over the continuous sites.
- numpyro's funsor log density (NUTS with enumeration, and the log joint here) names plate
  dimensions by the plate's own name, while ``handlers.scope`` prefixes the plate frames of each
  site (``gmm/components``), so the plates are never contracted ("Expected the joint log density is
  a scalar"). ``_UnscopedPlates`` strips the prefixes from the frames again.
- arviz: ``az.from_numpyro`` passes the scoped site names through, and a DataTree rejects the "/" in
  them, so draws are converted with ``az.from_dict`` under names with "." (``gmm.mean``); and arviz
  is imported after numpyro (see the import).
"""

from __future__ import annotations

import csv
import importlib
import math
import os
import time
import warnings
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import numpyro.distributions as dist
import optax
from numpyro import handlers
from numpyro.contrib.funsor import config_enumerate, enum
from numpyro.contrib.funsor import log_density as enum_log_density
from numpyro.contrib.funsor.enum_messenger import plate as _funsor_plate
from numpyro.infer import MCMC, NUTS, SVI, Trace_ELBO, TraceEnum_ELBO
from numpyro.infer.initialization import init_to_median, init_to_value
from numpyro.infer.util import log_density
from numpyro.primitives import _PYRO_STACK, CondIndepStackFrame, Messenger, factor, plate, sample
from scipy.special import logsumexp

from navsds.inference.cavi import CAVI
from navsds.inference.guides.gmm import GMMGuide
from navsds.inference.svi import GuideKind, auto_guide
from navsds.models.conditional import ConditionalGMM
from navsds.models.mixtures import GMM, GMMPrior, component_distribution, empirical_prior, mixture_log_likelihood

# isort: split
# arviz after numpyro: arviz_base registers numpyro as a lazy module (lazy_loader), and a numpyro
# first imported after that lacks numpyro.distributions.distribution, so numpyro.factor fails
import arviz as az
import matplotlib.pyplot as plt
from matplotlib.ticker import NullFormatter

Method = Literal["cavi", "map_em", "svi", "nuts"]

#: Table columns, in order (the task metric's column is named by the model, see :attr:`ModelSpec.task_metric_name`).
COLUMNS = (
    "algorithm",
    "method",
    "objective",
    "seed",
    "status",
    "iterations",
    "compile_s",
    "run_s",
    "loss_own",
    "neg_elbo_mc",
    "neg_elbo_mc_se",
    "log_evidence_is",
    "heldout_ll",
    "task_metric",
    "psis_khat",
    "elpd_loo",
    "loo_khat_max",
    "rhat_max",
    "ess_bulk_min",
    "num_draws",
    "notes",
)

# --- numpyro helpers ---------------------------------------------------------------------------------


class _UnscopedPlates(Messenger):
    """Strips ``handlers.scope`` prefixes from the plate frames of every site (see the module
    docstring): funsor knows a plate dimension by the plate's own name, the frame after ``scope`` by
    the prefixed one, and a log density whose plates do not match is never contracted to a scalar.

    Each frame gets the name of the active plate at its dim, not its name cut at the last "/": a
    plate may be named with a "/" itself (the scene model's ``pda/slots``, no ``scope``), and cutting
    that breaks the match it is meant to restore."""

    def process_message(self, msg: dict) -> None:
        if msg.get("cond_indep_stack"):
            own = {h.dim: h.name for h in _PYRO_STACK if isinstance(h, plate | _funsor_plate)}
            msg["cond_indep_stack"] = [
                CondIndepStackFrame(own.get(f.dim, f.name.rsplit("/", 1)[-1]), f.dim, f.size)
                for f in msg["cond_indep_stack"]
            ]


def unscoped_plates(model: Callable[..., Any]) -> Callable[..., Any]:
    """``model`` with scope prefixes stripped from its plate frames, for numpyro's funsor-based
    enumeration (NUTS, :func:`enumerated_log_joint`); its site names keep their prefixes."""
    return _UnscopedPlates(model)


def enumerated_log_joint(
    model: Callable[..., Any], max_plate_nesting: int = 1
) -> Callable[[Mapping[str, jax.Array], tuple], jax.Array]:
    """A function ``(values, args) -> log p(data, θ)`` with the model's enumerated sites summed out
    exactly (funsor); ``values`` holds every continuous latent site (constrained), ``args`` the
    model's arguments. A model without enumerated sites gets the plain log density."""

    def log_joint(values: Mapping[str, jax.Array], args: tuple) -> jax.Array:
        enumerated = enum(config_enumerate(unscoped_plates(model)), first_available_dim=-max_plate_nesting - 1)
        # block: the inner run must not reach handlers outside (an SVI trace would see every site twice)
        with handlers.block():
            return enum_log_density(enumerated, args, {}, dict(values))[0]

    # jitted: funsor run eagerly (an autoguide's set-up run of a collapsed model) would compile op by
    # op, hundreds of small XLA compilations; inside another jit this one is inlined
    return jax.jit(log_joint)


def latent_site_shapes(model: Callable[..., Any], args: tuple, discrete: Sequence[str] = ()) -> dict[str, tuple]:
    """The model's continuous latent sample sites: name -> (support, shape), in model order.

    Traced abstractly (``jax.eval_shape``): an eager prior run would compile every primitive of the
    model one by one, seconds of XLA work for a shape."""
    sites: dict[str, tuple] = {}

    def record(key: jax.Array) -> int:
        trace = handlers.trace(handlers.seed(model, key)).get_trace(*args)
        for name, site in trace.items():
            if site["type"] == "sample" and not site["is_observed"] and name not in discrete:
                sites[name] = (site["fn"].support, tuple(jnp.shape(site["value"])))
        return 0

    jax.eval_shape(record, jax.random.PRNGKey(0))
    return sites


def prior_medians(model: Callable[..., Any], args: tuple, discrete: Sequence[str] = ()) -> dict[str, jax.Array]:
    """numpyro's ``init_to_median`` value of every continuous latent site (the default start of an
    autoguide, made explicit so every SVI guide, collapsed or not, starts at the same point)."""

    def medians(key: jax.Array, model_args: tuple) -> dict[str, jax.Array]:
        trace = handlers.trace(handlers.seed(model, key)).get_trace(*model_args)
        return {
            name: init_to_median(site=dict(site, value=None))
            for name, site in trace.items()
            if site["type"] == "sample" and not site["is_observed"] and name not in discrete
        }

    # jitted: one compilation instead of one per primitive of an eager prior run
    return jax.jit(medians)(jax.random.PRNGKey(0), args)


def collapsed_model(
    model: Callable[..., Any], args: tuple, discrete: Sequence[str], max_plate_nesting: int = 1
) -> Callable[..., Any]:
    """``model`` with its discrete sites summed out: each continuous latent site becomes an improper
    site with the original support and shape, and one factor adds log p(data, θ) (funsor
    enumeration). Its log joint is that of ``model`` marginalised over the discrete sites, so
    ``Trace_ELBO`` of a guide over the continuous sites equals what ``TraceEnum_ELBO`` computes on
    ``model`` — for the guides and plate shapes TraceEnum_ELBO cannot take (module docstring)."""
    sites = latent_site_shapes(model, args, discrete)
    log_joint = enumerated_log_joint(model, max_plate_nesting)

    def collapsed(*model_args: Any) -> None:
        values = {
            name: sample(name, dist.ImproperUniform(support, (), shape)) for name, (support, shape) in sites.items()
        }
        factor("log_joint", log_joint(values, model_args))

    return collapsed


def _guide_draws(
    guide: Callable[..., Any], args: tuple, key: jax.Array, num: int, names: Sequence[str]
) -> tuple[dict[str, jax.Array], jax.Array]:
    """``num`` draws of the sites ``names`` from a numpyro guide and log q of each draw ([num]): the
    sum of the guide's sample-site log densities, as Trace_ELBO scores the guide (so constrained-space
    Jacobians of autoguides are in)."""

    def one(k: jax.Array) -> tuple[dict[str, jax.Array], jax.Array]:
        log_q, trace = log_density(handlers.seed(guide, k), args, {}, {})
        return {n: trace[n]["value"] for n in names}, log_q

    return jax.jit(jax.vmap(one))(jax.random.split(key, num))


def _mc_losses(
    elbo: Any, model: Callable[..., Any], guide: Callable[..., Any], params: dict, args: tuple, key: jax.Array, num: int
) -> jax.Array:
    """[num] one-particle numpyro losses (-ELBO estimates) of ``guide`` with ``params``."""

    def one(k: jax.Array) -> jax.Array:
        return elbo.loss(k, params, model, guide, *args)

    keys = jax.random.split(key, num)
    return jax.jit(lambda ks: jax.lax.map(one, ks, batch_size=min(num, 100)))(keys)


def monte_carlo_neg_elbo(
    model: Callable[..., Any],
    guide: Callable[..., Any],
    args: tuple,
    rng_key: jax.Array,
    num_particles: int = 1000,
    elbo: Any = None,
    params: dict | None = None,
) -> tuple[float, float]:
    """numpyro's Monte-Carlo -ELBO of ``guide`` (with ``params``) against ``model`` and its standard
    error, from ``num_particles`` one-particle estimates; ``elbo`` defaults to ``Trace_ELBO`` (what a
    CAVI guide's ``bind(state)`` is scored with)."""
    losses = np.asarray(
        _mc_losses(Trace_ELBO() if elbo is None else elbo, model, guide, params or {}, args, rng_key, num_particles)
    )
    return float(losses.mean()), float(losses.std() / math.sqrt(losses.size))


# --- specs --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AlgorithmSpec:
    """One row of the comparison.

    Attributes:
        name: the row's label.
        method: "cavi" (the model's CAVI guide, variational Bayes), "map_em" (the same guide with
            ``point_estimate=True``), "svi" (numpyro SVI with an autoguide) or "nuts".
        guide: the autoguide of "svi": "delta", "normal" or "lowrank".
        optimizer: the optax transformation of "svi" (default Adam, step 1e-2).
        num_steps: iterations (sweeps or SVI steps) instead of the run's default for the method
            (VI only; NUTS takes the run's num_warmup and num_samples).
    """

    name: str
    method: Method
    guide: GuideKind | None = None
    optimizer: optax.GradientTransformation | None = None
    num_steps: int | None = None

    def __post_init__(self) -> None:
        if self.method not in ("cavi", "map_em", "svi", "nuts"):
            raise ValueError(f"algorithm {self.name!r}: unknown method {self.method!r}")
        if self.method == "svi" and self.guide not in ("delta", "normal", "lowrank"):
            raise ValueError(
                f"algorithm {self.name!r}: svi needs guide 'delta', 'normal' or 'lowrank', got {self.guide!r}"
            )
        if self.num_steps is not None and self.num_steps < 1:
            raise ValueError(f"algorithm {self.name!r}: num_steps must be >= 1, got {self.num_steps}")


#: The algorithms known by name.
ALGORITHMS: dict[str, AlgorithmSpec] = {
    "cavi": AlgorithmSpec("cavi", "cavi"),
    "map_em": AlgorithmSpec("map_em", "map_em"),
    "svi_delta": AlgorithmSpec("svi_delta", "svi", "delta"),
    "svi_normal": AlgorithmSpec("svi_normal", "svi", "normal"),
    "svi_lowrank": AlgorithmSpec("svi_lowrank", "svi", "lowrank"),
    "nuts": AlgorithmSpec("nuts", "nuts"),
}

#: ``(draws {site: [S, ...]}, test_args) -> float``, lower is better.
_TaskMetric = Callable[[dict[str, jax.Array], tuple], float]


@dataclass(frozen=True)
class ModelSpec:
    """A model as the comparison sees it.

    Attributes:
        name: the registry name.
        model: the numpyro model, called as ``model(*train_args)``.
        train_args: the model's arguments with the training data.
        test_args: the same with held-out data, or None.
        pointwise_log_likelihood: ``(values, args) -> [N]`` log p(item_n | θ) with discrete sites
            summed out, for one draw ``values`` (site -> array) and the model's arguments.
        discrete_sites: the enumerated sites (hidden from autoguides, summed out everywhere).
        algorithms: the algorithm names the model supports, in the default order.
        max_plate_nesting: of the model (for enumeration).
        cavi_guide: ``point_estimate -> guide`` (a :class:`~navsds.inference.cavi.CAVIGuide`), or None.
        init_values: ``rng_key -> {site: value}`` a start for SVI and NUTS (jit-compatible), or None
            for the prior medians.
        task_metric: ``(draws [S, ...], test_args) -> float`` (lower is better), or None.
        task_metric_name: its column name.
        size: the work of one log-density evaluation (e.g. N K D), for the NUTS size guard.
        enum_elbo: whether numpyro's TraceEnum_ELBO takes this model with AutoDelta / AutoNormal
            guides (False for a plate of size 1, numpyro #1448); else SVI uses :func:`collapsed_model`.
        guide_task_metric: ``(cavi_state, train_args, test_args) -> float`` (lower is better), or
            None: the CAVI / MAP-EM rows' task metric from the guide's own posterior (its state) in
            place of ``task_metric`` on its draws of the continuous sites, for a metric about latents
            the guide holds but its draws do not carry (the slot model's existence probabilities).
        task_metric_without_test: the task metric scores the fit against truth it holds itself, so
            it is computed without held-out data too (called with ``test_args`` None).
        train_size: the items in ``train_args`` (``pointwise_log_likelihood``'s N), for the run's
            record; None: the leading size of its first array (right for ``train`` [N, ...]).
    """

    name: str
    model: Callable[..., Any]
    train_args: tuple
    test_args: tuple | None
    pointwise_log_likelihood: Callable[[Mapping[str, jax.Array], tuple], jax.Array]
    discrete_sites: tuple[str, ...] = ()
    algorithms: tuple[str, ...] = ("svi_delta", "svi_normal", "svi_lowrank", "nuts")
    max_plate_nesting: int = 1
    cavi_guide: Callable[[bool], Any] | None = None
    init_values: Callable[[jax.Array], dict[str, jax.Array]] | None = None
    task_metric: _TaskMetric | None = None
    task_metric_name: str = "task_metric"
    size: int = 0
    enum_elbo: bool = True
    guide_task_metric: Callable[[Any, tuple, tuple | None], float] | None = None
    task_metric_without_test: bool = False
    train_size: int | None = None


ModelBuilder = Callable[..., ModelSpec]

#: ``name -> builder(train, test=None, **options) -> ModelSpec``.
MODELS: dict[str, ModelBuilder] = {}


#: Built-in models whose builders live in their own modules (they import this one), imported on first use.
MODEL_MODULES: dict[str, str] = {
    "rslds": "navsds.evaluation.compare_rslds",
    "slots": "navsds.evaluation.compare_slots",
}


def model_builder(name: str) -> ModelBuilder:
    """The builder registered as ``name``, importing its module first for the built-in ones.

    Raises:
        ValueError: an unknown name (the message lists the known ones).
    """
    if name not in MODELS and name in MODEL_MODULES:
        importlib.import_module(MODEL_MODULES[name])
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}; known: {sorted(set(MODELS) | set(MODEL_MODULES))}")
    return MODELS[name]


def register_model(name: str, builder: ModelBuilder) -> None:
    """Make ``builder(train, test, **options) -> ModelSpec`` available to :func:`run_comparison` as ``name``."""
    if not name or not isinstance(name, str):
        raise ValueError(f"model name must be a non-empty string, got {name!r}")
    MODELS[name] = builder


# --- task metric: ADE of trajectory mixtures ---------------------------------------------------------


@partial(jax.jit, static_argnums=3)
def _mixture_ade(log_weights: jax.Array, means: jax.Array, truth: jax.Array, step_dim: int) -> jax.Array:
    n, d = truth.shape
    y = truth.reshape(n, d // step_dim, step_dim)[..., :2]  # [N, H, 2]

    def one(draw: tuple[jax.Array, jax.Array]) -> jax.Array:
        lw, mu = draw
        mu = mu.reshape(*mu.shape[:-1], d // step_dim, step_dim)[..., :2]  # [(N,) K, H, 2]
        if mu.ndim == 3:
            mu, lw = mu[None], lw[None]
        distance = jnp.sqrt(jnp.sum((mu - y[:, None]) ** 2, -1))  # [N, K, H]
        return jnp.mean(jnp.sum(jnp.exp(lw)[..., None] * distance, 1))

    # a batch of draws at a time: S x N x K x H distances at once would not fit for real data
    return jnp.mean(jax.lax.map(one, (log_weights, means), batch_size=min(log_weights.shape[0], 64)))


def mixture_ade(log_weights: jax.Array, means: jax.Array, truth: jax.Array, step_dim: int = 2) -> float:
    """ADE of a pooled posterior of trajectory mixtures: for each draw s, agent n and future step h,
    the mixture-weighted displacement error Σ_k w_sk ||μ_sk,h - y_nh|| (the project's ADE,
    :func:`navsds.evaluation.metrics.displacement_error`), averaged over draws, steps and agents.

    Args:
        log_weights: [S, K] or, per agent, [S, N, K] normalised log weights.
        means: [S, K, D] or [S, N, K, D] flattened component means, ``step_dim`` features per step
            (positions first).
        truth: [N, D] flattened true futures in the same layout.
    """
    if truth.shape[1] % step_dim:
        raise ValueError(f"truth has {truth.shape[1]} features, not a multiple of step_dim={step_dim}")
    return float(_mixture_ade(jnp.asarray(log_weights), jnp.asarray(means), jnp.asarray(truth), step_dim))


# --- the GMM and the cGMM -------------------------------------------------------------------------------


def gmm_spec(
    train: jax.Array,
    test: jax.Array | None = None,
    *,
    num_components: int = 2,
    covariance: Literal["full", "diag"] = "diag",
    prior: GMMPrior | None = None,
    step_dim: int | None = 2,
    task_metric: _TaskMetric | None = None,
) -> ModelSpec:
    """The GMM (:class:`~navsds.models.mixtures.GMM`) of ``train`` [N, D] (held out: ``test`` [M, D]).

    ``prior`` defaults to :func:`~navsds.models.mixtures.empirical_prior` of ``train``. The task metric
    is ADE (:func:`mixture_ade`) when D is a multiple of ``step_dim`` (flattened futures, positions
    first in each step; None: no task metric) or the ``task_metric`` given.
    """
    train = jnp.asarray(train)
    if train.ndim != 2:
        raise ValueError(f"gmm: train must be [N, D], got shape {train.shape}")
    if test is not None:
        test = jnp.asarray(test)
        if test.ndim != 2 or test.shape[1] != train.shape[1]:
            raise ValueError(f"gmm: test must be [M, {train.shape[1]}], got shape {test.shape}")
    prior = empirical_prior(train, num_components, covariance) if prior is None else prior
    model = GMM(prior, covariance)
    guide = GMMGuide(model)
    guide.check_input(train)
    n, d = train.shape
    k = model.num_components
    name = model.name

    def pointwise(values: Mapping[str, jax.Array], args: tuple) -> jax.Array:
        x = args[0]
        comp = component_distribution(values[f"{name}/mean"], values[f"{name}/precision"], covariance)
        return jax.nn.logsumexp(comp.log_prob(x[:, None, :]) + jnp.log(values[f"{name}/weights"]), axis=-1)

    def init_values(key: jax.Array) -> dict[str, jax.Array]:
        # the k-means start of the CAVI guide, as point sites: mixtures are multimodal, and a
        # prior-median start puts every component on the data mean
        return guide.site_values(guide.init(key, train))

    metric, metric_name = task_metric, "task_metric"
    if metric is None and step_dim is not None and d % step_dim == 0 and step_dim >= 2:

        def metric(draws: dict[str, jax.Array], args: tuple) -> float:
            return mixture_ade(jnp.log(draws[f"{name}/weights"]), draws[f"{name}/mean"], args[0], step_dim)

        metric_name = "ade"
    return ModelSpec(
        name="gmm",
        model=model,
        train_args=(train,),
        test_args=None if test is None else (test,),
        pointwise_log_likelihood=pointwise,
        discrete_sites=(f"{name}/component",),
        algorithms=("cavi", "map_em", "svi_delta", "svi_normal", "svi_lowrank", "nuts"),
        cavi_guide=lambda point_estimate: GMMGuide(model, point_estimate=point_estimate),
        init_values=init_values,
        task_metric=metric,
        task_metric_name=metric_name,
        size=n * k * d,
        # funsor's TraceEnum_ELBO mis-shapes the size-1 components plate of K = 1 (numpyro #1448)
        enum_elbo=k > 1,
    )


def cgmm_spec(
    train: tuple[jax.Array, jax.Array],
    test: tuple[jax.Array, jax.Array] | None = None,
    *,
    num_components: int = 2,
    prior_scale: float = 1.0,
    base_sweeps: int = 50,
    step_dim: int | None = 2,
    task_metric: _TaskMetric | None = None,
) -> ModelSpec:
    """The conditional GMM (:class:`~navsds.models.conditional.ConditionalGMM`) of ``train =
    (features [N, F], data [N, D])`` (held out: ``test`` the same). Its base mixture is a diagonal
    GMM fitted by CAVI (``base_sweeps`` sweeps) on the training data, as the paper fits the cGMM on a
    fitted GMM; the comparison is over the linear weights. Task metric as in :func:`gmm_spec`."""
    features, data = (jnp.asarray(a) for a in train)
    base_model = GMM(empirical_prior(data, num_components, "diag"), "diag")
    base_guide = GMMGuide(base_model)
    fit = CAVI(base_model, base_guide).run(jax.random.PRNGKey(0), base_sweeps, data, progress_bar=False)
    model = ConditionalGMM(base_guide.mixture_params(fit.state), features.shape[1], prior_scale)
    model.check_input(features, data)
    test_args = None
    if test is not None:
        test_args = tuple(jnp.asarray(a) for a in test)
        model.check_input(*test_args)
    n, d = data.shape

    def pointwise(values: Mapping[str, jax.Array], args: tuple) -> jax.Array:
        f, x = args
        return mixture_log_likelihood(model.params(model.weights_from_sites(values), f), x)

    metric, metric_name = task_metric, "task_metric"
    if metric is None and step_dim is not None and d % step_dim == 0 and step_dim >= 2:
        per_draw = jax.jit(jax.vmap(model.params, in_axes=(0, None)))  # built once: one compilation

        def metric(draws: dict[str, jax.Array], args: tuple) -> float:
            f, x = args
            params = per_draw(model.weights_from_sites(draws), f)
            return mixture_ade(params.log_weights, params.means, x, step_dim)

        metric_name = "ade"
    return ModelSpec(
        name="cgmm",
        model=model,
        train_args=(features, data),
        test_args=test_args,
        pointwise_log_likelihood=pointwise,
        discrete_sites=(model.site("component"),),
        algorithms=("svi_delta", "svi_normal", "svi_lowrank", "nuts"),
        task_metric=metric,
        task_metric_name=metric_name,
        size=n * model.num_components * d,
        enum_elbo=model.num_components > 1,
    )


register_model("gmm", gmm_spec)
register_model("cgmm", cgmm_spec)


def mixture_comparison_data(
    scenes: Sequence[Any],
    *,
    seed: int = 0,
    agent_type: str = "pedestrian",
    model: Literal["gmm", "cgmm"] = "gmm",
    num_components: int = 3,
    step_stride: int = 10,
) -> tuple[Any, Any, dict[str, Any]]:
    """(train, test, builder options) of the GMM / cGMM comparison from scenes: the agents of
    ``agent_type`` split as in Table 1 (seeded 0.7 / 0.3, each track in its own frame at its first
    step), the 90 future positions flattened at every ``step_stride``-th step (a stride of 10: 9
    positions, 18 dimensions, small enough for NUTS); the cGMM's features standardised with the
    training statistics.

    Returns ``(train, test, options)`` for ``run_comparison(model, train, test, model_options=options)``:
    for the GMM ``train`` [N, D] metres; for the cGMM ``(features [N, F], futures [N, D])``.
    """
    from navsds.evaluation.experiments.table1 import Table1Config, split_agents
    from navsds.models.conditional import standardise
    from navsds.models.mixtures import flatten_future

    if model not in ("gmm", "cgmm"):
        raise ValueError(f"model must be 'gmm' or 'cgmm', got {model!r}")
    if step_stride < 1:
        raise ValueError(f"step_stride must be >= 1, got {step_stride}")
    split = split_agents(list(scenes), agent_type, Table1Config(seed=seed))
    every = slice(step_stride - 1, None, step_stride)
    train = flatten_future(jnp.asarray(split.train.positions[:, 1:][:, every]), start=0)
    test = flatten_future(jnp.asarray(split.test.positions[:, 1:][:, every]), start=0)
    options: dict[str, Any] = {"num_components": num_components, "covariance": "diag"}
    if model == "cgmm":
        z_train, scaling = standardise(split.train.features)
        z_test, _ = standardise(split.test.features, scaling)
        return (jnp.asarray(z_train), train), (jnp.asarray(z_test), test), options
    return train, test, options


# --- results ------------------------------------------------------------------------------------------


@dataclass
class AlgorithmResult:
    """One algorithm's fit and scores (see the module docstring for each score).

    Attributes:
        algorithm, method, seed: what ran; ``seed`` is the comparison's seed (each algorithm's key
            is derived from it and the algorithm's name).
        status: "ok" or "skipped" (``notes`` says why).
        objective: the ELBO / sampler the fit used, in words.
        iterations: sweeps, SVI steps, or NUTS iterations per chain (warmup + samples).
        compile_s, run_s: compilation (and one-off setup) apart from steady-state running.
        scores: the numeric table columns (NaN where the algorithm has none; ``notes`` says why).
        trace_iterations, trace_seconds, trace_loss: [C] the own loss at each checkpoint against
            iterations and run seconds since the start (init included, compilation not).
        losses: [iterations] the own loss after every iteration (VI only).
        draws: site -> [S, ...] posterior draws ([1, ...] for a point estimate).
        arviz: the arviz DataTree of the draws (posterior, log_likelihood, sample_stats), or None.
        notes: reasons for missing scores, the objective used, skips.
    """

    algorithm: str
    method: str
    seed: int
    status: str = "ok"
    objective: str = ""
    iterations: int = 0
    compile_s: float = float("nan")
    run_s: float = float("nan")
    scores: dict[str, float] = field(default_factory=dict)
    trace_iterations: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    trace_seconds: np.ndarray = field(default_factory=lambda: np.zeros(0))
    trace_loss: np.ndarray = field(default_factory=lambda: np.zeros(0))
    losses: np.ndarray = field(default_factory=lambda: np.zeros(0))
    draws: dict[str, np.ndarray] = field(default_factory=dict)
    arviz: Any = None
    notes: list[str] = field(default_factory=list)

    def row(self) -> dict[str, Any]:
        """The table row: :data:`COLUMNS` (numbers NaN where missing)."""
        out: dict[str, Any] = {
            "algorithm": self.algorithm,
            "method": self.method,
            "objective": self.objective,
            "seed": self.seed,
            "status": self.status,
            "iterations": self.iterations,
            "compile_s": self.compile_s,
            "run_s": self.run_s,
        }
        for col in COLUMNS:
            if col not in out and col != "notes":
                out[col] = self.scores.get(col, float("nan"))
        out["notes"] = "; ".join(self.notes)
        return out


@dataclass
class ComparisonResult:
    """What :func:`run_comparison` returns.

    Attributes:
        model: the registry name.
        results: one :class:`AlgorithmResult` per algorithm, in the order run.
        task_metric_name: the name of the task-metric column (e.g. "ade").
        config: the run's settings (seed, steps, sizes), for the record.
    """

    model: str
    results: list[AlgorithmResult]
    task_metric_name: str
    config: dict[str, Any]

    def table(self) -> list[dict[str, Any]]:
        """One row per algorithm, columns :data:`COLUMNS` with ``task_metric`` renamed to the model's name."""
        rows = []
        for r in self.results:
            row = r.row()
            rows.append({(self.task_metric_name if k == "task_metric" else k): v for k, v in row.items()})
        return rows

    def __getitem__(self, algorithm: str) -> AlgorithmResult:
        for r in self.results:
            if r.algorithm == algorithm:
                return r
        raise KeyError(f"no algorithm {algorithm!r} in this comparison (have {[r.algorithm for r in self.results]})")


# --- running ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Config:
    seed: int
    cavi_steps: int
    svi_steps: int
    num_checkpoints: int
    optimizer: optax.GradientTransformation | None
    num_warmup: int
    num_samples: int
    num_chains: int
    max_tree_depth: int
    num_draws: int
    num_elbo_particles: int
    nuts_max_size: int


def _now() -> float:
    return time.perf_counter()


class _CompileClock:
    """Seconds JAX spends tracing, lowering and compiling while the context is open, from its
    ``jax.monitoring`` duration events (a nested jit is traced inside its caller's event, so nothing
    is counted twice)."""

    def __enter__(self) -> _CompileClock:
        self.seconds = 0.0
        jax.monitoring.register_event_duration_secs_listener(self._record)
        return self

    def _record(self, event: str, duration: float, **kwargs: Any) -> None:
        if event.startswith("/jax/core/compile/"):
            self.seconds += duration

    def __exit__(self, *exc: object) -> None:
        jax.monitoring.unregister_event_duration_listener(self._record)


def _chunks(num_steps: int, num_checkpoints: int) -> tuple[int, int]:
    """(steps per chunk, chunks): equal chunks, so one compiled scan serves them all; the run is
    rounded up to a whole number of chunks."""
    size = max(1, math.ceil(num_steps / max(1, num_checkpoints)))
    return size, math.ceil(num_steps / size)


def _key(seed: int, name: str) -> jax.Array:
    # per-algorithm keys from the seed and the name (not the position), so a row does not change
    # when others are added or dropped
    return jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(name.encode()) & 0x7FFFFFFF)


def _run_chunked(
    step_chunk: Callable[..., tuple[Any, jax.Array]],
    state: Any,
    args: tuple,
    chunk: int,
    num_chunks: int,
    t_start: float,
    summary: Callable[[jax.Array], float],
) -> tuple[Any, np.ndarray, list[float], list[float], float]:
    """Runs the compiled ``step_chunk(state, args) -> (state, [chunk] losses)`` ``num_chunks`` times,
    reading the clock between chunks only. Returns the state, all losses, the checkpoint times (since
    ``t_start``) and own losses, and the total run time."""
    losses, times, trace = [], [], []
    for _ in range(num_chunks):
        state, chunk_losses = step_chunk(state, args)
        chunk_losses = np.asarray(jax.block_until_ready(chunk_losses))
        times.append(_now() - t_start)
        losses.append(chunk_losses)
        trace.append(summary(chunk_losses))
    return state, np.concatenate(losses), times, trace, times[-1]


def _fit_cavi(spec: ModelSpec, algo: AlgorithmSpec, cfg: _Config, key: jax.Array, res: AlgorithmResult) -> dict:
    point = algo.method == "map_em"
    guide = spec.cavi_guide(point)
    cavi = CAVI(spec.model, guide)
    args = spec.train_args
    check = getattr(guide, "check_input", None)
    if check is not None:
        check(*args)
    chunk, num_chunks = _chunks(algo.num_steps or cfg.cavi_steps, cfg.num_checkpoints)

    def scan_chunk(state: Any, model_args: tuple) -> tuple[Any, jax.Array]:
        return jax.lax.scan(lambda s, _: cavi.update(s, *model_args), state, None, length=chunk)

    t = _now()
    init = jax.jit(guide.init).lower(key, *args).compile()
    state_shape = jax.eval_shape(guide.init, key, *args)
    step = jax.jit(scan_chunk).lower(state_shape, args).compile()
    res.compile_s = _now() - t
    t0 = _now()
    state = jax.block_until_ready(init(key, *args))
    state, losses, times, trace, total = _run_chunked(step, state, args, chunk, num_chunks, t0, lambda x: float(x[-1]))
    res.run_s = total
    res.iterations = chunk * num_chunks
    res.losses, res.trace_seconds, res.trace_loss = losses, np.asarray(times), np.asarray(trace)
    res.trace_iterations = chunk * np.arange(1, num_chunks + 1)
    res.scores["loss_own"] = float(losses[-1])
    if point:
        res.objective = "MAP-EM: -log p(data, θ̂)"
        return {"point": guide.site_values(state), "cavi_state": state}
    res.objective = "CAVI closed-form -ELBO; MC: Trace_ELBO of guide.bind(state)"
    bound = guide.bind(state)
    return {
        "guide": handlers.block(bound, hide=list(spec.discrete_sites)),
        "elbo_guide": bound,
        "elbo": Trace_ELBO(),
        "elbo_model": spec.model,
        "params": {},
        "cavi_state": state,
    }


def _fit_svi(spec: ModelSpec, algo: AlgorithmSpec, cfg: _Config, key: jax.Array, res: AlgorithmResult) -> dict:
    args = spec.train_args
    init_key, run_key = jax.random.split(key)
    enumerable = algo.guide in ("delta", "normal") and spec.enum_elbo
    if not spec.discrete_sites:
        model, elbo, hide, res.objective = spec.model, Trace_ELBO(), [], "Trace_ELBO"
    elif enumerable:
        model, hide = spec.model, list(spec.discrete_sites)
        elbo, res.objective = TraceEnum_ELBO(max_plate_nesting=spec.max_plate_nesting), "TraceEnum_ELBO"
    else:
        model = collapsed_model(spec.model, args, spec.discrete_sites, spec.max_plate_nesting)
        elbo, hide, res.objective = Trace_ELBO(), [], "Trace_ELBO of the collapsed model (discrete sites summed out)"
        res.notes.append(
            "TraceEnum_ELBO cannot take this guide/plate (numpyro #1713 / #1448); same objective, collapsed"
        )
    optimizer = algo.optimizer or cfg.optimizer or optax.adam(1e-2)
    chunk, num_chunks = _chunks(algo.num_steps or cfg.svi_steps, cfg.num_checkpoints)

    t = _now()
    init_fn = None if spec.init_values is None else jax.jit(spec.init_values).lower(init_key).compile()
    compile_s = _now() - t
    t = _now()
    if init_fn is None:
        start = prior_medians(spec.model, args, spec.discrete_sites)
    else:
        start = init_fn(init_key)
    start = jax.block_until_ready(start)
    init_s = _now() - t  # the start is part of the run, as CAVI's k-means initialisation is

    t = _now()
    guide = auto_guide(model, algo.guide, hide, start)
    svi = SVI(model, guide, optimizer, elbo)
    state = svi.init(run_key, *args)

    def scan_chunk(s: Any, model_args: tuple) -> tuple[Any, jax.Array]:
        return jax.lax.scan(lambda st, _: svi.update(st, *model_args), s, None, length=chunk)

    step = jax.jit(scan_chunk).lower(state, args).compile()
    res.compile_s = compile_s + _now() - t  # svi.init traces model and guide: one-off setup, like compiling
    tail = max(1, min(10, chunk))
    t0 = _now() - init_s
    state, losses, times, trace, total = _run_chunked(
        step, state, args, chunk, num_chunks, t0, lambda x: float(np.mean(x[-tail:]))
    )
    res.run_s = total
    res.iterations = chunk * num_chunks
    res.losses, res.trace_seconds, res.trace_loss = losses, np.asarray(times), np.asarray(trace)
    res.trace_iterations = chunk * np.arange(1, num_chunks + 1)
    res.scores["loss_own"] = float(np.mean(losses[-tail:]))
    params = svi.get_params(state)
    if algo.guide == "delta":
        res.objective += " (AutoDelta: -log p(data, θ̂))"
        return {"point": guide.median(params)}
    return {
        "guide": handlers.substitute(guide, data=params),
        "elbo_guide": guide,
        "elbo": elbo,
        "elbo_model": model,
        "params": params,
    }


def _fit_nuts(spec: ModelSpec, algo: AlgorithmSpec, cfg: _Config, key: jax.Array, res: AlgorithmResult) -> dict:
    args = spec.train_args
    model = unscoped_plates(spec.model) if spec.discrete_sites else spec.model
    init_key, run_key = jax.random.split(key)
    strategy = init_to_median
    if spec.init_values is not None:
        # every chain starts at the spec's start (k-means for the GMM), so the chains share one
        # labelling of the components and r-hat measures mixing within one mode, not label switching
        strategy = init_to_value(values=jax.jit(spec.init_values)(init_key))
    kernel = NUTS(model, max_tree_depth=cfg.max_tree_depth, init_strategy=strategy)
    mcmc = MCMC(
        kernel,
        num_warmup=cfg.num_warmup,
        num_samples=cfg.num_samples,
        num_chains=cfg.num_chains,
        chain_method="sequential",
        progress_bar=False,
    )
    t = _now()
    # MCMC compiles inside its run: the compile clock adds up what JAX reports tracing, lowering and
    # compiling (each sequential chain re-initialises, so part of it recurs per chain)
    with _CompileClock() as clock:
        mcmc.run(run_key, *args, extra_fields=("diverging",))
        samples = jax.block_until_ready(mcmc.get_samples(group_by_chain=True))
    res.compile_s = clock.seconds
    res.run_s = _now() - t - clock.seconds
    res.iterations = cfg.num_warmup + cfg.num_samples
    res.objective = f"NUTS, {cfg.num_chains} sequential chains" + (
        ", discrete sites enumerated" if spec.discrete_sites else ""
    )
    draws = {k: np.asarray(v) for k, v in samples.items()}  # [C, S, ...]
    diverging = np.asarray(mcmc.get_extra_fields(group_by_chain=True)["diverging"]).reshape(cfg.num_chains, -1)
    return {"chains": draws, "diverging": diverging}


# --- scoring ------------------------------------------------------------------------------------------


def _arviz_name(site: str) -> str:
    return site.replace("/", ".")  # "/" separates groups in a DataTree


def _flat(draws: Mapping[str, np.ndarray]) -> dict[str, jax.Array]:
    return {k: jnp.asarray(v.reshape(-1, *v.shape[2:])) for k, v in draws.items()}


class _Scorer:
    """The jitted scoring functions of one spec, built once so every algorithm reuses their
    compilations (draws of equal shape hit the cache)."""

    def __init__(self, spec: ModelSpec) -> None:
        self.names = list(latent_site_shapes(spec.model, spec.train_args, spec.discrete_sites))
        log_joint = enumerated_log_joint(spec.model, spec.max_plate_nesting)
        self.pointwise = jax.jit(jax.vmap(spec.pointwise_log_likelihood, in_axes=(0, None)))
        self.log_joint = jax.jit(jax.vmap(log_joint, in_axes=(0, None)))


def _psis(res: AlgorithmResult, what: str, compute: Callable[[], Any]) -> Any:
    """``compute()`` (an arviz PSIS computation), or None with a note where arviz refuses the
    weights: a piecewise-constant log-likelihood (the slot model's, through a visibility indicator)
    ties the tail values, and arviz fits no Pareto tail to them ("All tail values are the same")."""
    try:
        return compute()
    except ValueError as exc:
        res.notes.append(f"no {what}: arviz PSIS refused the weights ({exc})")
        return None


def _score(spec: ModelSpec, scorer: _Scorer, fit: dict, cfg: _Config, key: jax.Array, res: AlgorithmResult) -> None:
    draw_key, elbo_key = jax.random.split(key)
    args, test = spec.train_args, spec.test_args
    pointwise = scorer.pointwise
    log_q = None
    if "point" in fit:
        flat = {k: jnp.asarray(np.asarray(v)[None]) for k, v in fit["point"].items()}
        res.scores["neg_elbo_mc"] = -float(scorer.log_joint(flat, args)[0])
        res.scores["neg_elbo_mc_se"] = 0.0
        res.notes.append("point estimate: neg_elbo_mc is -log p(data, θ̂), no entropy term; no k-hat or LOO")
        chains = None
    elif "chains" in fit:
        chains = fit["chains"]
        flat = _flat(chains)
        res.notes.append("MCMC: no variational objective; draws are not importance samples (no k-hat)")
    else:
        flat, log_q = _guide_draws(fit["guide"], args, draw_key, cfg.num_draws, scorer.names)
        mean, se = monte_carlo_neg_elbo(
            fit["elbo_model"], fit["elbo_guide"], args, elbo_key, cfg.num_elbo_particles, fit["elbo"], fit["params"]
        )
        res.scores["neg_elbo_mc"], res.scores["neg_elbo_mc_se"] = mean, se
        chains = None
    num = next(iter(flat.values())).shape[0]
    res.scores["num_draws"] = float(num)
    res.draws = {k: np.asarray(v) for k, v in flat.items()}

    if test is not None:
        ll_test = np.asarray(pointwise(flat, test))  # [S, M]
        res.scores["heldout_ll"] = float(np.mean(logsumexp(ll_test, 0) - math.log(num)))
    if test is not None or spec.task_metric_without_test:
        if "cavi_state" in fit and spec.guide_task_metric is not None:
            res.scores["task_metric"] = float(spec.guide_task_metric(fit["cavi_state"], args, test))
        elif spec.task_metric is not None:
            res.scores["task_metric"] = float(spec.task_metric(flat, test))
        else:
            res.notes.append("no task metric for this model")
    if test is None:
        res.notes.append(
            "no held-out data: no heldout_ll" + ("" if spec.task_metric_without_test else " or task metric")
        )
    if "point" in fit:
        return

    ll_train = np.asarray(pointwise(flat, args))  # [S, N]
    if chains is not None:
        c = next(iter(chains.values())).shape[0]
        ll = ll_train.reshape(c, -1, ll_train.shape[-1])
        # az.from_dict rather than az.from_numpyro: the scoped site names ("gmm/mean") hold the
        # DataTree path separator, which from_numpyro passes through and xarray rejects
        data = {
            "posterior": {_arviz_name(k): v for k, v in chains.items()},
            "sample_stats": {"diverging": fit["diverging"]},
            "log_likelihood": {"obs": ll},
        }
        dt = az.from_dict(data)
        with warnings.catch_warnings():
            # a constant site (the weights of K = 1) has no r-hat or ESS: NaN, left out of the extremes;
            # LOO's k-hats are reported, so arviz's warning about them adds nothing
            warnings.simplefilter("ignore", RuntimeWarning)
            warnings.simplefilter("ignore", UserWarning)
            rhat, ess = az.rhat(dt), az.ess(dt, method="bulk")
            rhat = np.concatenate([np.ravel(rhat[v].values) for v in rhat.data_vars])
            ess = np.concatenate([np.ravel(ess[v].values) for v in ess.data_vars])
            loo = _psis(res, "elpd_loo", lambda: az.loo(dt, var_name="obs"))
        res.scores["rhat_max"] = float(np.nanmax(rhat)) if np.isfinite(rhat).any() else float("nan")
        res.scores["ess_bulk_min"] = float(np.nanmin(ess)) if np.isfinite(ess).any() else float("nan")
        if loo is not None:
            res.scores["elpd_loo"] = float(loo.elpd)
            res.scores["loo_khat_max"] = float(np.max(loo.pareto_k.values))
        divergences = int(fit["diverging"].sum())
        if divergences:
            res.notes.append(f"{divergences} divergent transitions")
        res.arviz = dt
        return

    log_p, log_q = np.asarray(scorer.log_joint(flat, args)), np.asarray(log_q)
    lw = log_p - log_q
    data = {
        "posterior": {_arviz_name(k): np.asarray(v)[None] for k, v in flat.items()},
        "log_likelihood": {"obs": ll_train[None]},
        "sample_stats": {"log_weight": lw[None], "log_p": log_p[None], "log_q": log_q[None]},
    }
    dt = az.from_dict(data)
    finite = np.isfinite(lw)
    if not finite.all():
        res.notes.append(f"{int((~finite).sum())} draws with non-finite importance weight")
    with np.errstate(all="ignore"), warnings.catch_warnings():
        # near-constant weights (q = the posterior, e.g. CAVI on a conjugate model) make the Pareto
        # fit divide by ~0: the warning is noise, and a NaN k-hat is explained in the notes below
        warnings.simplefilter("ignore", RuntimeWarning)
        psis = _psis(res, "psis_khat", lambda: dt.sample_stats["log_weight"].azstats.psislw(dim=["chain", "draw"]))
    res.scores["psis_khat"] = float("nan") if psis is None else float(psis[1])
    if not np.isfinite(res.scores["psis_khat"]) and np.ptp(lw[finite]) < 1e-6 * max(1.0, np.abs(lw).max()):
        res.notes.append("importance weights constant: q is the exact posterior, k-hat undefined")
    res.scores["log_evidence_is"] = float(logsumexp(lw) - math.log(lw.size))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loo = _psis(
            res,
            "elpd_loo",
            lambda: az.loo_approximate_posterior(dt, log_p=log_p, log_q=log_q, var_name="obs"),
        )
    if loo is not None:
        res.scores["elpd_loo"] = float(loo.elpd)
        res.scores["loo_khat_max"] = float(np.max(np.asarray(loo.pareto_k)))
    res.notes.append("VI: no r-hat/ESS (independent draws from q)")
    res.arviz = dt


def _resolve(spec: ModelSpec, algorithms: Sequence[str | AlgorithmSpec] | None) -> list[AlgorithmSpec]:
    chosen = []
    for a in spec.algorithms if algorithms is None else algorithms:
        if isinstance(a, AlgorithmSpec):
            algo = a
        elif a in ALGORITHMS:
            algo = ALGORITHMS[a]
        else:
            raise ValueError(f"unknown algorithm {a!r}; known: {sorted(ALGORITHMS)} (or pass an AlgorithmSpec)")
        supported = {ALGORITHMS[n].method for n in spec.algorithms if n in ALGORITHMS}
        if algo.method in ("cavi", "map_em") and spec.cavi_guide is None:
            raise ValueError(
                f"algorithm {algo.name!r} needs a CAVI guide, which model {spec.name!r} does not have "
                f"(it supports {list(spec.algorithms)})"
            )
        if algo.method not in supported:
            raise ValueError(
                f"algorithm {algo.name!r} ({algo.method}) is not supported by model {spec.name!r} "
                f"(it supports {list(spec.algorithms)})"
            )
        chosen.append(algo)
    names = [a.name for a in chosen]
    if len(set(names)) != len(names):
        raise ValueError(f"algorithm names must be unique, got {names}")
    return chosen


def run_comparison(
    model: str,
    train: Any,
    test: Any = None,
    algorithms: Sequence[str | AlgorithmSpec] | None = None,
    *,
    seed: int = 0,
    cavi_steps: int = 100,
    svi_steps: int = 2000,
    num_checkpoints: int = 10,
    optimizer: optax.GradientTransformation | None = None,
    num_warmup: int = 500,
    num_samples: int = 500,
    num_chains: int = 2,
    max_tree_depth: int = 10,
    num_draws: int = 1000,
    num_elbo_particles: int = 1000,
    nuts_max_size: int = 100_000,
    task_metric: Callable[[dict[str, jax.Array], tuple], float] | None = None,
    task_metric_name: str = "task_metric",
    model_options: Mapping[str, Any] | None = None,
) -> ComparisonResult:
    """Fit ``model`` (a :data:`MODELS` name) to ``train`` with each of ``algorithms`` and score them
    all the same way (module docstring).

    Args:
        model: "gmm" (``train`` [N, D]), "cgmm" (``train = (features [N, F], data [N, D])``), or a
            name added with :func:`register_model`.
        train, test: the data, in the model's format; ``test`` (held out) may be None.
        algorithms: names in :data:`ALGORITHMS` or :class:`AlgorithmSpec` (e.g. SVI with another
            optax optimiser); default every algorithm the model supports.
        seed: the run's seed (every algorithm's key derives from it and the algorithm's name).
        cavi_steps, svi_steps: iterations of CAVI / MAP-EM sweeps and of SVI steps (an
            AlgorithmSpec's ``num_steps`` overrides), rounded up to whole chunks of
            ``ceil(steps / num_checkpoints)``; the clock is read between chunks.
        optimizer: the default optax transformation of SVI (Adam, step 1e-2, when None).
        num_warmup, num_samples, num_chains, max_tree_depth: NUTS settings (per chain).
        num_draws: draws from each variational posterior (importance weights, held-out density).
        num_elbo_particles: one-particle estimates in numpyro's Monte-Carlo -ELBO.
        nuts_max_size: NUTS is skipped, with the reason in the row, when the model's size (for the
            mixtures N K D, the terms of one log-density evaluation) is above this.
        task_metric: ``(draws {site: [S, ...]}, test_args) -> float`` (lower is better) in place of
            the model's own (ADE for the mixtures), reported as ``task_metric_name``.
        model_options: keyword arguments of the model's builder (e.g. ``num_components``,
            ``covariance``, ``prior``, ``step_dim``).

    Raises:
        ValueError: an unknown model or algorithm name, an algorithm the model does not support,
            bad settings, or data the model rejects.
    """
    builder = model_builder(model)
    for name, value in (
        ("cavi_steps", cavi_steps),
        ("svi_steps", svi_steps),
        ("num_checkpoints", num_checkpoints),
        ("num_warmup", num_warmup),
        ("num_samples", num_samples),
        ("num_chains", num_chains),
        ("num_draws", num_draws),
        ("num_elbo_particles", num_elbo_particles),
    ):
        if not (isinstance(value, int | np.integer) and value >= 1):
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    spec = builder(train, test, **dict(model_options or {}))
    if task_metric is not None:
        # the metric passed in replaces the model's for every row, the CAVI guide's included
        spec = replace(spec, task_metric=task_metric, task_metric_name=task_metric_name, guide_task_metric=None)
    algos = _resolve(spec, algorithms)
    cfg = _Config(
        seed,
        cavi_steps,
        svi_steps,
        num_checkpoints,
        optimizer,
        num_warmup,
        num_samples,
        num_chains,
        max_tree_depth,
        num_draws,
        num_elbo_particles,
        nuts_max_size,
    )
    fitters = {"cavi": _fit_cavi, "map_em": _fit_cavi, "svi": _fit_svi, "nuts": _fit_nuts}
    scorer = _Scorer(spec)
    results = []
    for algo in algos:
        res = AlgorithmResult(algo.name, algo.method, seed)
        if algo.method == "nuts" and spec.size > nuts_max_size:
            res.status = "skipped"
            res.notes.append(
                f"NUTS skipped: model size {spec.size} (for the mixtures N K D log-density terms) is above "
                f"nuts_max_size={nuts_max_size}; raise it to run NUTS anyway"
            )
            results.append(res)
            continue
        fit_key, score_key = jax.random.split(_key(seed, algo.name))
        fit = fitters[algo.method](spec, algo, cfg, fit_key, res)
        _score(spec, scorer, fit, cfg, score_key, res)
        results.append(res)
    config = {
        "model": model,
        "seed": seed,
        "cavi_steps": cavi_steps,
        "svi_steps": svi_steps,
        "num_checkpoints": num_checkpoints,
        "num_warmup": num_warmup,
        "num_samples": num_samples,
        "num_chains": num_chains,
        "num_draws": num_draws,
        "num_elbo_particles": num_elbo_particles,
        "train_size": (
            int(jax.tree_util.tree_leaves(spec.train_args)[0].shape[0]) if spec.train_size is None else spec.train_size
        ),
        "test_size": None if spec.test_args is None else int(jax.tree_util.tree_leaves(spec.test_args)[0].shape[0]),
        "model_options": {k: v for k, v in (model_options or {}).items() if isinstance(v, int | float | str)},
        "devices": str(jax.devices()[0]),
    }
    return ComparisonResult(model, results, spec.task_metric_name, config)


# --- output -------------------------------------------------------------------------------------------


def _cell(value: Any) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return "n/a"
        return f"{value:.4g}" if abs(value) < 1e5 else f"{value:.6g}"
    return str(value)


def format_markdown(result: ComparisonResult) -> str:
    """The comparison table as Markdown ("n/a" where an algorithm has no such score; the notes
    column says why), with the run's settings above it."""
    rows = result.table()
    cols = [c for c in rows[0] if c != "objective"] if rows else []
    cfg = result.config
    lines = [
        f"## Inference comparison: {result.model}",
        "",
        f"seed {cfg['seed']}, train {cfg['train_size']}, test {cfg['test_size']}, device {cfg['devices']}; "
        "times in seconds, compile apart from run; losses in nats (lower is better), "
        "heldout_ll and elpd_loo in nats (higher is better)",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "|".join("---" for _ in cols) + "|",
    ]
    for row in rows:
        lines.append("| " + " | ".join(_cell(row[c]).replace("|", "/") for c in cols) + " |")
    lines += ["", "Objectives:"] + [f"- {r['algorithm']}: {r['objective']}" for r in rows if r["objective"]]
    return "\n".join(lines) + "\n"


def write_csv(result: ComparisonResult, path: str | os.PathLike[str]) -> Path:
    """The table as CSV (empty cells where a score is missing)."""
    rows = result.table()
    path = Path(path)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else list(COLUMNS))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()})
    return path


def plot_elbo(result: ComparisonResult, path: str | os.PathLike[str]) -> Path:
    """-ELBO (each algorithm's own loss) against run time and against iterations, one line per VI
    algorithm; point estimates (MAP-EM, AutoDelta: -log p(data, θ̂), not a bound) dashed. Saves a PNG."""
    fig, (ax_t, ax_i) = plt.subplots(1, 2, figsize=(11, 4.5))
    finals, firsts = [], []
    for r in result.results:
        if r.trace_loss.size == 0:
            continue
        style = "--" if r.method == "map_em" or "AutoDelta" in r.objective else "-"
        ax_t.plot(r.trace_seconds, r.trace_loss, style, marker="o", ms=3, label=r.algorithm)
        losses = r.losses
        if r.method == "svi" and losses.size > 50:
            # one-particle SVI losses are noisy: a running mean over 2 % of the run shows the trend
            width = losses.size // 50
            losses = np.convolve(losses, np.ones(width) / width, mode="valid")
        ax_i.plot(np.arange(r.losses.size - losses.size + 1, r.losses.size + 1), losses, style, lw=1, label=r.algorithm)
        finals.append(float(np.nanmin(r.trace_loss)))
        firsts.append(float(r.trace_loss[0]))
    if finals:
        # the first steps of SVI can be far above the end; keep the endgame readable
        low, high = min(finals), max(max(firsts), max(finals))
        pad = 0.05 * (high - low) + 1e-9
        for ax in (ax_t, ax_i):
            ax.set_ylim(low - pad, high + pad)
    ax_t.set_xlabel("run time, compilation excluded (s)")
    ax_i.set_xlabel("iteration (SVI: running mean)")
    for ax in (ax_t, ax_i):
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())  # minor labels of a log axis collide
        ax.set_ylabel("-ELBO (nats)")
        ax.grid(alpha=0.3)
    if finals:
        ax_i.legend(fontsize=8)
    else:
        ax_t.text(0.5, 0.5, "no VI algorithm in this comparison", ha="center", transform=ax_t.transAxes)
    fig.suptitle(f"{result.model}: -ELBO against time and iterations (dashed: MAP, -log p(data, θ̂))")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def write_outputs(result: ComparisonResult, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """Writes ``compare_<model>.csv``, ``compare_<model>.md`` and ``compare_<model>_elbo.png`` into
    ``out_dir`` (created); returns their paths by kind ("csv", "markdown", "plot")."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"compare_{result.model}"
    md = out / f"{stem}.md"
    md.write_text(format_markdown(result))
    return {
        "csv": write_csv(result, out / f"{stem}.csv"),
        "markdown": md,
        "plot": plot_elbo(result, out / f"{stem}_elbo.png"),
    }


__all__ = [
    "ALGORITHMS",
    "COLUMNS",
    "MODELS",
    "AlgorithmResult",
    "AlgorithmSpec",
    "ComparisonResult",
    "ModelSpec",
    "cgmm_spec",
    "collapsed_model",
    "enumerated_log_joint",
    "format_markdown",
    "gmm_spec",
    "mixture_ade",
    "monte_carlo_neg_elbo",
    "plot_elbo",
    "prior_medians",
    "register_model",
    "run_comparison",
    "unscoped_plates",
    "write_csv",
    "write_outputs",
]
