"""The occlusion benchmark (issue 7): how well do beliefs about hidden pedestrians match the truth?

Per scene (:func:`run_occlusion`): the ground truth is the scene's pedestrians; the sensor model
(:func:`~navsds.models.scene.scene_inputs`, polygon visibility) reports only the pedestrians the
occlusion polygons leave visible, and the methods see only those reports. Scenes without an ego or
without pedestrians are skipped and counted.

Methods
-------
- ``slots``: ours, the :class:`~navsds.inference.slot_filter.SlotFilter` on the reports.
- ``unaware``: an occlusion-unaware tracker. It holds no belief about hidden regions:
  ``P(I_m) = 0`` for every slot until a pedestrian is reported, then the slot it claims (below) has
  ``P = 1`` and its mean is the latest report. Before a pedestrian's first report it has no belief
  about it, so its position error and NLL at reveal are ``+inf``.
- ``fixed_prior``: every slot keeps its t = 0 prior (``P(I_m) = prior_exists`` and the polygon
  prior Gaussian) until a pedestrian is reported; no negative evidence. A reported pedestrian claims a
  slot as for ``unaware`` (``P = 1``, mean = latest report, covariance ``obs_std^2 I``).

Both baselines identify reports perfectly (the sensor's agent identities): at a pedestrian's first
report it claims the unclaimed valid slot whose t = 0 prior gives the report the smallest squared
Mahalanobis distance, if that distance is at most ``GATE`` (else it claims none).

Targets and the slot-to-truth matching
--------------------------------------
- A *target* is a pedestrian that is valid at step 0 and not visible at step 0 (``SceneTruth.new``):
  the pedestrians the hidden slots are about. One seen at step 0 is a tracked object; one whose track
  starts later was not there to be inferred.
- Slot labels (fixed over the episode, as ``I_m`` is): targets are matched greedily, closest pair
  first, to valid slots by the squared Mahalanobis distance of their step-0 position under the slot's
  t = 0 prior Gaussian (the Gaussian fitted to the slot's equal-area piece of its polygon), at most
  one target per slot, gated at ``GATE`` = 9.21 (the 99 % ellipse of a 2-D Gaussian; a piece's
  corners lie at about 2.5 sigma). Slot m is *occupied* (``y_m = 1``) iff a target is matched to it,
  *empty* otherwise. A target beyond the gate of every free slot is *unslotted* (``unslotted``).
- The *slot that gets* a target: for ``slots``, the slot with the largest association ``Q(c_l = m)``
  of the target's report at its reveal step if that is above 0.5 (else none: the filter explained
  the report as clutter); for the baselines, the slot it claims (none outside the gate).
- A target's *reveal step* r is the first step with a report of it (r >= 1 by definition).

Metrics (one value per scene and method; ``all`` pools the scenes)
------------------------------------------------------------------
- ``brier``, ``log_loss``: mean over steps t and valid slots m of ``(P_t(I_m) - y_m)^2`` and of
  ``-[y log P + (1 - y) log(1 - P)]`` (P clipped to [1e-6, 1 - 1e-6]; nats).
- ``reveal_error`` (m), ``reveal_nll`` (nats, 2-D): for each revealed target that some slot gets
  (*caught*), the distance from the mean, and ``-log N(x; mean, cov)``, of
  that slot's belief at step r - 1, at the target's true position at r - 1; averaged over those
  caught targets. A method that caught none of the revealed targets scores ``+inf`` (``unaware``
  always: it holds no belief before a report); no revealed target gives NaN.
- ``reveal_missed``: revealed targets not caught that way (a count; all of them for ``unaware``).
- ``gospa`` (m): GOSPA (c = 2 m, p = 1, alpha = 2; :func:`gospa`) per step between the means of the
  slots with ``P_t(I_m) > 0.5`` and the true positions of the targets valid at t, averaged over steps.
- ``false_alarm_mass``: per step, the sum of ``P_t(I_m)`` over the empty valid slots, averaged.
- ``commit_earliness`` (steps): for each revealed target, ``c - r`` with c the first step the slot
  that gets it has ``P > 0.9`` (negative: committed before it was seen, good only when the slot is
  occupied); targets that are not caught, or whose slot never commits, are left out.
- ``false_commit_slots``: empty slots whose ``P`` ever exceeds 0.9 (a count).
- ``targets``, ``revealed``, ``unslotted``: counts (the same for every method).

``all`` pools the raw terms (e.g. Brier over every (scene, step, slot)), counts are summed.
``occlusion.csv`` (columns ``scene,method,metric,value``) and ``occlusion.md`` are rewritten after
every scene, so an interrupted run keeps the finished ones; scene-level counts (scored and skipped
scenes) are rows with method ``all``.

Left out: a standard multi-target tracker (a Kalman/JPDA tracker) as a third baseline; matching
labels to the filter's own slot choice (a filter that takes a pedestrian into the sibling slot of the
same polygon is scored as a wrong commit). The default model (:func:`default_model`, N = 8 objects)
fits the synthetic scenes; on WOMD most occluders lie beyond the 8 closest boxes, so pass
``model=default_model(30)`` there (the sensor hides pedestrians behind every vehicle, the model only
knows the N closest: a target hidden by a farther car is unslotted).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import jax
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import to_rgb, to_rgba
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from PIL import Image
from scipy.optimize import linear_sum_assignment
from tqdm import tqdm

from navsds.datasets.types import Scene
from navsds.evaluation.experiments.outputs import replacing, write_csv, write_text
from navsds.evaluation.occlusion import scene_boxes
from navsds.models.association import PedestrianSlots
from navsds.models.scene import SceneModel, scene_inputs
from navsds.models.visibility import box_corners_numpy, shapely_hidden, shapely_polygons
from navsds.numerics.constants import is_possible

METHODS = ("slots", "unaware", "fixed_prior")
CSV_COLUMNS = ("scene", "method", "metric", "value")
METRICS = (
    "brier",
    "log_loss",
    "reveal_error",
    "reveal_nll",
    "reveal_missed",
    "gospa",
    "false_alarm_mass",
    "commit_earliness",
    "false_commit_slots",
    "targets",
    "revealed",
    "unslotted",
)
#: Metrics summed (not averaged) over scenes for ``all``.
COUNT_METRICS = frozenset({"reveal_missed", "false_commit_slots", "targets", "revealed", "unslotted"})
#: Squared Mahalanobis gate of the slot matching: the 99 % ellipse of a 2-D Gaussian.
GATE = 9.21
COMMIT = 0.9
EPS = 1e-6
GOSPA_C, GOSPA_P = 2.0, 1.0


def default_model(num_objects: int = 8) -> SceneModel:
    """The benchmark's scene model: the synthetic scenes have 8 vehicles besides the ego."""
    return SceneModel(PedestrianSlots(), num_objects=num_objects)


