"""Whether a scene can serve occlusion reasoning, and if not, why: the check the occlusion commands
run before they use a scene, so a scene they pass over is counted with its reason instead of
failing later (a Nocturne JSON scene, with no ego, is usable for prediction but not for this)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

import numpy as np

from navsds.datasets.types import Scene

#: The reasons :func:`occlusion_problem` gives, in the order it checks them. The first: no ego.
NO_EGO = "no ego track: the source records no self-driving car, so nothing says where the scene is seen from"
#: No occluder: no vehicle but the ego has a length and width at a valid step.
NO_OCCLUDERS = "no vehicle other than the ego has a box size, so nothing can occlude"
#: No pedestrian (a reason only where pedestrians are needed).
NO_PEDESTRIANS = "no pedestrians, so nobody can be hidden"


def occlusion_problem(scene: Scene, need_pedestrians: bool = False) -> str | None:
    """Why ``scene`` cannot be used for occlusion reasoning, or None if it can.

    The occlusion polygons are the shadows of the other vehicles' boxes seen from the ego (eq. 2), so
    a scene needs an ego track (:data:`NO_EGO`; never guessed: a source without one, such as
    Nocturne JSON, leaves ``ego_index`` None) and a non-ego vehicle with a length and width at some
    valid step (:data:`NO_OCCLUDERS`; AV2 motion-forecasting scenarios give no sizes). With
    ``need_pedestrians`` (the occlusion benchmark scores hidden pedestrians) it also needs one
    (:data:`NO_PEDESTRIANS`).
    """
    tracks = scene.tracks
    if tracks.ego_index is None:
        return NO_EGO
    others = np.arange(tracks.num_agents) != tracks.ego_index
    vehicles = others & (tracks.categories == "vehicle")
    boxed = (tracks.valid & (tracks.extents[..., 0] > 0) & (tracks.extents[..., 1] > 0)).any(axis=1)
    if not (vehicles & boxed).any():
        return NO_OCCLUDERS
    if need_pedestrians and not (tracks.categories == "pedestrian").any():
        return NO_PEDESTRIANS
    return None


#: A short name for each reason, as counts and JSON keys use them.
REASON_KEYS = {NO_EGO: "no_ego", NO_OCCLUDERS: "no_occluders", NO_PEDESTRIANS: "no_pedestrians"}


def occlusion_counts(scenes: Iterable[Scene], need_pedestrians: bool = False) -> dict[str, int]:
    """``{"usable": n, "no_ego": k, ...}`` over ``scenes``: the usable ones and, for each reason of
    :func:`occlusion_problem` that occurs, the scenes it rules out (:data:`REASON_KEYS`)."""
    counts: Counter[str] = Counter()
    for scene in scenes:
        problem = occlusion_problem(scene, need_pedestrians)
        counts["usable" if problem is None else REASON_KEYS[problem]] += 1
    return {"usable": counts.pop("usable", 0), **{k: counts[k] for k in REASON_KEYS.values() if counts[k]}}


def skip_message(scene: Scene, reason: str) -> str:
    """The line a command logs for a scene it passes over: ``scene <id> (<source>): <reason>``."""
    return f"scene {scene.id} ({scene.source or 'generated'}): {reason}"
