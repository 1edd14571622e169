"""The agent's pose at a step in a frame shared by its scene (the ego's): the features the
conditional GMM conditions on, which each track's own egocentric frame zeroes out."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from navsds.datasets.selection import Selection
from navsds.datasets.transforms import Frames, shared_frame, to_frame
from navsds.datasets.types import AgentTracks, Scene, wrap_angle

#: Names of the columns of :func:`initial_state_features`.
FEATURE_NAMES = ("x", "y", "cos_heading", "sin_heading", "speed")


def initial_state_features(tracks: AgentTracks, frames: Frames, step: int = 0) -> np.ndarray:
    """The agent's pose at ``step`` in ``frames``: [A, 5] columns :data:`FEATURE_NAMES` (metres,
    unit-circle heading, metres per second).

    Why these: each trajectory is modelled in its own frame at the first step, which maps its
    position to (0, 0) and its heading to 0, so the pose the cGMM conditions on must come from a
    frame shared by the scene, e.g. the ego's frame at step 0 (:func:`ego_frames`). There the
    position says where the agent is relative to the road the ego is on and the heading its
    direction of travel; heading enters as (cos, sin) because an oncoming vehicle's heading sits at
    ±π, where the raw angle wraps. Speed is frame-independent and is what the egocentric futures
    scale with.

    Args:
        tracks: A agents, valid at ``step``.
        frames: one frame per agent (e.g. :func:`ego_frames`, or
            :func:`~navsds.datasets.transforms.shared_frame` for one scene).
        step: the reference step.

    Returns:
        [A, 5] float64, unstandardised (see :func:`~navsds.models.conditional.standardise`).

    Raises:
        ValueError: ``step`` outside the tracks, a frame count that is not A, an agent invalid at ``step``.
    """
    if not -tracks.num_steps <= step < tracks.num_steps:
        raise ValueError(f"step {step} outside the {tracks.num_steps} steps of the tracks")
    if frames.origin.shape != (tracks.num_agents, 2):
        raise ValueError(f"frames: {frames.origin.shape[0]} frames for {tracks.num_agents} agents")
    missing = ~tracks.valid[:, step]
    if missing.any():
        raise ValueError(f"tracks: agent {int(np.flatnonzero(missing)[0])} is not valid at step {step}; "
                         "its initial state is undefined")
    position = to_frame(tracks.positions[:, step], frames)  # [A, 2]
    heading = wrap_angle(tracks.headings[:, step] - frames.yaw)
    speed = np.linalg.norm(tracks.velocities[:, step], axis=-1)
    return np.column_stack([position, np.cos(heading), np.sin(heading), speed])


def ego_frames(scenes: Sequence[Scene], selection: Selection, step: int = 0) -> Frames:
    """For every selected trajectory, the ego's frame at ``step`` in the scene it came from (the
    shared frame :func:`initial_state_features` expects for a :class:`~navsds.datasets.selection.Selection`,
    whose stacked tracks no longer know their scene's ego).

    Raises:
        ValueError: a selected scene missing from ``scenes``, or one without an ego.
    """
    by_id = {scene.id: scene for scene in scenes}
    origin = np.zeros((len(selection), 2))
    yaw = np.zeros(len(selection))
    for scene_id in np.unique(selection.scene_ids.astype(str)):
        scene = by_id.get(scene_id)
        if scene is None:
            raise ValueError(f"scenes: the selection's scene {scene_id!r} is not among the scenes given")
        if scene.tracks.ego_index is None:
            raise ValueError(f"scenes: scene {scene_id!r} has no ego, so no shared ego frame")
        frame = shared_frame(scene.tracks, scene.tracks.ego_index, step)
        rows = selection.scene_ids.astype(str) == scene_id
        origin[rows] = frame.origin[0]
        yaw[rows] = frame.yaw[0]
    return Frames(origin=origin, yaw=yaw, step=step)
