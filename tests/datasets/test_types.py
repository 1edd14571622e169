"""make_tracks is the one gate every loader's arrays pass: bad input fails there, naming the field."""

import numpy as np
import pytest

from navsds.datasets import DataError, category_of, make_tracks


def _raw(a=2, t=5):
    positions = np.arange(a * t * 2, dtype=float).reshape(a, t, 2)
    return dict(source="f.bin", record=3, positions=positions, valid=np.ones((a, t), bool),
                types=["Vehicle", "pedestrian"][:a], ids=[10, 11][:a], dt=0.1)


def test_types_are_lower_cased_and_ids_are_strings():
    tracks = make_tracks(**_raw())
    assert list(tracks.types) == ["vehicle", "pedestrian"]
    assert list(tracks.ids) == ["10", "11"]
    assert list(tracks.categories) == ["vehicle", "pedestrian"]


def test_invalid_steps_are_zeroed_whatever_the_source_put_there():
    raw = _raw()
    raw["positions"][0, 2] = -10000.0
    raw["positions"][1, 4] = np.nan
    raw["valid"][0, 2] = raw["valid"][1, 4] = False
    tracks = make_tracks(**raw)
    assert np.all(tracks.positions[0, 2] == 0) and np.all(tracks.positions[1, 4] == 0)
    assert np.isfinite(tracks.velocities).all() and np.isfinite(tracks.headings).all()


def test_missing_velocities_are_differences_of_positions():
    raw = _raw(a=1, t=4)
    raw["positions"] = np.array([[[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [6.0, 0.0]]])
    tracks = make_tracks(**raw)
    # one-sided at the ends, central inside: (1-0)/dt, (3-0)/(2dt), (6-1)/(2dt), (6-3)/dt
    np.testing.assert_allclose(tracks.velocities[0, :, 0], [10.0, 15.0, 25.0, 30.0])
    np.testing.assert_allclose(tracks.headings[0], 0.0)


def test_non_finite_value_at_a_valid_step_names_the_field_and_record():
    raw = _raw()
    raw["positions"][1, 3, 0] = np.inf
    with pytest.raises(DataError) as err:
        make_tracks(**raw)
    assert (err.value.file, err.value.record, err.value.field) == ("f.bin", 3, "positions")
    assert "agent 1, step 3" in str(err.value)


def test_unknown_type_is_refused():
    raw = _raw()
    raw["types"] = ["vehicle", "hovercraft"]
    with pytest.raises(DataError, match="hovercraft") as err:
        make_tracks(**raw)
    assert err.value.field == "type"


def test_empty_scene_is_refused():
    raw = _raw()
    raw.update(positions=np.zeros((0, 5, 2)), valid=np.zeros((0, 5), bool), types=[], ids=[])
    with pytest.raises(DataError, match="no agents") as err:
        make_tracks(**raw)
    assert err.value.field == "tracks"


def test_shape_mismatch_is_refused():
    raw = _raw()
    raw["headings"] = np.zeros((2, 4))
    with pytest.raises(DataError, match="expected shape") as err:
        make_tracks(**raw)
    assert err.value.field == "headings"


def test_per_object_extents_broadcast_over_steps():
    raw = _raw()
    tracks = make_tracks(**raw, extents=np.array([[4.5, 1.9, 1.6], [0.0, 0.0, 0.0]]))
    assert tracks.extents.shape == (2, 5, 3)
    assert list(tracks.has_extent) == [True, False]


def test_subset_keeps_the_ego_when_selected_and_drops_it_otherwise():
    tracks = make_tracks(**_raw(), ego_index=1)
    assert tracks.subset([1]).ego_index == 0
    assert tracks.subset([0]).ego_index is None


def test_category_of_unknown_type_raises():
    with pytest.raises(ValueError, match="unknown agent type"):
        category_of("hovercraft")


def test_roles_split_the_ego_the_other_vehicles_and_the_pedestrians():
    raw = _raw(a=2)
    tracks = make_tracks(**{**raw, "types": ["vehicle", "pedestrian"]}, ego_index=0)
    ego, vehicles, pedestrians = tracks.roles()
    assert ego == 0 and vehicles.tolist() == [] and pedestrians.tolist() == [1]
    with pytest.raises(ValueError, match="no ego"):
        make_tracks(**raw).roles()


# --- found by fuzzing (tests/datasets/test_fuzz_loaders.py): make_tracks guards every loader ------


def test_a_track_id_used_twice_is_refused():
    raw = _raw()
    raw["ids"] = [10, "10"]  # the same id once converted to str
    with pytest.raises(DataError) as info:
        make_tracks(**raw)
    assert (info.value.file, info.value.record, info.value.field) == ("f.bin", 3, "id")
    assert "agents 0 and 1" in info.value.problem


def test_a_negative_box_size_at_a_valid_step_is_refused_and_ignored_elsewhere():
    raw = _raw()
    raw["extents"] = np.ones((2, 5, 3))
    raw["extents"][1, 2, 1] = -1.7
    with pytest.raises(DataError) as info:
        make_tracks(**raw)
    assert info.value.field == "extents" and "agent 1, step 2" in info.value.problem
    raw["valid"][1, 2] = False
    assert make_tracks(**raw).extents[1, 2].tolist() == [0.0, 0.0, 0.0]


def test_a_grid_too_big_to_allocate_is_refused_by_check_grid():
    from navsds.datasets.types import MAX_GRID_CELLS, check_grid

    check_grid("f.bin", 0, 128, MAX_GRID_CELLS // 128, "steps")  # at the bound: allowed
    for steps in (MAX_GRID_CELLS // 128 + 1, float("nan"), float("inf")):
        with pytest.raises(DataError) as info:
            check_grid("f.bin", 0, 128, steps, "steps")
        assert (info.value.record, info.value.field) == (0, "steps")


def test_a_heading_taken_from_a_velocity_along_minus_x_is_minus_pi_not_pi():
    # arctan2(0, -v) is pi, outside the contract's [-pi, pi): an ETH/UCY file with a flipped byte
    # made a pedestrian walk exactly along -x
    raw = _raw(a=1, t=3)
    raw["positions"] = np.array([[[2.0, 1.0], [1.0, 1.0], [0.0, 1.0]]])
    tracks = make_tracks(**raw)
    assert (tracks.headings == -np.pi).all()
