"""The paper's Table 1: GMM, cGMM and rSLDS variants predicting vehicle and pedestrian futures, every
model scored by the same metrics on its own horizon (``paper``) and on the steps all of them predict
(``common``). The protocol, the models and the files written: :doc:`/evaluation`, "Table 1".

Deprecated here, kept for one release: ``split_agents``, ``trajectory_set`` and ``AgentSplit`` (now
in :mod:`navsds.evaluation.trajectory_splits`)."""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from navsds.datasets.scene_checks import NO_EGO, skip_message
from navsds.datasets.sources import SourceReport
from navsds.datasets.types import Scene
from navsds.evaluation.metrics import (
    displacement_error,
    hdr_mass,
    negative_log_likelihood,
    normalized_calibration_error,
)
from navsds.evaluation.outputs import RunProgress, fingerprint_scenes, replacing, write_csv, write_text
from navsds.evaluation.plots import plot_ade_by_step, plot_calibration, plot_trajectory_fans
from navsds.evaluation.predictors import (
    ConditionalGMMPredictor,
    GMMPredictor,
    Prediction,
    SLDSPredictor,
)
from navsds.evaluation.trajectory_splits import AgentSplit, SplitConfig, split_agents, trajectory_set
from navsds.models.slds_transitions import RecurrentOnlyTransitions, RecurrentTransitions
from navsds.models.trajectory_mixture import TrajectoryMixture

log = logging.getLogger(__name__)

#: Column order of the table (and names in the CSV), exactly as the paper's.
MODELS = ("GMM", "cGMM", "rSLDS-ro", "rSLDS", "rSLDS-c10", "rSLDS-c50")
#: Rows of the table and metric names in the CSV.
METRICS = ("ADE", "NCE", "FDE", "NLL", "coverage90")
AGENT_TYPES = ("vehicle", "pedestrian")
CSV_COLUMNS = ("agent_type", "model", "metric", "horizon", "value", "n_train", "n_test")
#: Sampled futures drawn per agent in the fan figure.
FAN_SAMPLES = 30


@dataclass(frozen=True)
class Table1Config(SplitConfig):
    """Sizes and iteration counts of a Table 1 run (defaults: the paper's K = 10 and 300 samples);
    the data fields are :class:`~navsds.evaluation.trajectory_splits.SplitConfig`'s.

    Attributes:
        steps: track length (91 = 9.1 s at 10 Hz).
        dt: the time step the data must have, seconds.
        train_fraction, seed: the split (and every random key of the run).
        vehicles: "all" fully valid vehicles, or only each scene's "ego" (the paper's WOMD choice).
        num_components: K of the GMM and cGMM. num_states: K of the rSLDS.
        contexts: context steps of rSLDS-c10 and rSLDS-c50.
        common_start: first step of the common horizon (the longest context).
        rslds_emissions: "observed" (recurrent ARHMM over the measured state, exact EM) or "latent".
        num_samples: sampled futures per agent; summary_components: K of the per-step summary.
        num_fans: test agents drawn in the fan figures.
        hdr_draws: Monte Carlo draws per agent-step for the HDR mass behind coverage90 and the
            calibration curve (:func:`~navsds.evaluation.metrics.hdr_mass`).
    """

    dt: float = 0.1
    num_components: int = 10
    num_states: int = 10
    gmm_sweeps: int = 60
    gmm_restarts: int = 2
    cgmm_steps: int = 500
    rslds_iters: int = 20
    rslds_restarts: int = 2
    rslds_emissions: Literal["observed", "latent"] = "observed"
    contexts: tuple[int, int] = (10, 50)
    common_start: int = 50
    num_samples: int = 300
    summary_components: int = 10
    summary_iters: int = 20
    num_fans: int = 3
    hdr_draws: int = 2000
    agent_types: tuple[str, ...] = AGENT_TYPES
    models: tuple[str, ...] = MODELS

    @classmethod
    def quick(cls, **overrides: Any) -> Table1Config:
        """A smaller run (fewer components, iterations, samples and coverage draws) for smoke tests and demos."""
        base = dict(
            num_components=5,
            num_states=4,
            gmm_sweeps=40,
            gmm_restarts=2,
            cgmm_steps=300,
            rslds_iters=8,
            rslds_restarts=1,
            num_samples=100,
            summary_components=3,
            hdr_draws=500,
        )
        base.update(overrides)
        return cls(**base)

    def __post_init__(self) -> None:
        super().__post_init__()
        unknown = set(self.models) - set(MODELS)
        if unknown:
            raise ValueError(f"models: unknown {sorted(unknown)}; choose from {MODELS}")
        bad_types = set(self.agent_types) - set(AGENT_TYPES)
        if bad_types:
            raise ValueError(f"agent_types: unknown {sorted(bad_types)}; choose from {AGENT_TYPES}")
        if not 1 <= self.common_start < self.steps:
            raise ValueError(f"common_start must be in [1, {self.steps - 1}], got {self.common_start}")
        if max(self.contexts) > self.common_start:
            raise ValueError(f"common_start ({self.common_start}) must be >= every context {self.contexts}")
        if self.hdr_draws < 1:
            raise ValueError(f"hdr_draws must be >= 1, got {self.hdr_draws}")

    def context(self, model: str) -> int:
        return {"rSLDS-c10": self.contexts[0], "rSLDS-c50": self.contexts[1]}.get(model, 1)