@functools.lru_cache(maxsize=4)
def _runner(model: SceneModel):
    # one compile per model: every scene has the same N and L (T may differ: one compile per T)
    from navsds.inference.slot_filter import SlotFilter

    return jax.jit(SlotFilter(model).run)


# --------------------------------------------------------------------------------------------------
# Metrics


def gospa(estimates: np.ndarray, truth: np.ndarray, c: float = GOSPA_C, p: float = GOSPA_P) -> float:
    """GOSPA with alpha = 2 between point sets ``estimates`` [n, 2] and ``truth`` [k, 2] (metres)::

        (min over partial assignments g of sum_{(i, j) in g} d_ij^p + c^p / 2 (n + k - 2 |g|))^(1/p),

    assigned pairs limited to ``d_ij < c``. Computed as the optimal assignment under the cost
    ``min(d, c)^p`` (a pair at d >= c costs c^p, the same as leaving both unassigned) plus
    ``c^p / 2`` per point left over by the size difference.
    """
    estimates, truth = np.asarray(estimates, float).reshape(-1, 2), np.asarray(truth, float).reshape(-1, 2)
    n, k = len(estimates), len(truth)
    if n == 0 or k == 0:
        return float((c**p / 2 * (n + k)) ** (1 / p))
    d = np.linalg.norm(estimates[:, None] - truth[None], axis=-1)
    cost = np.minimum(d, c) ** p
    rows, cols = linear_sum_assignment(cost)
    return float((cost[rows, cols].sum() + c**p / 2 * abs(n - k)) ** (1 / p))


