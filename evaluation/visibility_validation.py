"""A visibility model checked on real data, as library functions returning data (the CLI formats them).

- :func:`validate_av2`: for every annotated vehicle and pedestrian box of an Argoverse 2 sensor log
  within ``max_range`` of the ego, whether the visibility model (:class:`OcclusionPolygons` by
  default, or any :class:`~navsds.models.visibility.Visibility`) says the box is hidden by the other
  boxes, against the lidar label ``num_interior_pts == 0``. "Positive" means hidden; a box is predicted
  hidden when its centre and its four corners are all hidden (``criterion="all"``) or its centre alone.
- :func:`scan_scene` / :func:`scan_womd`: which pedestrians the ego's view loses to which vehicles.

The known limits of a 2-D model against lidar: ``docs/models/visibility.rst``, "Checked against lidar".
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from navsds.datasets.sources import iter_scenes
from navsds.datasets.types import Scene
from navsds.models.sensor import scene_boxes
from navsds.models.visibility import OcclusionPolygons, Visibility, box_corners

Criterion = Literal["all", "centre"]

#: Range bins (metres) of the per-range breakdown.
RANGE_BINS = (0.0, 10.0, 20.0, 30.0, 50.0, 75.0, 100.0, 150.0, 250.0)


@dataclass(frozen=True, eq=False)
class BoxVisibility:
    """One row per (step, target box) kept by :func:`av2_box_visibility`.

    Attributes:
        step: [n] int, step index.
        agent: [n] int, track index.
        category: [n] str, model category of the box.
        distance: [n] metres from the ego to the box centre.
        predicted_hidden: [n] bool, hidden according to the visibility model.
        label_hidden: [n] bool, ``num_interior_pts == 0``.
    """

    step: np.ndarray
    agent: np.ndarray
    category: np.ndarray
    distance: np.ndarray
    predicted_hidden: np.ndarray
    label_hidden: np.ndarray


def confusion(predicted: np.ndarray, label: np.ndarray) -> dict[str, float | int]:
    """Confusion counts with "positive" = hidden, accuracy and balanced accuracy (mean of the true
    positive and true negative rates; NaN-free: a class with no member counts as rate 0)."""
    predicted, label = np.asarray(predicted, bool), np.asarray(label, bool)
    tp = int(np.sum(predicted & label))
    fp = int(np.sum(predicted & ~label))
    tn = int(np.sum(~predicted & ~label))
    fn = int(np.sum(~predicted & label))
    n = tp + fp + tn + fn
    tpr = tp / (tp + fn) if tp + fn else 0.0
    tnr = tn / (tn + fp) if tn + fp else 0.0
    return {"tp": tp, "fp": fp, "tn": tn, "fn": fn, "accuracy": (tp + tn) / n if n else 0.0,
            "balanced_accuracy": 0.5 * (tpr + tnr), "n_boxes": n}


def _hidden_points(visibility: Visibility, ego: jax.Array, boxes: jax.Array, occluder: jax.Array,
                   points: jax.Array, owner: jax.Array) -> jax.Array:
    """[T, P] bool, one step at a time (lax.map: the [P, K, 5] edge tests of a whole log at once would
    not fit in memory). ego [T, 2], boxes [T, K, 5], occluder [T, K], points [T, P, 2], owner [P]."""

    def one(xs):
        e, b, v, p = xs
        return visibility.hidden(visibility.field(e, visibility.occluders(b, v)), p, owner)

    return jax.lax.map(one, (ego, boxes, occluder, points))


_hidden_points_jit = jax.jit(_hidden_points, static_argnums=0)


def _default(visibility: Visibility | None) -> Visibility:
    return OcclusionPolygons() if visibility is None else visibility


def box_hidden(scene: Scene, visibility: Visibility | None = None, occluder_categories: Sequence[str] = ("vehicle",),
               criterion: Criterion = "all") -> np.ndarray:
    """[A, T] bool: every agent's box hidden from the ego by the other agents' boxes (of
    ``occluder_categories``) at each step, under ``visibility`` (default ``OcclusionPolygons()``).
    Needs an ego track.

    Raises:
        ValueError: no ego, or an unknown ``criterion``.
    """
    if criterion not in ("all", "centre"):
        raise ValueError(f"criterion must be 'all' or 'centre', got {criterion!r}")
    tracks = scene.tracks
    if tracks.ego_index is None:
        raise ValueError(f"scene {scene.id!r} ({scene.source}) has no ego track")
    boxes, has_box = scene_boxes(scene)
    a, t = has_box.shape
    occluder = has_box & np.isin(tracks.categories, list(occluder_categories))[:, None]
    occluder[tracks.ego_index] = False
    corners = np.asarray(box_corners(jnp.asarray(boxes)))  # [A, T, 4, 2]
    points = np.concatenate([tracks.positions[:, :, None], corners], axis=2)  # [A, T, 5, 2]
    if criterion == "centre":
        points = points[:, :, :1]
    per_box = points.shape[2]
    points_t = np.transpose(points, (1, 0, 2, 3)).reshape(t, a * per_box, 2)
    owner = np.repeat(np.arange(a), per_box)
    hidden = _hidden_points_jit(_default(visibility), jnp.asarray(tracks.positions[tracks.ego_index]),
                                jnp.asarray(boxes.transpose(1, 0, 2)), jnp.asarray(occluder.T), jnp.asarray(points_t),
                                jnp.asarray(owner))
    hidden = np.asarray(hidden).reshape(t, a, per_box).all(axis=2).T
    return hidden & tracks.valid


def av2_box_visibility(scene: Scene, visibility: Visibility | None = None, max_range: float = 100.0,
                       target_categories: Sequence[str] = ("vehicle", "pedestrian"),
                       occluder_categories: Sequence[str] = ("vehicle",), criterion: Criterion = "all",
                       ) -> BoxVisibility:
    """Predicted (``visibility``, default ``OcclusionPolygons()``) and lidar-labelled visibility of every
    target box within ``max_range`` metres.

    Raises:
        ValueError: the scene has no ``num_interior_pts`` (not an AV2 sensor log) or no ego.
    """
    if "num_interior_pts" not in scene.extras:
        raise ValueError(
            f"{scene.source or scene.id}: no num_interior_pts in Scene.extras; an Argoverse 2 sensor log is needed"
        )
    tracks = scene.tracks
    points = np.asarray(scene.extras["num_interior_pts"])
    hidden = box_hidden(scene, visibility, occluder_categories, criterion)
    distance = np.linalg.norm(tracks.positions - tracks.positions[tracks.ego_index][None], axis=-1)
    _, has_box = scene_boxes(scene)
    keep = (has_box & (points >= 0) & (distance <= max_range)
            & np.isin(tracks.categories, list(target_categories))[:, None])
    keep[tracks.ego_index] = False
    agent, step = np.nonzero(keep)
    return BoxVisibility(step=step, agent=agent, category=tracks.categories[agent], distance=distance[agent, step],
                         predicted_hidden=hidden[agent, step], label_hidden=points[agent, step] == 0)


def validate_av2(scenes: Iterable[Scene], visibility: Visibility | None = None, max_range: float = 100.0,
                 criterion: Criterion = "all", occluder_categories: Sequence[str] = ("vehicle",),
                 range_bins: Sequence[float] = RANGE_BINS) -> dict:
    """The confusion matrix over every scene's boxes under ``visibility`` (default
    ``OcclusionPolygons()``), and the same per range bin and per category.

    Returns a dict with ``tp, fp, tn, fn, accuracy, balanced_accuracy, n_boxes`` (all boxes),
    ``visibility`` (the model's repr), ``reach`` (the polygons' reach, None for a model without one),
    ``max_range``, ``criterion``, ``by_range`` (a list of ``{"min", "max", **confusion}``) and
    ``by_category`` (``{category: confusion}``).

    Raises:
        ValueError: no scene, or a scene that is not an AV2 sensor log.
    """
    visibility = _default(visibility)
    rows = [av2_box_visibility(s, visibility, max_range, criterion=criterion, occluder_categories=occluder_categories)
            for s in scenes]
    if not rows:
        raise ValueError("no scene to validate")
    cat = {f: np.concatenate([getattr(r, f) for r in rows]) for f in
           ("category", "distance", "predicted_hidden", "label_hidden")}
    out: dict = confusion(cat["predicted_hidden"], cat["label_hidden"])
    reach = getattr(visibility, "reach", None)
    out.update(visibility=repr(visibility), reach=None if reach is None else float(reach), max_range=float(max_range),
               criterion=criterion)
    by_range = []
    for lo, hi in itertools.pairwise(range_bins):
        if lo >= max_range:
            break
        m = (cat["distance"] >= lo) & (cat["distance"] < hi)
        by_range.append({"min": float(lo), "max": float(min(hi, max_range)),
                         **confusion(cat["predicted_hidden"][m], cat["label_hidden"][m])})
    out["by_range"] = by_range
    out["by_category"] = {
        c: confusion(cat["predicted_hidden"][cat["category"] == c], cat["label_hidden"][cat["category"] == c])
        for c in sorted(set(cat["category"]))
    }
    return out


def validate_av2_path(path: str | os.PathLike[str], **kwargs) -> dict:
    """:func:`validate_av2` over the scenes under ``path`` (files, folders, globs)."""
    return validate_av2(iter_scenes(path), **kwargs)


# --------------------------------------------------------------------------------------------------
# WOMD: pedestrians hidden by vehicles


@dataclass(frozen=True, eq=False)
class OcclusionScan:
    """Which pedestrians the ego cannot see, and behind which vehicles.

    Attributes:
        scene_id: the scene's id.
        current_index: the step counted as "now" (the source's current step, else 0).
        pedestrian_ids: [M] str track ids.
        vehicle_ids: [N] str track ids (the ego excluded).
        hidden: [M, T] bool, valid and hidden (its centre) by some vehicle.
        hidden_by: [T, M, N] bool, hidden by vehicle n (with no other vehicle as an occluder).
        reappearing: [M] bool, hidden at the current step and valid and visible at a later step.
    """

    scene_id: str
    current_index: int
    pedestrian_ids: np.ndarray
    vehicle_ids: np.ndarray
    hidden: np.ndarray
    hidden_by: np.ndarray
    reappearing: np.ndarray

    def summary(self) -> dict:
        """JSON-ready counts and the reappearing pedestrians with their occluders at the current step."""
        c = self.current_index
        cases = []
        for m in np.flatnonzero(self.reappearing):
            later = np.flatnonzero(~self.hidden[m, c + 1:]) + c + 1
            occluders = self.vehicle_ids[self.hidden_by[c, m]].tolist()
            cases.append({"pedestrian": str(self.pedestrian_ids[m]), "occluders": occluders,
                          "visible_from_step": int(later[0]) if later.size else None})
        return {"scene": self.scene_id, "current_index": int(c), "pedestrians": len(self.pedestrian_ids),
                "hidden_now": int(self.hidden[:, c].sum()),
                "hidden_now_visible_later": int(self.reappearing.sum()), "cases": cases}


def scan_scene(scene: Scene, visibility: Visibility | None = None) -> OcclusionScan:
    """The occlusion scan of one scene (see :class:`OcclusionScan`) under ``visibility`` (default
    ``OcclusionPolygons()``).

    Raises:
        ValueError: the scene has no ego track.
    """
    tracks = scene.tracks
    if tracks.ego_index is None:
        raise ValueError(f"scene {scene.id!r} ({scene.source}) has no ego track")
    ego, veh, ped = tracks.roles()
    boxes, has_box = scene_boxes(scene)
    hidden_by = _hidden_by_jit(_default(visibility), jnp.asarray(tracks.positions[ego]),
                               jnp.asarray(boxes[veh].transpose(1, 0, 2)), jnp.asarray(has_box[veh].T),
                               jnp.asarray(tracks.positions[ped].transpose(1, 0, 2)))
    hidden_by = np.asarray(hidden_by) & tracks.valid[ped].T[:, :, None] & tracks.valid[ego][:, None, None]
    hidden = hidden_by.any(axis=2).T  # [M, T]
    current = scene.current_index if scene.current_index is not None else 0
    visible_later = (tracks.valid[ped, current + 1:] & ~hidden[:, current + 1:]).any(axis=1)
    reappearing = hidden[:, current] & visible_later
    return OcclusionScan(scene.id, current, tracks.ids[ped], tracks.ids[veh], hidden, hidden_by, reappearing)


def _hidden_by(visibility: Visibility, ego: jax.Array, boxes: jax.Array, valid: jax.Array,
               points: jax.Array) -> jax.Array:
    """[T, P, K] bool: point p hidden by occluder k alone, each step in turn (ego [T, 2], boxes
    [T, K, 5], valid [T, K], points [T, P, 2])."""

    def one(xs):
        e, b, v, p = xs
        alone = v[None, :] & jnp.eye(v.shape[0], dtype=bool)  # [K, K]: occluder k and no other

        def by(mask: jax.Array) -> jax.Array:
            return visibility.hidden(visibility.field(e, visibility.occluders(b, mask)), p)

        return jax.vmap(by, out_axes=1)(alone)

    return jax.lax.map(one, (ego, boxes, valid, points))


_hidden_by_jit = jax.jit(_hidden_by, static_argnums=0)


def scan_womd(path: str | os.PathLike[str], visibility: Visibility | None = None) -> list[OcclusionScan]:
    """:func:`scan_scene` of every scene under ``path``."""
    return [scan_scene(s, visibility) for s in iter_scenes(path)]
