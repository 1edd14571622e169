"""The trajectory mixtures in the inference comparison: the GMM and the cGMM as
:class:`~navsds.evaluation.compare.registry.ModelSpec` (registered as ``gmm`` and ``cgmm``), their
task metric (the pooled ADE) and their data from scenes."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from functools import partial
from typing import Any, Literal

import jax
import jax.numpy as jnp

from navsds.datasets.types import Scene
from navsds.evaluation.compare.registry import ModelSpec, TaskMetric, register_model
from navsds.evaluation.trajectory_splits import SplitConfig, split_agents
from navsds.inference.cavi import CAVI
from navsds.inference.guides.gmm import GMMGuide
from navsds.models.conditional import ConditionalGMM, standardise
from navsds.models.mixtures import (
    GMM,
    GMMPrior,
    component_distribution,
    empirical_prior,
    flatten_future,
    mixture_log_likelihood,
)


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
    :func:`navsds.evaluation.metrics.displacement_error`), averaged over draws, steps and agents (metres).

    Args:
        log_weights: [S, K] or, per agent, [S, N, K] normalised log weights.
        means: [S, K, D] or [S, N, K, D] flattened component means, ``step_dim`` features per step
            (positions first).
        truth: [N, D] flattened true futures in the same layout.
    """
    if truth.shape[1] % step_dim:
        raise ValueError(f"truth has {truth.shape[1]} features, not a multiple of step_dim={step_dim}")
    return float(_mixture_ade(jnp.asarray(log_weights), jnp.asarray(means), jnp.asarray(truth), step_dim))


def gmm_spec(
    train: jax.Array,
    test: jax.Array | None = None,
    *,
    num_components: int = 2,
    covariance: Literal["full", "diag"] = "diag",
    prior: GMMPrior | None = None,
    step_dim: int | None = 2,
    task_metric: TaskMetric | None = None,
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
    task_metric: TaskMetric | None = None,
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
    scenes: Sequence[Scene],
    *,
    seed: int = 0,
    agent_type: str = "pedestrian",
    model: Literal["gmm", "cgmm"] = "gmm",
    num_components: int = 3,
    step_stride: int = 10,
) -> tuple[Any, Any, dict[str, Any]]:
    """(train, test, builder options) of the GMM / cGMM comparison from scenes: the agents of
    ``agent_type`` split as in Table 1 (:func:`~navsds.evaluation.trajectory_splits.split_agents`:
    seeded 0.7 / 0.3, each track in its own frame at its first step), the 90 future positions
    flattened at every ``step_stride``-th step (a stride of 10: 9 positions, 18 dimensions, small
    enough for NUTS); the cGMM's features standardised with the training statistics.

    Returns ``(train, test, options)`` for ``run_comparison(model, train, test, model_options=options)``:
    for the GMM ``train`` [N, D] metres; for the cGMM ``(features [N, F], futures [N, D])``.
    """
    if model not in ("gmm", "cgmm"):
        raise ValueError(f"model must be 'gmm' or 'cgmm', got {model!r}")
    if step_stride < 1:
        raise ValueError(f"step_stride must be >= 1, got {step_stride}")
    split = split_agents(list(scenes), agent_type, SplitConfig(seed=seed))
    every = slice(step_stride - 1, None, step_stride)
    train = flatten_future(jnp.asarray(split.train.positions[:, 1:][:, every]), start=0)
    test = flatten_future(jnp.asarray(split.test.positions[:, 1:][:, every]), start=0)
    options: dict[str, Any] = {"num_components": num_components, "covariance": "diag"}
    if model == "cgmm":
        z_train, scaling = standardise(split.train.features)
        z_test, _ = standardise(split.test.features, scaling)
        return (jnp.asarray(z_train), train), (jnp.asarray(z_test), test), options
    return train, test, options
