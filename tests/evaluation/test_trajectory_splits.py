"""The paper's data preparation (navsds.evaluation.trajectory_splits): a seeded 0.7 / 0.3 split of one
agent type, every track in its own frame at step 0 with its pose in the ego's frame, a separate test
set used whole; Table 1's config is a split config; bad settings name the field."""

import numpy as np
import pytest

from navsds.datasets.pose_features import FEATURE_NAMES
from navsds.datasets.synthetic import generate_scenes
from navsds.evaluation.experiments.table1 import Table1Config
from navsds.evaluation.trajectory_splits import SplitConfig, TrajectorySet, split_agents, trajectory_set


@pytest.fixture(scope="module")
def scenes():
    return generate_scenes(8, seed=0)


def test_the_split_is_seeded_and_seventy_thirty(scenes):
    config = SplitConfig()
    a = split_agents(scenes, "pedestrian", config)
    b = split_agents(scenes, "pedestrian", config)
    n = a.train.num_agents + a.test.num_agents
    assert n == a.counts["kept"]
    assert a.train.num_agents == round(0.7 * n)
    np.testing.assert_array_equal(a.test.positions, b.test.positions)
    # every track in its own frame at the first step: it starts at the origin
    np.testing.assert_allclose(a.train.positions[:, 0], 0.0, atol=1e-9)
    assert a.train.features.shape == (a.train.num_agents, len(FEATURE_NAMES))
    other = split_agents(scenes, "pedestrian", SplitConfig(seed=1))
    assert not np.array_equal(other.test.positions, a.test.positions)


def test_a_separate_test_set_is_used_whole(scenes):
    split = split_agents(scenes[:5], "vehicle", SplitConfig(), test_scenes=scenes[5:])
    assert split.train.num_agents == split.counts["kept"]
    assert split.test.num_agents == split.counts["test_kept"]


def sorted_rows(positions):
    flat = positions.reshape(len(positions), -1)
    return flat[np.lexsort(flat.T)]


def test_the_split_is_the_union_of_the_selected_tracks(scenes):
    whole, counts = trajectory_set(scenes, "vehicle")
    split = split_agents(scenes, "vehicle")
    assert split.train.num_agents + split.test.num_agents == whole.num_agents == counts["kept"]
    both = np.concatenate([split.train.positions, split.test.positions])
    # the same tracks, each once: sorted alike they coincide
    np.testing.assert_array_equal(sorted_rows(both), sorted_rows(whole.positions))


def test_table1_config_is_a_split_config_with_the_same_split(scenes):
    config = Table1Config(seed=3, vehicles="ego")
    assert isinstance(config, SplitConfig)
    a = split_agents(scenes, "vehicle", config)
    b = split_agents(scenes, "vehicle", SplitConfig(seed=3, vehicles="ego"))
    np.testing.assert_array_equal(a.test.positions, b.test.positions)
    assert a.counts["dropped_not_ego"] > 0


def test_a_subset_keeps_the_rows_of_every_field():
    data = TrajectorySet(np.arange(12.0).reshape(3, 2, 2), -np.arange(12.0).reshape(3, 2, 2), np.eye(3))
    sub = data.subset(np.array([2, 0]))
    assert sub.num_agents == 2 and sub.num_steps == 2
    np.testing.assert_array_equal(sub.features, np.eye(3)[[2, 0]])
    np.testing.assert_array_equal(sub.velocities, -sub.positions)


@pytest.mark.parametrize(
    ("field", "value"), [("steps", 1), ("train_fraction", 1.0), ("train_fraction", 0.0), ("vehicles", "some")]
)
def test_bad_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        SplitConfig(**{field: value})
    with pytest.raises(ValueError, match=field):
        Table1Config(**{field: value})


def test_too_few_tracks_to_split_is_an_error(scenes):
    with pytest.raises(ValueError, match="too few"):
        split_agents(scenes[:1], "vehicle", SplitConfig(train_fraction=0.01))