def _check_dt(scenes: Sequence[Scene], dt: float) -> None:
    for scene in scenes:
        if abs(scene.tracks.dt - dt) > 1e-6:
            raise ValueError(
                f"scene {scene.id!r} ({scene.source}): time step {scene.tracks.dt} s, Table 1 needs "
                f"{dt} s (resample it, or choose other data)"
            )


def _predictor(name: str, config: Table1Config) -> Any:
    if name == "GMM":
        return GMMPredictor(config.num_components, "full", config.gmm_sweeps, config.gmm_restarts)
    if name == "cGMM":
        return ConditionalGMMPredictor(config.num_components, config.gmm_sweeps, config.gmm_restarts, config.cgmm_steps)
    transitions = RecurrentOnlyTransitions() if name == "rSLDS-ro" else RecurrentTransitions()
    return SLDSPredictor(
        config.num_states,
        transitions,
        config.rslds_emissions,
        config.rslds_iters,
        config.rslds_restarts,
        config.num_samples,
        config.summary_components,
        config.summary_iters,
    )


def _fit_key(name: str) -> str:
    """Models that share one fit: every context of the recurrent rSLDS."""
    return "rSLDS" if name.startswith("rSLDS-c") else name


class ModelResult(NamedTuple):
    """One model's scores on one agent type: rows of the CSV and the per-step curves."""

    rows: list[dict[str, Any]]
    ade_by_step: np.ndarray  # [H] on the model's own horizon
    first_step: int
    calibration: tuple[np.ndarray, np.ndarray]  # nominal levels, empirical coverage
    prediction: Prediction


def padded_prediction(
    prediction: Prediction, steps: int, num_agents: int, num_components: int
) -> tuple[TrajectoryMixture, np.ndarray]:
    """The prediction on the full horizon (steps 1..steps-1) for ``num_agents`` agents and
    ``num_components`` components, with the [num_agents, steps-1] mask of what it really predicts.

    Why: every model, context and agent type then has one array shape, so the metrics compile once
    for the whole table instead of once per (model, horizon, agent type). Padded entries are a unit
    Gaussian of weight 1 (padded steps and agents) or components of weight 0 (padded K); the mask
    keeps them out of every average.
    """
    mix = prediction.mixture
    a, h, k = mix.weights.shape
    lead = prediction.first_step - 1
    if lead + h != steps - 1 or a > num_agents or k > num_components:
        raise ValueError(
            f"cannot pad a prediction of {a} agents x steps {lead + 1}..{lead + h} x {k} components to "
            f"{num_agents} x 1..{steps - 1} x {num_components}"
        )
    pad = ((0, num_agents - a), (lead, 0), (0, num_components - k))
    real = jnp.pad(jnp.ones((a, h, k), bool), pad)
    filler = jnp.zeros((num_agents, steps - 1, num_components), bool).at[:, :, 0].set(True)
    filler = filler & ~jnp.pad(jnp.ones((a, h), bool), pad[:2])[..., None]
    weights = jnp.pad(mix.weights, pad) + filler.astype(mix.weights.dtype)
    means = jnp.pad(mix.means, (*pad, (0, 0)))
    eye = jnp.eye(2, dtype=mix.covariances.dtype)
    covs = jnp.where(real[..., None, None], jnp.pad(mix.covariances, (*pad, (0, 0), (0, 0))), eye)
    valid = np.zeros((num_agents, steps - 1), bool)
    valid[:a, lead:] = True
    return TrajectoryMixture(weights, means, covs), valid


