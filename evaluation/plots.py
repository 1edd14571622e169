"""Figures. :func:`plot_occlusion`: one scene at one step seen from the ego — vehicle boxes, the ego,
the occlusion polygons (shapely construction) and the pedestrians coloured observed / hidden.
:func:`plot_slot_existence`: the slot filter's existence beliefs against time. The trajectory-prediction
figures (ADE by horizon, calibration, trajectory fans) serve the Table 1 runner."""

from __future__ import annotations

import os

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Polygon as PatchPolygon

from navsds.datasets.types import Scene
from navsds.models.sensor import scene_boxes
from navsds.models.visibility import box_corners_numpy, shapely_hidden, shapely_polygons


def plot_occlusion(
    scene: Scene, step: int, path: str | os.PathLike[str], reach: float = 20.0, radius: float = 60.0
) -> str:
    """Save the occlusion figure of ``scene`` at ``step`` to ``path`` (PNG); returns the path.

    Raises:
        ValueError: no ego track, or ``step`` outside the scene.
    """
    tracks = scene.tracks
    if tracks.ego_index is None:
        raise ValueError(f"scene {scene.id!r} has no ego track")
    if not 0 <= step < tracks.num_steps:
        raise ValueError(f"step {step} outside 0..{tracks.num_steps - 1} of scene {scene.id!r}")
    ego = tracks.positions[tracks.ego_index, step]
    cats = tracks.categories
    boxes, has_box = scene_boxes(scene)
    veh = np.flatnonzero((cats == "vehicle") & has_box[:, step] & (np.arange(tracks.num_agents) != tracks.ego_index))
    ped = np.flatnonzero((cats == "pedestrian") & tracks.valid[:, step])
    fig, ax = plt.subplots(figsize=(9, 9))
    for feature in scene.map_features:
        ax.plot(feature.points[:, 0], feature.points[:, 1], color="0.85", lw=0.8, zorder=0)
    for polygon in shapely_polygons(ego, boxes[veh, step], reach=reach):
        if polygon is not None:
            ax.add_patch(
                PatchPolygon(
                    np.asarray(polygon.exterior.coords), closed=True, fc="0.3", alpha=0.18, ec="none", zorder=1
                )
            )
    for corners in box_corners_numpy(boxes[veh, step]):
        ax.add_patch(PatchPolygon(corners, closed=True, fc="tab:blue", ec="navy", alpha=0.8, zorder=2))
    hidden = shapely_hidden(ego, boxes[veh, step], tracks.positions[ped, step], reach=reach)
    pos = tracks.positions[ped, step]
    ax.scatter(pos[~hidden, 0], pos[~hidden, 1], c="tab:green", s=30, label="pedestrian, observed", zorder=3)
    ax.scatter(pos[hidden, 0], pos[hidden, 1], c="tab:red", marker="x", s=45, label="pedestrian, hidden", zorder=3)
    ax.scatter([ego[0]], [ego[1]], c="black", marker="*", s=200, label="ego", zorder=4)
    ax.add_patch(PatchPolygon(np.zeros((3, 2)), fc="0.3", alpha=0.18, label=f"occluded ({reach:g} m reach)"))
    ax.set_xlim(ego[0] - radius, ego[0] + radius)
    ax.set_ylim(ego[1] - radius, ego[1] + radius)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{scene.id}  step {step}: {int(hidden.sum())} of {len(ped)} pedestrians hidden")
    ax.legend(loc="upper right")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return os.fspath(path)


def _save(fig, path: str | os.PathLike[str]) -> str:
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return os.fspath(path)


