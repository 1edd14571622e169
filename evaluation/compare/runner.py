"""Running the inference comparison: every algorithm fitted to one model and data set, then scored
the same way (:func:`run_comparison`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

import jax
import numpy as np
import optax

from navsds.evaluation.compare.fitting import FITTERS, FitSettings, algorithm_key
from navsds.evaluation.compare.registry import AlgorithmSpec, TaskMetric, model_builder, resolve_algorithms
from navsds.evaluation.compare.results import AlgorithmResult, ComparisonResult
from navsds.evaluation.compare.scoring import Scorer, score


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
    task_metric: TaskMetric | None = None,
    task_metric_name: str = "task_metric",
    model_options: Mapping[str, Any] | None = None,
) -> ComparisonResult:
    """Fit ``model`` (a registered name, :data:`~navsds.evaluation.compare.registry.MODELS`) to
    ``train`` with each of ``algorithms`` and score them all the same way (:doc:`/evaluation`).

    Args:
        model: "gmm" (``train`` [N, D]), "cgmm" (``train = (features [N, F], data [N, D])``),
            "rslds", "slots", or a name added with
            :func:`~navsds.evaluation.compare.registry.register_model`.
        train, test: the data, in the model's format; ``test`` (held out) may be None.
        algorithms: names in :data:`~navsds.evaluation.compare.registry.ALGORITHMS` or
            :class:`~navsds.evaluation.compare.registry.AlgorithmSpec` (e.g. SVI with another optax
            optimiser); default every algorithm the model supports.
        seed: the run's seed (every algorithm's key derives from it and the algorithm's name).
        cavi_steps, svi_steps: iterations of CAVI / MAP-EM sweeps and of SVI steps (an
            AlgorithmSpec's ``num_steps`` overrides), rounded up to whole chunks of
            ``ceil(steps / num_checkpoints)``; the clock is read between chunks.
        optimizer: the default optax transformation of SVI (Adam, step 1e-2, when None).
        num_warmup, num_samples, num_chains, max_tree_depth: NUTS settings (per chain).
        num_draws: draws from each variational posterior (importance weights, held-out density).
        num_elbo_particles: one-particle estimates in numpyro's Monte Carlo -ELBO.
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
    algos = resolve_algorithms(spec, algorithms)
    settings = FitSettings(
        cavi_steps, svi_steps, num_checkpoints, optimizer, num_warmup, num_samples, num_chains, max_tree_depth
    )
    scorer = Scorer(spec)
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
        fit_key, score_key = jax.random.split(algorithm_key(seed, algo.name))
        fit = FITTERS[algo.method](spec, algo, settings, fit_key, res)
        score(spec, scorer, fit, num_draws, num_elbo_particles, score_key, res)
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