def score(
    name: str,
    agent_type: str,
    prediction: Prediction,
    split: AgentSplit,
    config: Table1Config,
    rng_key: jax.Array,
    num_agents: int | None = None,
) -> ModelResult:
    """The table's metrics on both horizons, the per-step ADE and the calibration curve. Scored on
    the padded full horizon (:func:`padded_prediction`, ``num_agents`` rows) with masks."""
    a = split.test.num_agents
    num_agents = a if num_agents is None else num_agents
    components = max(config.num_components, config.summary_components)
    mix, valid = padded_prediction(prediction, config.steps, num_agents, components)
    truth = np.zeros((num_agents, config.steps - 1, 2))
    truth[:a] = split.test.positions[:, 1:]
    truth = jnp.asarray(truth)
    # per agent-step once; each horizon (and the calibration curve) is a masked mean of these
    de = np.asarray(displacement_error(mix, truth))
    per_step_values = {
        "ADE": de,
        "NCE": np.asarray(normalized_calibration_error(mix, truth)),
        "NLL": np.asarray(negative_log_likelihood(mix, truth)),
    }
    # inside the u-region iff mass <= u
    mass = np.asarray(hdr_mass(mix, truth, jax.random.fold_in(rng_key, 1), config.hdr_draws))
    per_step_values["coverage90"] = (mass <= 0.9).astype(float)
    step = np.arange(1, config.steps)
    rows: list[dict[str, Any]] = []
    for horizon, start in (("paper", prediction.first_step), ("common", config.common_start)):
        scored = valid & (step >= start)
        values = {name: float(v[scored].mean()) for name, v in per_step_values.items()}
        values["FDE"] = float(de[:a, -1].mean())  # every track is valid to the last step
        for metric in METRICS:
            rows.append(
                {
                    "agent_type": agent_type,
                    "model": name,
                    "metric": metric,
                    "horizon": horizon,
                    "value": values[metric],
                    "n_train": split.train.num_agents,
                    "n_test": a,
                }
            )
    per_step = de[:a, prediction.first_step - 1 :].mean(axis=0)
    levels = np.linspace(0.05, 0.95, 19)
    empirical = (mass[valid][None, :] <= levels[:, None]).mean(axis=1)
    return ModelResult(rows, per_step, prediction.first_step, (levels, empirical), prediction)


@dataclass
class Table1Result:
    """Everything a run produced (also written to ``out_dir``)."""

    rows: list[dict[str, Any]] = field(default_factory=list)
    counts: dict[str, dict[str, int]] = field(default_factory=dict)
    files: list[str] = field(default_factory=list)
    data: SourceReport | None = None
    resumed: int = 0