def plot_ade_by_step(
    curves: dict[str, tuple[np.ndarray, np.ndarray]], path: str | os.PathLike[str], title: str = "ADE by horizon"
) -> str:
    """One line per model: ``curves[name] = (times [H] s, mixture-weighted error [H] m)``; saves a PNG."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name, (times, values) in curves.items():
        ax.plot(times, values, label=name)
    ax.set_xlabel("time since the first step (s)")
    ax.set_ylabel("displacement error (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)


def plot_calibration(
    curves: dict[str, tuple[np.ndarray, np.ndarray]], path: str | os.PathLike[str], title: str = "calibration"
) -> str:
    """Empirical coverage of the highest-density regions against their nominal level, one line per
    model (``curves[name] = (levels [L], coverage [L])``), with the diagonal of perfect calibration."""
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot([0, 1], [0, 1], color="0.6", ls="--", lw=1, label="calibrated")
    for name, (levels, empirical) in curves.items():
        ax.plot(levels, empirical, marker="o", ms=3, label=name)
    ax.set_xlabel("nominal level of the region")
    ax.set_ylabel("share of true positions inside")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_aspect("equal")
    ax.set_title(title)
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, path)


def _ellipse(mean: np.ndarray, cov: np.ndarray, radius: float, points: int = 40) -> np.ndarray:
    """[points, 2] the ellipse {mean + radius * L u : |u| = 1} with L L^T = cov."""
    angle = np.linspace(0, 2 * np.pi, points)
    chol = np.linalg.cholesky(cov + 1e-12 * np.eye(2))
    return mean + radius * np.stack([np.cos(angle), np.sin(angle)], -1) @ chol.T


def plot_trajectory_fans(
    truth: np.ndarray,
    predictions: dict,
    path: str | os.PathLike[str],
    title: str = "",
    max_samples: int = 30,
    ellipse_every: int = 20,
) -> str:
    """Trajectory fans: a row per agent, a column per model. Each panel shows the observed history
    (the model's context), the true future, up to ``max_samples`` sampled futures and, every
    ``ellipse_every`` steps, each mixture component's 2-sigma ellipse (opacity = its weight).

    Args:
        truth: [A, T, 2] true positions (metres, the agents' frames).
        predictions: model name -> an object with ``mixture`` ([A, H, K, ...] over steps
            ``first_step..``), ``first_step`` and ``samples`` ([A, S, H, 2] or None), e.g.
            :class:`~navsds.evaluation.predictors.Prediction`.
    """
    truth = np.asarray(truth)
    n_agents, n_models = truth.shape[0], len(predictions)
    fig, axes = plt.subplots(n_agents, n_models, figsize=(3.2 * n_models, 3.2 * n_agents), squeeze=False)
    radius = 2.0  # the 2-sigma ellipse of a 2-D Gaussian holds 86 % of its mass
    for col, (name, pred) in enumerate(predictions.items()):
        weights, means, covs = (np.asarray(v) for v in pred.mixture)
        samples = None if pred.samples is None else np.asarray(pred.samples)
        c = pred.first_step
        for row in range(n_agents):
            ax = axes[row, col]
            if samples is not None:
                for s in samples[row, :max_samples]:
                    ax.plot(s[:, 0], s[:, 1], color="tab:blue", alpha=0.15, lw=0.7)
            for h in range(ellipse_every - 1, weights.shape[1], ellipse_every):
                for k in range(weights.shape[2]):
                    if weights[row, h, k] > 0.02:
                        e = _ellipse(means[row, h, k], covs[row, h, k], radius)
                        ax.plot(
                            e[:, 0],
                            e[:, 1],
                            color="tab:orange",
                            alpha=float(min(1.0, 0.2 + weights[row, h, k])),
                            lw=0.8,
                        )
            ax.plot(truth[row, :c, 0], truth[row, :c, 1], color="black", lw=2, label="observed")
            ax.plot(truth[row, c - 1 :, 0], truth[row, c - 1 :, 1], color="tab:green", lw=1.5, ls="--", label="truth")
            ax.set_aspect("equal", adjustable="datalim")
            ax.tick_params(labelsize=7)
            if row == 0:
                ax.set_title(name, fontsize=10)
    axes[0, 0].legend(fontsize=7, loc="best")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)


def plot_slot_existence(
    output,
    path: str | os.PathLike[str],
    dt: float = 0.1,
    marks: dict[str, int] | None = None,
    title: str = "",
) -> str:
    """Each valid slot's existence belief ``P(I_m)`` against time, one line per slot, with a dashed
    vertical line at each step of ``marks`` (label -> step, e.g. the steps hidden pedestrians are
    revealed: :meth:`~navsds.models.scene.SceneTruth.reveal_steps`); saves a PNG.

    Slots whose belief ever passes 0.5 are drawn in colour and named in the legend; the others, grey,
    are the regions the filter came to believe empty (or kept uncertain about).

    Args:
        output: per-step beliefs with ``p_exists`` [T, M] and ``slot_valid`` [T, M], e.g. a
            :class:`~navsds.inference.slot_filter.SlotFilterOutput`.
    """
    p = np.asarray(output.p_exists)
    ever_valid = np.asarray(output.slot_valid).any(axis=0)
    times = np.arange(p.shape[0]) * dt
    fig, ax = plt.subplots(figsize=(8, 3.8))
    grey_named = False
    for m in np.flatnonzero(ever_valid):
        if p[:, m].max() > 0.5:
            ax.plot(times, p[:, m], lw=1.8, label=f"slot {m}")
        else:
            ax.plot(times, p[:, m], color="0.6", lw=0.9, label=None if grey_named else "other slots")
            grey_named = True
    for label, step in (marks or {}).items():
        ax.axvline(step * dt, color="black", ls="--", lw=0.8)
        # upright along its line: labels of marks a few steps apart (a busy real scene) stay legible
        ax.text(step * dt, 0.98, f"{label} ", rotation=90, fontsize=7, ha="right", va="top")
    ax.set_xlim(times[0], times[-1])
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("P(slot occupied)")
    ax.set_title(title or "existence belief of each slot")
    ax.grid(alpha=0.3)
    ax.legend(loc="center right", fontsize=8)
    return _save(fig, path)
