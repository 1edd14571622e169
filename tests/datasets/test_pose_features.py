"""The cGMM's features (navsds.datasets.pose_features): the agent's pose at the first step in the
ego's frame, exact on hand-built tracks; each ego sits at the origin of its own scene's frame; bad
input is a clear error."""

import numpy as np
import pytest

from navsds.datasets.pose_features import FEATURE_NAMES, ego_frames, initial_state_features
from navsds.datasets.selection import select_trajectories
from navsds.datasets.synthetic import generate_scenes
from navsds.datasets.transforms import Frames
from navsds.datasets.types import make_tracks


def two_vehicles():
    # ego at (10, 5) heading north; agent 1 two metres ahead of it, driving the other way at 3 m/s
    positions = np.array([[[10.0, 5.0], [10.0, 6.0]], [[10.0, 7.0], [10.0, 6.7]]])
    velocities = np.array([[[0.0, 1.0], [0.0, 1.0]], [[0.0, -3.0], [0.0, -3.0]]])
    return make_tracks(source="test", record=0, positions=positions, valid=np.ones((2, 2), bool),
                       types=["vehicle", "vehicle"], ids=["ego", "other"], dt=0.1, velocities=velocities,
                       headings=np.array([[np.pi / 2] * 2, [-np.pi / 2] * 2]), ego_index=0)


def test_initial_state_features_are_the_pose_in_the_shared_frame():
    tracks = two_vehicles()
    frames = Frames(origin=np.repeat([[10.0, 5.0]], 2, 0), yaw=np.full(2, np.pi / 2))
    feats = initial_state_features(tracks, frames)
    assert feats.shape == (2, len(FEATURE_NAMES))
    np.testing.assert_allclose(feats[0], [0.0, 0.0, 1.0, 0.0, 1.0], atol=1e-12)
    # heading pi in the frame: (cos, sin) = (-1, 0) whichever side of the wrap the angle lands on
    np.testing.assert_allclose(feats[1], [2.0, 0.0, -1.0, 0.0, 3.0], atol=1e-12)
    with pytest.raises(ValueError, match="frames"):
        initial_state_features(tracks, Frames(origin=np.zeros((1, 2)), yaw=np.zeros(1)))


def test_ego_frames_put_each_ego_at_the_origin():
    scenes = generate_scenes(3, seed=0)
    sel = select_trajectories(scenes, "vehicle")
    feats = initial_state_features(sel.tracks, ego_frames(scenes, sel))
    is_ego = sel.tracks.ids.astype(str) == "ego"
    assert is_ego.sum() == 3
    np.testing.assert_allclose(feats[is_ego, :4], np.tile([0.0, 0.0, 1.0, 0.0], (3, 1)), atol=1e-9)
    with pytest.raises(ValueError, match="not among the scenes"):
        ego_frames(scenes[:1], sel)


def test_an_agent_invalid_at_the_reference_step_or_a_step_outside_is_an_error():
    tracks = two_vehicles()
    frames = Frames(origin=np.zeros((2, 2)), yaw=np.zeros(2))
    with pytest.raises(ValueError, match="step 5 outside"):
        initial_state_features(tracks, frames, step=5)
    valid = tracks.valid.copy()
    valid[1, 0] = False
    positions = np.where(valid[..., None], tracks.positions, 0.0)
    holed = make_tracks(source="test", record=0, positions=positions, valid=valid, types=["vehicle"] * 2,
                        ids=["ego", "other"], dt=0.1, ego_index=0)
    with pytest.raises(ValueError, match="agent 1 is not valid at step 0"):
        initial_state_features(holed, frames)
