"""The occlusion benchmark (issue 7): how well do beliefs about hidden pedestrians match the truth?

Per scene: the sensor (:func:`~navsds.models.scene.scene_inputs`, the model's visibility) reports only
the pedestrians the ego can see; the slot filter (``slots``) and two baselines (``unaware``,
``fixed_prior``: :mod:`navsds.evaluation.occlusion_baselines`) see only those reports, and are scored
against the slot labels (:mod:`navsds.evaluation.slot_labels`) by :mod:`navsds.evaluation.occlusion_metrics`.
Scenes without an ego or without pedestrians are skipped and counted. ``occlusion.csv``
(``scene,method,metric,value``) and ``occlusion.md`` are rewritten after every scene. The methods, the
matching and the metrics: ``docs/models/occlusion.rst``, "The occlusion benchmark".
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np
from tqdm import tqdm

from navsds.datasets.types import Scene
from navsds.evaluation.occlusion_baselines import SlotBeliefs, baseline_beliefs
from navsds.evaluation.occlusion_metrics import METRICS, belief_scores, metric_value
from navsds.evaluation.outputs import write_csv, write_text
from navsds.evaluation.slot_figures import animate_slot_beliefs, plot_slot_beliefs
from navsds.evaluation.slot_labels import agent_reports, occupancy_rate, scorable, slot_labels, with_prior_exists
from navsds.inference.slot_filter import SlotFilter
from navsds.models.association import PedestrianSlots
from navsds.models.scene import SceneModel
from navsds.models.visibility import OcclusionPolygons, Visibility

METHODS = ("slots", "unaware", "fixed_prior")
CSV_COLUMNS = ("scene", "method", "metric", "value")


def default_model(num_objects: int = 8, visibility: Visibility | None = None) -> SceneModel:
    """The benchmark's scene model: the synthetic scenes have 8 vehicles besides the ego; on WOMD most
    occluders lie beyond the 8 closest boxes, so pass 30 there. ``visibility`` defaults to
    ``OcclusionPolygons()``."""
    slots = PedestrianSlots(visibility=OcclusionPolygons() if visibility is None else visibility)
    return SceneModel(slots, num_objects=num_objects)


@functools.lru_cache(maxsize=4)
def _runner(model: SceneModel):
    # one compile per model: every scene has the same N and L (T may differ: one compile per T)
    return jax.jit(SlotFilter(model).run)


def score_scene(
    scene: Scene, model: SceneModel, methods: Sequence[str] = METHODS
) -> tuple[dict[str, dict[str, tuple[float, float]]], dict[str, Any]]:
    """Score one scene (it must have an ego and pedestrians).

    Returns:
        ``({method: {metric: (sum, count)}}, extras)`` where the scene's value of a metric is
        ``sum / count`` (``sum`` for the counts) and ``extras`` holds the inputs, truth and the
        ``slots`` filter output (for the figure).
    """
    labels = slot_labels(scene, model)
    inputs, truth, valid = labels.inputs, labels.truth, labels.valid
    out = jax.tree_util.tree_map(np.asarray, _runner(model)(inputs))
    t_count = out.p_exists.shape[0]
    prior = labels.prior
    p0 = np.asarray(prior.p_exists)
    mean0, cov0 = np.asarray(prior.mean)[:, :2], np.asarray(prior.cov)[:, :2, :2]
    ped = np.asarray(truth.pedestrian_index)
    pos, ped_valid = scene.tracks.positions[ped], scene.tracks.valid[ped]  # [P, T, 2], [P, T]

    reports = agent_reports(inputs, truth)
    reveal = {
        i: reports[int(ped[i])][0][0] for i in np.flatnonzero(labels.target) if int(ped[i]) in reports
    }  # target row -> reveal step

    # the filter's slot that gets each revealed target: its report's largest association
    slot_gets = {}
    for i, r in reveal.items():
        l_slot = int(np.flatnonzero(truth.slot_agent[r] == ped[i])[0])
        m = int(np.argmax(out.assoc[r, l_slot]))
        if out.assoc[r, l_slot, m] > 0.5:  # else the filter explained the report as clutter: no slot has it
            slot_gets[int(ped[i])] = m
    beliefs = {"slots": SlotBeliefs(out.p_exists, out.mean, out.cov, slot_gets)}
    obs_std = model.pedestrians.association.obs_std
    for kind in ("unaware", "fixed_prior"):
        beliefs[kind] = baseline_beliefs(kind, reports, (p0, mean0, cov0), valid, t_count, obs_std)
    scores = {
        method: belief_scores(beliefs[method], labels, pos, ped_valid, reveal, belief_before_report=method != "unaware")
        for method in methods
    }
    extras = {
        "inputs": inputs, "truth": truth, "output": out, "occupied": labels.occupied, "reveal": reveal,
        "caught": slot_gets,
    }
    return scores, extras


# --------------------------------------------------------------------------------------------------
# Tables and the run


def _rows(per_scene: dict[str, dict], counts: dict[str, int]) -> list[dict]:
    rows = []
    pooled: dict[tuple[str, str], list[float]] = {}
    for scene_id, scores in per_scene.items():
        for method, metrics in scores.items():
            for metric in METRICS:
                total, count = metrics[metric]
                value = metric_value(metric, total, count, metrics["revealed"][0])
                rows.append({"scene": scene_id, "method": method, "metric": metric, "value": value})
                acc = pooled.setdefault((method, metric), [0.0, 0.0])
                acc[0] += total
                acc[1] += count
    overall = [
        {
            "scene": "all",
            "method": method,
            "metric": metric,
            "value": metric_value(metric, *pooled[(method, metric)], pooled[(method, "revealed")][0]),
        }
        for method in METHODS
        for metric in METRICS
        if (method, metric) in pooled
    ]
    overall += [{"scene": "all", "method": "all", "metric": k, "value": float(v)} for k, v in counts.items()]
    return overall + rows


def _write(rows: list[dict], out_dir: Path, counts: dict[str, int]) -> None:
    write_csv(out_dir / "occlusion.csv", rows, CSV_COLUMNS, float_format="")
    table: dict[str, dict[tuple[str, str], float]] = {}
    for r in rows:
        if r["method"] != "all":
            table.setdefault(r["scene"], {})[(r["metric"], r["method"])] = r["value"]
    methods = [m for m in METHODS if any(m == k[1] for t in table.values() for k in t)]
    lines = ["# Occlusion benchmark", "", ", ".join(f"{k}: {v}" for k, v in counts.items()), ""]
    for scene_id, values in sorted(table.items(), key=lambda kv: kv[0] != "all"):
        lines += [
            f"## {'overall' if scene_id == 'all' else scene_id}",
            "",
            "| metric | " + " | ".join(methods) + " |",
            "|---" * (len(methods) + 1) + "|",
        ]
        for metric in METRICS:
            cells = [f"{values.get((metric, m), math.nan):.4g}" for m in methods]
            lines.append(f"| {metric} | " + " | ".join(cells) + " |")
        lines.append("")
    write_text(out_dir / "occlusion.md", "\n".join(lines))


def run_occlusion(
    scenes: Iterable[Scene],
    out_dir: str | os.PathLike[str],
    model: SceneModel | None = None,
    methods: Sequence[str] = METHODS,
    figure: bool = True,
    progress: bool = True,
    animation: bool = True,
    prior_exists: float | str | None = None,
) -> list[dict]:
    """Score every scene (module docstring) and write ``occlusion.csv`` / ``occlusion.md`` (and,
    with ``figure``, ``slot_beliefs.png`` of the first scene where the slot filter catches a revealed
    target, or failing that the first with a revealed target, and with ``animation`` too,
    ``slot_beliefs.gif``: every step of that scene) to ``out_dir``.

    ``prior_exists``: the slots' t = 0 existence prior, for ``slots`` and ``fixed_prior`` alike: a
    number, ``None`` for the model's own, or ``"fit"``, cross-fitted: the scorable scenes are split
    into two folds by position (even, odd), and each fold is filtered with :func:`occupancy_rate` of the
    other, so no scene's prior has seen its own truth. The priors used are rows ``prior_exists``
    (``prior_exists_even`` / ``_odd`` when fitted) with method ``all``.

    Returns:
        the CSV rows, dicts with keys ``scene, method, metric, value`` (``scene == "all"``: pooled;
        ``method == "all"``: the counts ``scenes_scored``, ``skipped_no_ego``, ``skipped_no_pedestrians``,
        and the priors).
    """
    unknown = set(methods) - set(METHODS)
    if unknown:
        raise ValueError(f"unknown methods {sorted(unknown)}; choose from {METHODS}")
    model = default_model() if model is None else model
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    counts: dict[str, float] = {"scenes_scored": 0, "skipped_no_ego": 0, "skipped_no_pedestrians": 0}
    if prior_exists == "fit":
        scenes = list(scenes)
        scorable_scenes = [scene for scene in scenes if scorable(scene)]
        if len(scorable_scenes) < 2:
            raise ValueError(f"prior_exists='fit' needs at least 2 scenes with an ego and pedestrians, got "
                             f"{len(scorable_scenes)}")
        fold_of = {id(scene): i % 2 for i, scene in enumerate(scorable_scenes)}
        fold_models = [
            with_prior_exists(model, occupancy_rate(scorable_scenes[1 - f::2], model)[0]) for f in (0, 1)
        ]
        counts["prior_exists_even"] = fold_models[0].pedestrians.prior_exists
        counts["prior_exists_odd"] = fold_models[1].pedestrians.prior_exists
    elif isinstance(prior_exists, str):
        raise ValueError(f"prior_exists must be a number in (0, 1), None or 'fit', got {prior_exists!r}")
    else:
        if prior_exists is not None:
            model = with_prior_exists(model, float(prior_exists))
        counts["prior_exists"] = model.pedestrians.prior_exists
    per_scene: dict[str, dict] = {}
    rows: list[dict] = []
    plotted = 0  # the figure's scene so far: 0 none, 1 a revealed target, 2 a revealed target caught
    for scene in tqdm(scenes, desc="occlusion", unit="scene", disable=not progress):
        if scene.tracks.ego_index is None:
            counts["skipped_no_ego"] += 1
        elif len(scene.tracks.roles()[2]) == 0:
            counts["skipped_no_pedestrians"] += 1
        else:
            scene_model = fold_models[fold_of[id(scene)]] if prior_exists == "fit" else model
            scores, extras = score_scene(scene, scene_model, methods)
            key, n = scene.id, 1
            while key in per_scene:  # the same scenario from two sources: keep both rows apart
                n += 1
                key = f"{scene.id}#{n}"
            per_scene[key] = scores
            counts["scenes_scored"] += 1
            # the paper's figure shows a hidden pedestrian the filter believed in before it appeared
            rank = (2 if extras["caught"] else 1) if extras["reveal"] else 0
            if figure and rank > plotted:
                vis = scene_model.visibility
                plot_slot_beliefs(scene, extras["output"], out / "slot_beliefs.png", visibility=vis)
                if animation:
                    animate_slot_beliefs(scene, extras["output"], out / "slot_beliefs.gif", visibility=vis)
                plotted = rank
        rows = _rows(per_scene, counts)
        _write(rows, out, counts)
    return rows


# --------------------------------------------------------------------------------------------------
# Figure


def synthetic_scenes(num_scenes: int = 8, seed: int = 0) -> list[Scene]:
    """The benchmark's default scenes (:func:`~navsds.datasets.synthetic.generate_scenes`)."""
    from navsds.datasets.synthetic import generate_scenes

    return generate_scenes(num_scenes, seed)


__all__ = [
    "CSV_COLUMNS",
    "METHODS",
    "default_model",
    "run_occlusion",
    "score_scene",
    "synthetic_scenes",
]