def format_markdown(result: Table1Result, config: Table1Config, title: str) -> str:
    """``table1.md``: per agent type and horizon, rows = metrics, columns = models."""
    lines = [
        f"# Table 1 — {title}",
        "",
        f"Tracks of {config.steps} steps at {config.dt} s, split {config.train_fraction:g} / "
        f"{1 - config.train_fraction:g} (seed {config.seed}), egocentric frames at the first step; "
        f"vehicles: {config.vehicles}. GMM / cGMM K = {config.num_components}; rSLDS K = {config.num_states} "
        f"({config.rslds_emissions} state), {config.num_samples} sampled futures summarised per step by "
        f"{config.summary_components}-component mixtures.",
        "",
        "Horizon `paper`: every model on its own horizon (the paper's comparison: rSLDS-c10 and -c50 predict "
        f"only steps {config.contexts[0]}.. and {config.contexts[1]}.., which flatters them). Horizon `common`: "
        f"every model on steps {config.common_start}..{config.steps - 1}, which all of them predict.",
        "",
        "ADE, FDE, NCE in metres (mixture-weighted), NLL in nats per step (2-D position), coverage90 = share "
        "of true positions inside the 90 % highest-density region (nominal 0.9).",
        "",
    ]
    by_key = {(r["agent_type"], r["model"], r["metric"], r["horizon"]): r for r in result.rows}
    for agent_type in config.agent_types:
        models = [m for m in config.models if (agent_type, m, "ADE", "paper") in by_key]
        if not models:
            continue
        any_row = by_key[(agent_type, models[0], "ADE", "paper")]
        for horizon in ("paper", "common"):
            lines += [
                f"## {agent_type}s — horizon {horizon} (train {any_row['n_train']}, test {any_row['n_test']})",
                "",
                "| metric | " + " | ".join(models) + " |",
                "|---" * (len(models) + 1) + "|",
            ]
            for metric in METRICS:
                cells = [f"{by_key[(agent_type, m, metric, horizon)]['value']:.3f}" for m in models]
                lines.append(f"| {metric} | " + " | ".join(cells) + " |")
            lines.append("")
    for agent_type, counts in result.counts.items():
        lines.append(f"Selection of {agent_type}s: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    if result.data is not None:
        lines += ["", "Data: " + result.data.describe()]
    return "\n".join(lines) + "\n"


def run_table1(
    scenes: Sequence[Scene],
    out_dir: str | os.PathLike[str],
    config: Table1Config | None = None,
    test_scenes: Sequence[Scene] | None = None,
    title: str = "",
    progress: bool = True,
    on_model: Callable[[str, str], None] | None = None,
    data: SourceReport | None = None,
    resume: bool = False,
) -> Table1Result:
    """Fit and score every model of ``config.models`` for every agent type; write the outputs to
    ``out_dir`` as each model finishes: ``table1.csv`` (long form), ``table1.md`` and per agent type
    ``ade_by_step_<type>.png``, ``calibration_<type>.png`` and ``fans_<type>.png``, each file replaced
    whole, so an interruption leaves the last complete one.

    Every (agent type, model) is a unit of work saved under ``out_dir/.progress/table1`` as it
    finishes (:class:`~navsds.evaluation.outputs.RunProgress`); with ``resume`` the units
    an earlier run of the same settings and data finished are read back instead of computed, and the
    outputs are the same bytes an uninterrupted run writes (every unit has its own seeded keys; a
    model whose shared fit, rSLDS for rSLDS-c10 / -c50, was restored fits it again from its key).

    Args:
        scenes: training scenes (and test scenes, split by the seed, when ``test_scenes`` is None).
        test_scenes: scenes to test on, all of them (no split).
        on_model: called with (agent type, model) before each model computed (e.g. for logging).
        data: what reading the scenes did (files read, skipped as unreadable), for ``table1.md``.
        resume: continue the run whose units ``out_dir`` holds.

    Raises:
        ValueError: a scene with another time step, too few tracks of a type, the cGMM on scenes
            without an ego (its features are in the ego's frame), or ``resume`` on a run of other
            settings or data.
    """
    config = config or Table1Config()
    scenes = list(scenes)
    test_scenes = None if test_scenes is None else list(test_scenes)
    _check_dt(scenes + (test_scenes or []), config.dt)
    if "cGMM" in config.models:
        _check_ego(scenes + (test_scenes or []))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fingerprint = {
        "run": "table1",
        "config": dataclasses.asdict(config),
        "scenes": fingerprint_scenes(scenes),
        "test_scenes": fingerprint_scenes(test_scenes),
    }
    units = RunProgress(out, "table1", fingerprint, resume)
    result = Table1Result(data=data)
    key = jax.random.PRNGKey(config.seed)
    bar = tqdm(total=len(config.agent_types) * len(config.models), desc="Table 1", unit="model", disable=not progress)
    # every split first: one padded test size for all agent types, so the metrics compile once
    splits = {t: split_agents(scenes, t, config, test_scenes) for t in config.agent_types}
    num_agents = max(s.test.num_agents for s in splits.values())
    try:
        for a_index, agent_type in enumerate(config.agent_types):
            split = splits[agent_type]
            result.counts[agent_type] = split.counts
            log.info("%s: %d train, %d test tracks", agent_type, split.train.num_agents, split.test.num_agents)
            fits: dict[str, Any] = {}
            scored: dict[str, ModelResult] = {}
            fans = min(config.num_fans, split.test.num_agents)
            for m_index, name in enumerate(config.models):
                bar.set_postfix_str(f"{agent_type} {name}")
                unit = f"{agent_type}-{name}"
                if units.done(unit):
                    scored[name] = _restore(*units.load(unit))
                else:
                    if on_model is not None:
                        on_model(agent_type, name)
                    model_key = jax.random.fold_in(jax.random.fold_in(key, a_index), m_index)
                    predictor = _predictor(name, config)
                    fit_name = _fit_key(name)
                    if fit_name not in fits:
                        fit_key = jax.random.fold_in(jax.random.fold_in(key, 100 + a_index), MODELS.index(fit_name))
                        fits[fit_name] = predictor.fit(split.train, fit_key)
                    prediction = predictor.predict(fits[fit_name], split.test, config.context(name), model_key)
                    computed = score(name, agent_type, prediction, split, config, model_key, num_agents)
                    rows, arrays = computed.rows, _unit_arrays(computed, fans)
                    units.save(unit, rows, arrays)
                    # the figures draw from the saved form, so a resumed run draws the same
                    scored[name] = _restore(rows, arrays)
                result.rows += scored[name].rows
                write_csv(out / "table1.csv", result.rows, CSV_COLUMNS)
                write_text(out / "table1.md", format_markdown(result, config, title))
                bar.update()
            result.files += _figures(agent_type, scored, split, config, out)
    finally:
        bar.close()
    result.resumed = units.restored
    if units.restored:
        log.info("resumed: %d of %d models read back from %s", units.restored, bar.total, units.folder)
    result.files = [str(out / "table1.csv"), str(out / "table1.md"), *result.files]
    return result


def _check_ego(scenes: Sequence[Scene]) -> None:
    missing = [s for s in scenes if s.tracks.ego_index is None]
    if missing:
        shown = "; ".join(skip_message(s, "no ego") for s in missing[:3])
        raise ValueError(
            f"the cGMM conditions on each agent's initial pose in its scene's ego frame, and {len(missing)} of "
            f"{len(scenes)} scenes have none ({shown}{'; ...' if len(missing) > 3 else ''}): {NO_EGO}. "
            "Leave the cGMM out (--models GMM rSLDS-ro rSLDS rSLDS-c10 rSLDS-c50) for such data"
        )


def _unit_arrays(result: ModelResult, fans: int) -> dict[str, np.ndarray]:
    """What the figures need of one model's result, as arrays: the per-step ADE, the calibration
    curve and the prediction of the first ``fans`` test agents (samples as many as a fan draws)."""
    mix = subset_prediction(result.prediction, slice(0, fans))
    arrays = {
        "ade_by_step": np.asarray(result.ade_by_step),
        "first_step": np.asarray(result.first_step),
        "levels": np.asarray(result.calibration[0]),
        "coverage": np.asarray(result.calibration[1]),
        "weights": np.asarray(mix.mixture.weights),
        "means": np.asarray(mix.mixture.means),
        "covariances": np.asarray(mix.mixture.covariances),
        "step_mixtures": np.asarray(mix.step_mixtures),
    }
    if mix.samples is not None:
        arrays["samples"] = np.asarray(mix.samples[:, :FAN_SAMPLES])
    return arrays


def _restore(rows: list[dict[str, Any]], arrays: dict[str, np.ndarray]) -> ModelResult:
    """A :class:`ModelResult` from a unit's saved rows and arrays (its prediction: the fan agents')."""
    first = int(arrays["first_step"])
    prediction = Prediction(
        TrajectoryMixture(arrays["weights"], arrays["means"], arrays["covariances"]),
        first,
        arrays.get("samples"),
        bool(arrays["step_mixtures"]),
    )
    return ModelResult(rows, arrays["ade_by_step"], first, (arrays["levels"], arrays["coverage"]), prediction)


def _figures(
    agent_type: str, scored: dict[str, ModelResult], split: AgentSplit, config: Table1Config, out: Path
) -> list[str]:
    curves = {
        name: (np.arange(r.first_step, r.first_step + len(r.ade_by_step)) * config.dt, r.ade_by_step)
        for name, r in scored.items()
    }
    calib = {name: r.calibration for name, r in scored.items()}
    preds = {name: r.prediction for name, r in scored.items()}
    n = min(config.num_fans, split.test.num_agents)
    paths = [out / f"{kind}_{agent_type}.png" for kind in ("ade_by_step", "calibration", "fans")]
    # each written beside its file and renamed onto it: a Ctrl-C mid-figure keeps the last whole one
    with replacing(paths[0]) as tmp:
        plot_ade_by_step(curves, tmp, title=f"{agent_type}s: ADE by horizon")
    with replacing(paths[1]) as tmp:
        plot_calibration(calib, tmp, title=f"{agent_type}s: calibration")
    with replacing(paths[2]) as tmp:
        plot_trajectory_fans(
            np.asarray(split.test.positions[:n]),
            {k: subset_prediction(p, slice(0, n)) for k, p in preds.items()},
            tmp,
            title=f"{agent_type}s: test agents",
            max_samples=FAN_SAMPLES,
        )
    return [str(p) for p in paths]


def subset_prediction(prediction: Prediction, index: slice | np.ndarray) -> Prediction:
    """The prediction of a subset of agents."""
    mix = TrajectoryMixture(*(v[index] for v in prediction.mixture))
    samples = None if prediction.samples is None else prediction.samples[index]
    return Prediction(mix, prediction.first_step, samples, prediction.step_mixtures)


__all__ = [
    "AGENT_TYPES",
    "CSV_COLUMNS",
    "METRICS",
    "MODELS",
    "AgentSplit",
    "ModelResult",
    "Table1Config",
    "Table1Result",
    "format_markdown",
    "padded_prediction",
    "run_table1",
    "score",
    "split_agents",
    "subset_prediction",
    "trajectory_set",
]
