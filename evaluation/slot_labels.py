"""The truth a scene's pedestrian slots are scored against: which slot each hidden pedestrian belongs to.

A *target* is a pedestrian valid and not visible at step 0; targets are matched greedily, closest pair
first, to the valid t = 0 slots by the squared Mahalanobis distance of their step-0 position under the
slot's prior, at most one per slot, gated at :data:`GATE`. The full rules: ``docs/models/occlusion.rst``,
"The occlusion benchmark".
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from typing import NamedTuple

import numpy as np

from navsds.datasets.types import Scene
from navsds.models.association import SlotPrior
from navsds.models.scene import SceneInputs, SceneModel, SceneTruth, scene_inputs
from navsds.numerics.constants import is_possible

#: Squared Mahalanobis gate of the slot matching: the 99 % ellipse of a 2-D Gaussian (a region piece's
#: corners lie at about 2.5 sigma).
GATE = 9.21


def mahalanobis2(x: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """[M] squared Mahalanobis distances of point ``x`` [2] under ``N(mean [M, 2], cov [M, 2, 2])``."""
    d = x[None] - mean
    return np.einsum("mi,mij,mj->m", d, np.linalg.inv(cov), d)


class SlotLabels(NamedTuple):
    """The truth a scene's slots are scored against (module docstring).

    Attributes:
        inputs, truth: :func:`~navsds.models.scene.scene_inputs` of the scene.
        prior: the slots' t = 0 prior (:meth:`~navsds.models.scene.SceneModel.initial_prior`).
        valid: [M] bool, the slot has a region at t = 0.
        occupied: [M] bool, a target is matched to the slot (``y_m = 1``).
        slot_of: [P] int, the slot matched to each of ``truth.pedestrian_index``'s pedestrians, -1 none.
        target: [P] bool, the pedestrian is a target (valid and hidden at step 0).
    """

    inputs: SceneInputs
    truth: SceneTruth
    prior: SlotPrior
    valid: np.ndarray
    occupied: np.ndarray
    slot_of: np.ndarray
    target: np.ndarray


def slot_labels(scene: Scene, model: SceneModel) -> SlotLabels:
    """Greedy Mahalanobis matching of the targets' step-0 positions to the t = 0 slot priors, closest
    pair first, at most one target per slot, gated at :data:`GATE` (module docstring)."""
    inputs, truth = scene_inputs(scene, model)
    prior = model.initial_prior(inputs.step(0))
    valid = np.asarray(is_possible(prior.logit_exists))
    mean0, cov0 = np.asarray(prior.mean)[:, :2], np.asarray(prior.cov)[:, :2, :2]
    ped = np.asarray(truth.pedestrian_index)
    pos, ped_valid = scene.tracks.positions[ped], scene.tracks.valid[ped]
    target = np.asarray(truth.new) & ped_valid[:, 0]
    d2 = np.stack([mahalanobis2(pos[i, 0], mean0, cov0) for i in range(len(ped))]) if len(ped) else np.zeros((0, 0))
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


def agent_reports(inputs: SceneInputs, truth: SceneTruth) -> dict[int, list[tuple[int, np.ndarray]]]:
    """Scene agent -> its reports ``[(step, position [2] m)]`` in time order, with the sensor's perfect
    identities (the ground truth behind the observation slots)."""
    obs = np.asarray(inputs.obs)
    reports: dict[int, list[tuple[int, np.ndarray]]] = {}
    for t, l_slot in zip(*np.nonzero(truth.slot_agent >= 0), strict=True):
        reports.setdefault(int(truth.slot_agent[t, l_slot]), []).append((int(t), obs[t, l_slot]))
    return reports


def scorable(scene: Scene) -> bool:
    """The scene has an ego and pedestrians: there is something to hide and someone to hide it from."""
    return scene.tracks.ego_index is not None and len(scene.tracks.roles()[2]) > 0


def occupancy_rate(scenes: Iterable[Scene], model: SceneModel) -> tuple[float, int, int]:
    """The empirical-Bayes existence prior of ``scenes``: the posterior mean of the rate at which a t = 0
    slot holds a hidden pedestrian, under a uniform Beta(1, 1) prior, ``(occupied + 1) / (slots + 2)``.

    Scenes that are not :func:`scorable` are passed over, as the occlusion benchmark does.

    Returns:
        ``(rate, occupied, slots)``: the rate, and the occupied and valid slots counted.
    """
    occupied = slots = 0
    for scene in scenes:
        if not scorable(scene):
            continue
        labels = slot_labels(scene, model)
        occupied += int(labels.occupied.sum())
        slots += int(labels.valid.sum())
    return (occupied + 1) / (slots + 2), occupied, slots


def with_prior_exists(model: SceneModel, prior_exists: float) -> SceneModel:
    """``model`` with its slots' t = 0 existence prior replaced."""
    return dataclasses.replace(model, pedestrians=dataclasses.replace(model.pedestrians, prior_exists=prior_exists))