def _mahalanobis2(x: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """[M] squared Mahalanobis distances of point ``x`` [2] under ``N(mean [M, 2], cov [M, 2, 2])``."""
    d = x[None] - mean
    return np.einsum("mi,mij,mj->m", d, np.linalg.inv(cov), d)


def _gauss_nll(x: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> float:
    """-log N(x; mean, cov) in 2-D (nats)."""
    d = x - mean
    return float(0.5 * (d @ np.linalg.solve(cov, d) + np.log(np.linalg.det(cov)) + 2 * np.log(2 * np.pi)))


class _Beliefs:
    """One method's per-step beliefs over the M slots: p [T, M], mean [T, M, 2], cov [T, M, 2, 2],
    and ``gets`` {target -> slot, -1 for none} (the slot that gets each revealed target)."""

    def __init__(self, p: np.ndarray, mean: np.ndarray, cov: np.ndarray, gets: dict[int, int]):
        self.p, self.mean, self.cov, self.gets = p, mean, cov, gets


def _claims(
    reports: dict[int, list[tuple[int, np.ndarray]]], prior_mean: np.ndarray, prior_cov: np.ndarray, valid: np.ndarray
) -> dict[int, tuple[int, int]]:
    """Pedestrian -> (slot, first report step) for the baselines' claim rule, in report order."""
    free = valid.copy()
    out: dict[int, tuple[int, int]] = {}
    order = sorted(reports, key=lambda a: reports[a][0][0])
    for a in order:
        t0, y = reports[a][0]
        d2 = np.where(free, _mahalanobis2(y, prior_mean, prior_cov), np.inf)
        m = int(np.argmin(d2))
        if d2[m] <= GATE:
            free[m] = False
            out[a] = (m, t0)
    return out


def _baseline(
    kind: str,
    reports: dict[int, list[tuple[int, np.ndarray]]],
    prior: tuple[np.ndarray, np.ndarray, np.ndarray],
    valid: np.ndarray,
    t_count: int,
    obs_std: float,
) -> _Beliefs:
    """``unaware`` or ``fixed_prior`` beliefs (module docstring) from the reports."""
    p0, mean0, cov0 = prior
    m_count = len(p0)
    start = np.where(valid, p0, 0.0) if kind == "fixed_prior" else np.zeros(m_count)
    p = np.broadcast_to(start, (t_count, m_count)).copy()
    mean = np.broadcast_to(mean0, (t_count, m_count, 2)).copy()
    cov = np.broadcast_to(cov0, (t_count, m_count, 2, 2)).copy()
    gets = {}
    for a, (m, t0) in _claims(reports, mean0, cov0, valid).items():
        gets[a] = m
        p[t0:, m] = 1.0
        cov[t0:, m] = obs_std**2 * np.eye(2)
        for t, y in reports[a]:
            mean[t:, m] = y  # hold the latest report until the next one
    return _Beliefs(p, mean, cov, gets)


class SlotLabels(NamedTuple):
    """The truth a scene's slots are scored against (module docstring, "the slot-to-truth matching").

    Attributes:
        inputs, truth: :func:`~navsds.models.scene.scene_inputs` of the scene.
        prior: the slots' t = 0 prior (:meth:`~navsds.models.scene.SceneModel.initial_prior`).
        valid: [M] bool, the slot has a region at t = 0.
        occupied: [M] bool, a target is matched to the slot (``y_m = 1``).
        slot_of: [P] int, the slot matched to each of ``truth.pedestrian_index``'s pedestrians, -1 none.
        target: [P] bool, the pedestrian is a target (valid and hidden at step 0).
    """

    inputs: Any
    truth: Any
    prior: Any
    valid: np.ndarray
    occupied: np.ndarray
    slot_of: np.ndarray
    target: np.ndarray


def slot_labels(scene: Scene, model: SceneModel) -> SlotLabels:
    """Greedy Mahalanobis matching of the targets' step-0 positions to the t = 0 slot priors, closest
    pair first, at most one target per slot, gated at ``GATE`` = 9.21 (module docstring)."""
    inputs, truth = scene_inputs(scene, model)
    prior = model.initial_prior(inputs.step(0))
    valid = np.asarray(is_possible(prior.logit_exists))
    mean0, cov0 = np.asarray(prior.mean)[:, :2], np.asarray(prior.cov)[:, :2, :2]
    ped = np.asarray(truth.pedestrian_index)
    pos, ped_valid = scene.tracks.positions[ped], scene.tracks.valid[ped]
    target = np.asarray(truth.new) & ped_valid[:, 0]
    d2 = np.stack([_mahalanobis2(pos[i, 0], mean0, cov0) for i in range(len(ped))]) if len(ped) else np.zeros((0, 0))
    d2 = np.where(target[:, None] & valid[None], d2, np.inf)
    occupied = np.zeros(len(valid), bool)
    slot_of = np.full(len(ped), -1)
    for flat in np.argsort(d2, axis=None):
        i, m = np.unravel_index(flat, d2.shape)
        if not np.isfinite(d2[i, m]) or d2[i, m] > GATE:
            break
        if slot_of[i] < 0 and not occupied[m]:
            slot_of[i], occupied[m] = m, True
    return SlotLabels(inputs, truth, prior, valid, occupied, slot_of, target)


def occupancy_rate(scenes: Iterable[Scene], model: SceneModel) -> tuple[float, int, int]:
    """The empirical-Bayes existence prior of ``scenes``: the posterior mean of the rate at which a t = 0
    slot holds a hidden pedestrian, under a uniform Beta(1, 1) prior, ``(occupied + 1) / (slots + 2)``.

    Scenes without an ego or pedestrians are passed over, as :func:`run_occlusion` does.

    Returns:
        ``(rate, occupied, slots)``: the rate, and the occupied and valid slots counted.
    """
    occupied = slots = 0
    for scene in scenes:
        if not _scorable(scene):
            continue
        labels = slot_labels(scene, model)
        occupied += int(labels.occupied.sum())
        slots += int(labels.valid.sum())
    return (occupied + 1) / (slots + 2), occupied, slots


def with_prior_exists(model: SceneModel, prior_exists: float) -> SceneModel:
    """``model`` with its slots' t = 0 existence prior replaced."""
    return dataclasses.replace(model, pedestrians=dataclasses.replace(model.pedestrians, prior_exists=prior_exists))


def _scorable(scene: Scene) -> bool:
    return scene.tracks.ego_index is not None and len(scene.tracks.roles()[2]) > 0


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
    inputs, truth, valid, occupied, slot_of, target = (
        labels.inputs, labels.truth, labels.valid, labels.occupied, labels.slot_of, labels.target)
    out = jax.tree_util.tree_map(np.asarray, _runner(model)(inputs))
    t_count = out.p_exists.shape[0]
    prior = labels.prior
    p0 = np.asarray(prior.p_exists)
    mean0, cov0 = np.asarray(prior.mean)[:, :2], np.asarray(prior.cov)[:, :2, :2]

    tracks = scene.tracks
    ped = np.asarray(truth.pedestrian_index)
    pos, ped_valid = tracks.positions[ped], tracks.valid[ped]  # [P, T, 2], [P, T]

    # reports per agent (perfect identities from the sensor's ground truth): [(t, y)] in time order
    obs = np.asarray(inputs.obs)
    reports: dict[int, list[tuple[int, np.ndarray]]] = {}
    for t, l_slot in zip(*np.nonzero(truth.slot_agent >= 0), strict=True):
        reports.setdefault(int(truth.slot_agent[t, l_slot]), []).append((int(t), obs[t, l_slot]))
    reveal = {
        i: reports[int(ped[i])][0][0] for i in np.flatnonzero(target) if int(ped[i]) in reports
    }  # target row -> reveal step

    # the filter's slot that gets each revealed target: its report's largest association
    slot_gets = {}
    for i, r in reveal.items():
        l_slot = int(np.flatnonzero(truth.slot_agent[r] == ped[i])[0])
        m = int(np.argmax(out.assoc[r, l_slot]))
        if out.assoc[r, l_slot, m] > 0.5:  # else the filter explained the report as clutter: no slot has it
            slot_gets[int(ped[i])] = m
    beliefs = {"slots": _Beliefs(out.p_exists, out.mean, out.cov, slot_gets)}
    obs_std = model.pedestrians.association.obs_std
    for kind in ("unaware", "fixed_prior"):
        beliefs[kind] = _baseline(kind, reports, (p0, mean0, cov0), valid, t_count, obs_std)

    y = occupied[valid].astype(float)
    scores: dict[str, dict[str, tuple[float, float]]] = {}
    for method in methods:
        b = beliefs[method]
        pv = b.p[:, valid]
        pc = np.clip(pv, EPS, 1 - EPS)
        s: dict[str, tuple[float, float]] = {
            "brier": (float(np.sum((pv - y) ** 2)), pv.size),
            "log_loss": (float(-np.sum(y * np.log(pc) + (1 - y) * np.log(1 - pc))), pv.size),
            "false_alarm_mass": (float(np.sum(b.p[:, valid & ~occupied])), t_count),
            "false_commit_slots": (float(np.sum((b.p[:, valid & ~occupied] > COMMIT).any(0))), 1),
            "targets": (float(target.sum()), 1),
            "revealed": (float(len(reveal)), 1),
            "unslotted": (float(np.sum(target & (slot_of < 0))), 1),
        }
        err, nll, early, missed = [], [], [], 0
        for i, r in reveal.items():
            m = b.gets.get(int(ped[i]), -1)
            if m < 0:
                missed += 1
                continue
            committed = np.flatnonzero(b.p[:, m] > COMMIT)
            if committed.size:
                early.append(float(committed[0] - r))
            if method == "unaware":
                missed += 1  # it claims a slot only at the report: no belief at r - 1
                continue
            x = pos[i, r - 1]
            err.append(float(np.linalg.norm(b.mean[r - 1, m] - x)))
            nll.append(_gauss_nll(x, b.mean[r - 1, m], b.cov[r - 1, m]))
        # averaged over the caught ones; _value makes it +inf where targets were revealed but none caught
        s["reveal_error"] = (float(np.sum(err)), len(err))
        s["reveal_nll"] = (float(np.sum(nll)), len(nll))
        s["reveal_missed"] = (float(missed), 1)
        s["commit_earliness"] = (float(np.sum(early)), len(early))
        g = [gospa(b.mean[t][valid & (b.p[t] > 0.5)], pos[target & ped_valid[:, t], t]) for t in range(t_count)]
        s["gospa"] = (float(np.sum(g)), t_count)
        scores[method] = s
    extras = {
        "inputs": inputs, "truth": truth, "output": out, "occupied": occupied, "reveal": reveal, "caught": slot_gets
    }
    return scores, extras


# --------------------------------------------------------------------------------------------------
# Tables


def _value(metric: str, total: float, count: float, revealed: float) -> float:
    if metric in COUNT_METRICS:
        return total
    if metric in ("reveal_error", "reveal_nll") and not count and revealed:
        return math.inf  # targets were revealed and the method held a belief about none of them
    return total / count if count else math.nan


def _rows(per_scene: dict[str, dict], counts: dict[str, int]) -> list[dict]:
    rows = []
    pooled: dict[tuple[str, str], list[float]] = {}
    for scene_id, scores in per_scene.items():
        for method, metrics in scores.items():
            for metric in METRICS:
                total, count = metrics[metric]
                value = _value(metric, total, count, metrics["revealed"][0])
                rows.append({"scene": scene_id, "method": method, "metric": metric, "value": value})
                acc = pooled.setdefault((method, metric), [0.0, 0.0])
                acc[0] += total
                acc[1] += count
    overall = [
        {
            "scene": "all",
            "method": method,
            "metric": metric,
            "value": _value(metric, *pooled[(method, metric)], pooled[(method, "revealed")][0]),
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
        scorable = [scene for scene in scenes if _scorable(scene)]
        if len(scorable) < 2:
            raise ValueError(f"prior_exists='fit' needs at least 2 scenes with an ego and pedestrians, got "
                             f"{len(scorable)}")
        fold_of = {id(scene): i % 2 for i, scene in enumerate(scorable)}
        fold_models = [with_prior_exists(model, occupancy_rate(scorable[1 - f::2], model)[0]) for f in (0, 1)]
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
                plot_slot_beliefs(scene, extras["output"], out / "slot_beliefs.png")
                if animation:
                    animate_slot_beliefs(scene, extras["output"], out / "slot_beliefs.gif")
                plotted = rank
        rows = _rows(per_scene, counts)
        _write(rows, out, counts)
    return rows


# --------------------------------------------------------------------------------------------------
# Figure


def _ellipse(mean: np.ndarray, cov: np.ndarray, radius: float = 2.0, points: int = 48) -> np.ndarray:
    """[points, 2] the ``radius``-sigma ellipse of ``N(mean [2], cov [2, 2])``."""
    angle = np.linspace(0, 2 * np.pi, points)
    chol = np.linalg.cholesky(cov + 1e-12 * np.eye(2))
    return mean + radius * np.stack([np.cos(angle), np.sin(angle)], -1) @ chol.T


@dataclass(frozen=True, eq=False)
class _BeliefView:
    """What every step of the belief figure draws from: the scene's boxes and the filter's beliefs.

    Attributes:
        scene: the scene (it has an ego).
        boxes: [A, T, 5] every agent's box (x, y m; heading rad; length, width m); has_box [A, T].
        p_exists: [T, M] ``P(I_m)``; means [T, M, 2] m; covs [T, M, 2, 2] m^2; slot_valid [T, M].
        reach: metres the shadows extend beyond the occluders.
    """

    scene: Scene
    boxes: np.ndarray
    has_box: np.ndarray
    p_exists: np.ndarray
    means: np.ndarray
    covs: np.ndarray
    slot_valid: np.ndarray
    reach: float

    @classmethod
    def of(cls, scene: Scene, output: Any, reach: float) -> _BeliefView:
        """The view of ``scene`` and a SlotFilterOutput-like ``output`` (p_exists, mean, cov, slot_valid)."""
        if scene.tracks.ego_index is None:
            raise ValueError(f"scene {scene.id!r} has no ego track")
        beliefs = (np.asarray(getattr(output, k)) for k in ("p_exists", "mean", "cov", "slot_valid"))
        return cls(scene, *scene_boxes(scene), *beliefs, reach)

    @functools.cached_property
    def first(self) -> list[Any]:
        """The shapely occlusion polygons at t = 0 (those the slots' priors were fitted to)."""
        polygons = shapely_polygons(self.ego(0), self.boxes[self.vehicles(0), 0], reach=self.reach)
        return [p for p in polygons if p is not None]

    @property
    def num_steps(self) -> int:
        return self.p_exists.shape[0]

    def ego(self, t: int) -> np.ndarray:
        """[2] the ego's position at step ``t`` (m)."""
        tracks = self.scene.tracks
        return tracks.positions[tracks.ego_index, t]

    def vehicles(self, t: int) -> np.ndarray:
        """Indices of the occluders at step ``t``: the vehicles with a box, the ego excepted."""
        tracks = self.scene.tracks
        not_ego = np.arange(tracks.num_agents) != tracks.ego_index
        return np.flatnonzero((tracks.categories == "vehicle") & self.has_box[:, t] & not_ego)

    def pedestrians(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """(positions [P, 2] m, hidden [P] bool) of the pedestrians valid at step ``t``."""
        tracks = self.scene.tracks
        ped = np.flatnonzero((tracks.categories == "pedestrian") & tracks.valid[:, t])
        pos = tracks.positions[ped, t]
        if not len(ped):
            return pos, np.zeros(0, bool)
        veh = self.vehicles(t)
        return pos, shapely_hidden(self.ego(t), self.boxes[veh, t], pos, reach=self.reach)

    def window(self, steps: Sequence[int], margin: float) -> tuple[np.ndarray, np.ndarray]:
        """(lo [2], hi [2]) m: one window for every drawn step, so they compare at a glance: the ego's
        positions at ``steps`` and the pedestrians hidden at t = 0 (the t = 0 slots where none is), plus
        ``margin``."""
        pos, hidden = self.pedestrians(0)
        focus = pos[hidden] if hidden.any() else self.means[0][self.slot_valid[0]]
        anchor = np.concatenate([self.ego(np.asarray(steps)).reshape(-1, 2), focus])
        return anchor.min(0) - margin, anchor.max(0) + margin

    def p_text(self, t: int, top: int = 6) -> str:
        """The valid slots' ``P(I_m)`` at step ``t``, the ``top`` largest first, and their sum (the
        expected number of hidden pedestrians)."""
        valid = np.flatnonzero(self.slot_valid[t])
        p = self.p_exists[t, valid]
        order = np.argsort(-p, kind="stable")[:top]
        shown = "  ".join(f"m{valid[i]} {p[i]:.2f}" for i in order)
        rest = f"  (+{len(valid) - len(order)} lower)" if len(valid) > len(order) else ""
        return f"P(I_m), {len(valid)} valid slots: {shown}{rest}   sum {p.sum():.2f}"


#: The belief figure's colours, one per layer (the legend and the GIF palette read them too).
COLORS = {
    "map": "0.85",
    "shadow": "0.3",
    "first": "0.35",
    "vehicle": "tab:blue",
    "vehicle_edge": "navy",
    "observed": "tab:green",
    "hidden": "tab:red",
    "slot": "tab:orange",
    "ego": "black",
}


def _legend_handles(reach: float) -> list[Artist]:
    """Proxy artists for the figure legend (drawn once, outside the axes, so it covers no data)."""
    slot_face = to_rgba(COLORS["slot"], 0.35)
    return [
        Line2D([], [], ls="none", marker="*", ms=12, color=COLORS["ego"], label="ego"),
        Patch(fc=COLORS["vehicle"], ec=COLORS["vehicle_edge"], alpha=0.8, label="vehicle"),
        Line2D([], [], ls="none", marker="o", color=COLORS["observed"], label="pedestrian, observed"),
        Line2D([], [], ls="none", marker="x", mew=2, color=COLORS["hidden"], label="pedestrian, hidden"),
        Patch(fc=COLORS["shadow"], alpha=0.18, label=f"occluded now ({reach:g} m reach)"),
        Line2D([], [], color=COLORS["first"], ls="--", lw=0.8, label="occluded at t = 0"),
        Patch(fc=slot_face, ec=COLORS["slot"], label="slot belief (2σ, opacity = P(I))"),
    ]


def _draw_beliefs_step(ax: Axes, view: _BeliefView, t: int) -> list[Artist]:
    """Draw step ``t`` of the belief figure into ``ax`` (no limits, title or legend: the caller's):
    map lines, the occlusion polygons now (filled) and at t = 0 (dashed), vehicle boxes, observed
    (green) and hidden (red x) pedestrians, each valid slot's 2-sigma ellipse with opacity
    ``P(I_m)``, and the ego. One collection per layer, so a frame is cheap to draw.

    Returns:
        the artists added (an animation removes them before drawing the next step).
    """
    veh, ego = view.vehicles(t), view.ego(t)
    polygons = shapely_polygons(ego, view.boxes[veh, t], reach=view.reach)
    now = [np.asarray(p.exterior.coords) for p in polygons if p is not None]
    first = [np.asarray(p.exterior.coords) for p in view.first]
    slots = np.flatnonzero(view.slot_valid[t])
    alpha = np.clip(view.p_exists[t, slots], 0.02, 1.0)  # faint, not invisible, near P = 0
    edge = np.tile(to_rgba(COLORS["slot"]), (len(slots), 1))
    edge[:, 3] = alpha
    face = edge.copy()
    face[:, 3] = 0.35 * alpha
    ellipses = [_ellipse(view.means[t, m], view.covs[t, m]) for m in slots]
    layers = [
        LineCollection([f.points[:, :2] for f in view.scene.map_features], colors=COLORS["map"], lw=0.8, zorder=0),
        PolyCollection(now, facecolors=COLORS["shadow"], alpha=0.18, edgecolors="none", zorder=1),
        LineCollection(first, colors=COLORS["first"], linestyles="--", lw=0.8, zorder=1),
        PolyCollection(
            box_corners_numpy(view.boxes[veh, t]),
            facecolors=COLORS["vehicle"],
            edgecolors=COLORS["vehicle_edge"],
            alpha=0.8,
            zorder=2,
        ),
        PolyCollection(ellipses, facecolors=face, edgecolors=edge, lw=1.2, zorder=3),
    ]
    artists: list[Artist] = [ax.add_collection(c, autolim=False) for c in layers]
    pos, hidden = view.pedestrians(t)
    artists += [
        ax.scatter(pos[~hidden, 0], pos[~hidden, 1], c=COLORS["observed"], s=30, zorder=4),
        ax.scatter(pos[hidden, 0], pos[hidden, 1], c=COLORS["hidden"], marker="x", s=45, zorder=4),
        ax.scatter([ego[0]], [ego[1]], c=COLORS["ego"], marker="*", s=200, zorder=5),
    ]
    return artists


def _frame_axes(ax: Axes, view: _BeliefView, t: int, window: tuple[np.ndarray, np.ndarray]) -> None:
    """The fixed window (m, equal aspect) and the title with the step and its time."""
    lo, hi = window
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_ylabel("y (m)")
    ax.set_title(f"t = {t} ({t * view.scene.tracks.dt:.1f} s)")


def plot_slot_beliefs(
    scene: Scene,
    output: Any,
    path: str | os.PathLike[str],
    steps: Sequence[int] = (0, 6, 24),
    reach: float = 20.0,
    margin: float = 6.0,
) -> str:
    """The paper's belief figure: one panel per step of ``steps`` (clipped to the scene) with the
    occlusion polygons now (filled) and at t = 0 (dashed), the ego, vehicle boxes, observed (green)
    and hidden (red x) pedestrians and each valid slot's 2-sigma ellipse, opacity = ``P(I_m)``; one
    window (metres) for all panels: the ego's positions and the pedestrians hidden at t = 0 plus
    ``margin``. The legend sits below the panels. :func:`animate_slot_beliefs` draws every step the
    same way.

    Args:
        output: a :class:`~navsds.inference.slot_filter.SlotFilterOutput` of ``scene`` (p_exists
            [T, M], mean [T, M, 2] m, cov [T, M, 2, 2] m^2, slot_valid [T, M]).

    Returns:
        ``path`` (PNG), replaced whole.
    """
    view = _BeliefView.of(scene, output, reach)
    steps = [min(max(int(s), 0), view.num_steps - 1) for s in steps]
    window = view.window(steps, margin)
    w, h = window[1] - window[0]
    # panels as wide as the window's aspect asks at a fixed height (the window grows where a bound
    # cuts that): a wide window stacks them 3.2 in high, a tall one puts them side by side 4.5 in high
    if w >= 1.5 * h:
        shape, ax_h = (len(steps), 1), 3.2
        ax_w = float(np.clip(ax_h * w / h, 1.5 * ax_h, 12.0))
    else:
        shape, ax_h = (1, len(steps)), 4.5
        ax_w = float(np.clip(ax_h * w / h, 3.0, 1.5 * ax_h))
    window = _grown(window, ax_w / ax_h)
    fig, axes = plt.subplots(*shape, figsize=(shape[1] * ax_w + 0.8, shape[0] * ax_h + 0.8), squeeze=False)
    for ax, t in zip(axes.flat, steps, strict=True):
        _draw_beliefs_step(ax, view, t)
        _frame_axes(ax, view, t, window)
    for ax in axes[-1]:
        ax.set_xlabel("x (m)")
    fig.suptitle(scene.id)
    fig.tight_layout()
    fig.legend(handles=_legend_handles(reach), loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=4, fontsize=8)
    with replacing(path) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return os.fspath(path)


class _GifWriter(PillowWriter):
    """:class:`~matplotlib.animation.PillowWriter` for a blitted figure, with one palette for every frame.

    - ``grab_frame`` reads the Agg canvas as the caller last drew it (:func:`animate_slot_beliefs`
      blits each step onto a background), where PillowWriter re-renders the whole figure per frame.
    - One palette: :data:`COLORS` exactly, the rest fitted to the first frame. PIL's default fits a
      palette per frame by pixel count, which turns the few red / green pedestrian pixels grey or orange.
    """

    def setup(self, fig: Figure, outfile: str | os.PathLike[str], dpi: float | None = None) -> None:
        super().setup(fig, outfile, dpi=dpi)
        self._quantized: list[Image.Image] = []
        self._palette: Image.Image | None = None

    def grab_frame(self, **savefig_kwargs: Any) -> None:
        frame = Image.fromarray(np.asarray(self.fig.canvas.buffer_rgba())[..., :3])  # copies the canvas
        if self._palette is None:
            self._palette = _palette(frame)
        self._quantized.append(frame.quantize(palette=self._palette, dither=Image.Dither.NONE))

    def finish(self) -> None:
        if not self._quantized:  # failed before the first frame: nothing to write, let that error show
            return
        first, *rest = self._quantized
        first.save(self.outfile, save_all=True, append_images=rest, duration=round(1000 / self.fps), loop=0)


def _palette(frame: Image.Image, size: int = 256) -> Image.Image:
    """A ``P`` image holding a ``size``-colour palette: :data:`COLORS` and white, then ``frame``'s
    median-cut colours."""
    named = [tuple(round(255 * c) for c in to_rgb(v)) for v in (*COLORS.values(), "white")]
    fitted = frame.quantize(colors=size - len(named), method=Image.Quantize.MEDIANCUT).getpalette()
    colours = [c for rgb in named for c in rgb] + fitted[: 3 * (size - len(named))]
    palette = Image.new("P", (1, 1))
    palette.putpalette(colours + [0] * (3 * size - len(colours)))
    return palette


def animate_slot_beliefs(
    scene: Scene,
    output: Any,
    path: str | os.PathLike[str],
    reach: float = 20.0,
    margin: float = 6.0,
    fps: float = 10,
    every: int = 1,
    dpi: int = 80,
) -> str:
    """The belief figure as a GIF: steps ``0, every, 2 every, ...`` (``ceil(T / every)`` frames) of
    ``scene``, each drawn as a panel of :func:`plot_slot_beliefs` is, in one fixed window (the ego's
    positions over those steps and the pedestrians hidden at t = 0, plus ``margin`` m, grown to the
    frame's aspect), titled with t and seconds, with the valid slots' ``P(I_m)`` (largest first and
    their sum) under the axes. About 4 s for a 91-step synthetic scene, 8 s for a WOMD one.

    Args:
        output: a :class:`~navsds.inference.slot_filter.SlotFilterOutput` of ``scene`` (as for
            :func:`plot_slot_beliefs`).
        path: the GIF to write (replaced whole: an interrupt leaves the old file or none).
        fps: frames per second of the GIF (> 0; GIF keeps a frame's time in hundredths of a second,
            so e.g. 30 plays at 33).
        every: draw every ``every``-th step (a positive integer).
        dpi: pixels per inch (the figure is 8.95 inches wide).

    Returns:
        ``path``.

    Raises:
        ValueError: ``every`` or ``fps`` out of range, or ``scene`` has no ego track.
    """
    if isinstance(every, bool) or not isinstance(every, int | np.integer) or every < 1:
        raise ValueError(f"every must be a positive integer, got {every!r}")
    if isinstance(fps, bool) or not isinstance(fps, int | float | np.number) or not 0 < fps < math.inf:
        raise ValueError(f"fps must be a positive finite number, got {fps!r}")
    view = _BeliefView.of(scene, output, reach)
    steps = range(0, view.num_steps, int(every))
    fig, ax, window = _animation_figure(view.window(steps, margin), dpi)
    fig.suptitle(scene.id, x=0.01, ha="left", fontsize=9)
    info = fig.text(0.01, 0.01, "", fontsize=7, family="monospace", va="bottom")
    handles = _legend_handles(reach)
    fig.legend(handles=handles, loc="lower center", bbox_to_anchor=(0.5, 0.035), ncol=4, fontsize=7, frameon=False)
    _frame_axes(ax, view, 0, window)
    ax.set_xlabel("x (m)")
    ax.set_title(" ")  # the background has no title; each frame draws its own
    # blitting: the axes, ticks, legend and titles are rendered once; a frame restores them and draws
    # only the step's artists (a third of the time of a full render, which is mostly text)
    fig.canvas.draw()
    background = fig.canvas.copy_from_bbox(fig.bbox)
    writer = _GifWriter(fps=fps)
    drawn: list[Artist] = []
    with replacing(path) as tmp, writer.saving(fig, tmp, dpi):
        for t in steps:
            fig.canvas.restore_region(background)
            for artist in drawn:
                artist.remove()
            drawn = _draw_beliefs_step(ax, view, t)
            _frame_axes(ax, view, t, window)
            info.set_text(view.p_text(t))
            for artist in sorted(drawn, key=Artist.get_zorder):  # stable: the PNG's order within a zorder
                ax.draw_artist(artist)
            ax.draw_artist(ax.title)
            fig.draw_artist(info)
            writer.grab_frame()
    return os.fspath(path)


def _animation_figure(
    window: tuple[np.ndarray, np.ndarray],
    dpi: float,
    width: float = 8.0,
    heights: tuple[float, float] = (2.5, 8.0),
) -> tuple[Figure, Axes, tuple[np.ndarray, np.ndarray]]:
    """An Agg figure (no pyplot: blitting needs Agg whatever the backend) with one axes ``width``
    inches wide and as tall as the window's aspect asks, bounded to ``heights`` (in); the window
    grows about its centre (height or width) to fill such an axes at equal aspect, so no band of the
    frame stays empty. Fixed room (not tight or constrained layout: every frame must have the same
    size, the axes must not move) for the titles above and the legend and P(I) line below.

    Returns:
        (figure, axes, the grown window (lo [2], hi [2]) m).
    """
    w, h = window[1] - window[0]
    ax_h = float(np.clip(width * h / w, *heights))
    left, right, top, bottom = 0.75, 0.2, 0.55, 1.15  # inches
    fig_w, fig_h = width + left + right, ax_h + top + bottom
    fig = Figure(figsize=(fig_w, fig_h), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((left / fig_w, bottom / fig_h, width / fig_w, ax_h / fig_h))
    return fig, ax, _grown(window, width / ax_h)


def _grown(window: tuple[np.ndarray, np.ndarray], aspect: float) -> tuple[np.ndarray, np.ndarray]:
    """``window`` (lo [2], hi [2]) m grown about its centre, in width or height, to ``aspect`` =
    width / height: it then fills an axes of that shape at equal aspect, no band of it left empty."""
    lo, hi = window
    size = hi - lo
    size = np.maximum(size, [size[1] * aspect, size[0] / aspect])
    centre = (lo + hi) / 2
    return centre - size / 2, centre + size / 2


def synthetic_scenes(num_scenes: int = 8, seed: int = 0) -> list[Scene]:
    """The benchmark's default scenes (:func:`~navsds.datasets.synthetic.generate_scenes`)."""
    from navsds.datasets.synthetic import generate_scenes

    return generate_scenes(num_scenes, seed)


__all__ = [
    "CSV_COLUMNS",
    "METHODS",
    "METRICS",
    "SlotLabels",
    "animate_slot_beliefs",
    "default_model",
    "gospa",
    "occupancy_rate",
    "plot_slot_beliefs",
    "run_occlusion",
    "score_scene",
    "slot_labels",
    "synthetic_scenes",
    "with_prior_exists",
]
