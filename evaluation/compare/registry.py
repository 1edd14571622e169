"""What the inference comparison runs: the algorithms (:class:`AlgorithmSpec`) and the models
(:class:`ModelSpec`, built by a registered builder), by name."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import jax
import optax

from navsds.inference.svi import GuideKind

Method = Literal["cavi", "map_em", "svi", "nuts"]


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
TaskMetric = Callable[[dict[str, jax.Array], tuple], float]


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
            guides (False for a plate of size 1, numpyro #1448); else SVI uses
            :func:`~navsds.inference.enumeration.collapsed_model`.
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
    task_metric: TaskMetric | None = None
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
    "rslds": "navsds.evaluation.compare.rslds_spec",
    "slots": "navsds.evaluation.compare.slots_spec",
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
    """Make ``builder(train, test, **options) -> ModelSpec`` available to
    :func:`~navsds.evaluation.compare.runner.run_comparison` as ``name``."""
    if not name or not isinstance(name, str):
        raise ValueError(f"model name must be a non-empty string, got {name!r}")
    MODELS[name] = builder


def resolve_algorithms(spec: ModelSpec, algorithms: Sequence[str | AlgorithmSpec] | None) -> list[AlgorithmSpec]:
    """The algorithms to run on ``spec``: names in :data:`ALGORITHMS` or specs (None: every one the
    model supports, in its order).

    Raises:
        ValueError: an unknown name, an algorithm the model does not support, repeated names.
    """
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
