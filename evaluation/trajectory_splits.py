"""The paper's data preparation for trajectory prediction: one agent type's fully valid tracks,
each in its own frame at step 0 with its initial pose in the ego's frame, split train / test with
a seed. Table 1 and the inference comparison read their data through :func:`split_agents`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

from navsds.datasets.pose_features import ego_frames, initial_state_features
from navsds.datasets.selection import egocentric_selection, select_trajectories, train_test_split
from navsds.datasets.types import Scene


@dataclass(frozen=True)
class SplitConfig:
    """Which tracks, and how they are split.

    Attributes:
        steps: track length (91 = 9.1 s at 10 Hz); only tracks valid at every step are kept.
        train_fraction, seed: the seeded train / test split.
        vehicles: "all" fully valid vehicles, or only each scene's "ego" (the paper's WOMD choice).
    """

    steps: int = 91
    train_fraction: float = 0.7
    seed: int = 0
    vehicles: Literal["all", "ego"] = "all"

    def __post_init__(self) -> None:
        if not (isinstance(self.steps, int | np.integer) and self.steps >= 2):
            raise ValueError(f"steps must be an integer >= 2, got {self.steps!r}")
        if not 0.0 < self.train_fraction < 1.0:
            raise ValueError(f"train_fraction must be in (0, 1), got {self.train_fraction}")
        if self.vehicles not in ("all", "ego"):
            raise ValueError(f"vehicles must be 'all' or 'ego', got {self.vehicles!r}")


class TrajectorySet(NamedTuple):
    """Agents' tracks in their own egocentric frames at step 0, all valid.

    Attributes:
        positions: [A, T, 2] metres (step 0 is the origin).
        velocities: [A, T, 2] metres per second, in the same frame.
        features: [A, F] the initial pose in the ego's frame (cGMM features), or None.
    """

    positions: np.ndarray
    velocities: np.ndarray
    features: np.ndarray | None = None

    @property
    def num_agents(self) -> int:
        return self.positions.shape[0]

    @property
    def num_steps(self) -> int:
        return self.positions.shape[1]

    def subset(self, index: np.ndarray) -> TrajectorySet:
        feats = None if self.features is None else self.features[index]
        return TrajectorySet(self.positions[index], self.velocities[index], feats)


class AgentSplit(NamedTuple):
    """Train and test tracks of one agent type, with the selection's counts."""

    train: TrajectorySet
    test: TrajectorySet
    counts: dict[str, int]


def trajectory_set(
    scenes: Sequence[Scene], category: str, config: SplitConfig | None = None
) -> tuple[TrajectorySet, dict[str, int]]:
    """Every fully valid track of ``category`` in its own frame at step 0, with the cGMM features
    (the initial pose in its scene's ego frame, :func:`~navsds.datasets.pose_features.initial_state_features`;
    None when a scene a track comes from has no ego), and the selection's counts. ``config`` None:
    :class:`SplitConfig`'s defaults.

    Raises:
        ValueError: no such track.
    """
    config = SplitConfig() if config is None else config
    sel = select_trajectories(scenes, category, steps=config.steps, vehicles=config.vehicles)
    tracks, _ = egocentric_selection(sel)
    # no ego, no shared frame: the features are left out, and only a model that needs them refuses
    selected = set(np.unique(sel.scene_ids.astype(str)).tolist())
    with_ego = all(s.tracks.ego_index is not None for s in scenes if s.id in selected)
    features = initial_state_features(sel.tracks, ego_frames(scenes, sel)) if with_ego else None
    return TrajectorySet(tracks.positions, tracks.velocities, features), dict(sel.counts)


def split_agents(
    scenes: Sequence[Scene],
    category: str,
    config: SplitConfig | None = None,
    test_scenes: Sequence[Scene] | None = None,
) -> AgentSplit:
    """The seeded train / test split of one agent type (or all of ``scenes`` against ``test_scenes``);
    ``config`` None: :class:`SplitConfig`'s defaults.

    Raises:
        ValueError: too few tracks to split, or what :func:`trajectory_set` raises.
    """
    config = SplitConfig() if config is None else config
    data, counts = trajectory_set(scenes, category, config)
    if test_scenes is None:
        train, test = train_test_split(data.num_agents, config.train_fraction, config.seed)
        if len(train) == 0 or len(test) == 0:
            raise ValueError(f"{category}: {data.num_agents} tracks are too few to split into train and test")
        return AgentSplit(data.subset(train), data.subset(test), counts)
    test_data, test_counts = trajectory_set(test_scenes, category, config)
    counts.update({f"test_{k}": v for k, v in test_counts.items()})
    return AgentSplit(data, test_data, counts)
