"""WOMD TFRecord loader: the recorded files give the counts SOURCE.md states, bad records fail with a
DataError naming file, record and field, and a folder of files streams through ``iter_scenes``."""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from navsds.datasets import DataError, iter_scenes, womd
from navsds.datasets import womd_schema as schema
from navsds.datasets.tfrecord import frame_record, iter_records, write_records

SCENARIO_1 = "motion_data_one_scenario.tfrecord"
SCENARIO_2 = "womd_scenario_input.tfrecord"
EXAMPLE = "motion_data_one_example.tfrecord"

# The table in womd_scenario_proto/SOURCE.md, for the two Scenario-proto files.
SCENARIO_FACTS = {
    SCENARIO_1: dict(
        id="637f20cafde22ff8",
        types={"vehicle": 70, "pedestrian": 10, "cyclist": 3},
        fully_valid={"vehicle": 21, "pedestrian": 3},
        sdc=82,
        predict={72: 1, 43: 1, 42: 2},  # track index -> difficulty
        of_interest=[],
        map={"lane": 199, "road_line": 59, "road_edge": 28, "stop_sign": 8, "crosswalk": 4, "speed_bump": 3},
    ),
    SCENARIO_2: dict(
        id="ee519cf571686d19",
        types={"vehicle": 189, "pedestrian": 68},
        fully_valid={"vehicle": 9, "pedestrian": 4},
        sdc=256,
        predict={18: 0, 234: 0, 229: 0, 26: 0},
        of_interest=[625, 2694],  # track ids
        map={"lane": 114, "road_edge": 75, "road_line": 12, "speed_bump": 6, "crosswalk": 4, "stop_sign": 4},
    ),
}


@pytest.fixture(scope="module")
def folder(shared_data) -> Path:
    return shared_data("womd_scenario_proto")


def _one(path: Path):
    scenes = list(womd.read_source(path))
    assert len(scenes) == 1
    return scenes[0]


def _payload(path: Path) -> bytes:
    ((_, payload),) = list(iter_records(path))
    return payload


def _scenario(path: Path):
    message = schema.Scenario()
    message.ParseFromString(_payload(path))
    return message


# --- which files are sources -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "claimed"),
    [
        ("a.tfrecord", True),
        ("training.tfrecord-00000-of-01000", True),
        ("validation_interactive.tfrecord-00149-of-00150", True),
        ("a.tfrecord.gz", False),
        ("a.json", False),
        ("SOURCE.md", False),
    ],
)
def test_is_source_by_name(tmp_path, name, claimed):
    path = tmp_path / name
    path.write_bytes(b"")
    assert womd.is_source(path) is claimed


def test_is_source_needs_a_regular_file(tmp_path):
    (tmp_path / "dir.tfrecord").mkdir()
    assert not womd.is_source(tmp_path / "dir.tfrecord")
    assert not womd.is_source(tmp_path / "absent.tfrecord")


# --- Scenario-proto files ----------------------------------------------------------------------


@pytest.mark.real_data
@pytest.mark.parametrize("name", list(SCENARIO_FACTS))
def test_scenario_file_matches_source_md(folder, name):
    facts = SCENARIO_FACTS[name]
    scene = _one(folder / name)
    tracks = scene.tracks
    assert scene.id == facts["id"]
    assert scene.source == str(folder / name)
    assert scene.current_index == 10
    assert tracks.num_steps == 91
    assert tracks.dt == 0.1
    # SOURCE.md: timestamps 0.0 ... 9.0 s, jittering around the nominal grid
    assert scene.timestamps.shape == (91,) and scene.timestamps[-1] == pytest.approx(9.0, abs=0.05)
    assert Counter(tracks.types) == facts["types"]
    assert tracks.num_agents == sum(facts["types"].values())
    assert Counter(tracks.types[tracks.fully_valid()]) == facts["fully_valid"]
    assert tracks.ego_index == facts["sdc"]
    assert tracks.types[tracks.ego_index] == "vehicle"
    assert sorted(np.flatnonzero(tracks.predict)) == sorted(facts["predict"])
    difficulty = scene.extras["difficulty"]
    assert {int(i): int(difficulty[i]) for i in np.flatnonzero(tracks.predict)} == facts["predict"]
    assert (difficulty[~tracks.predict] == -1).all()
    assert sorted(int(i) for i in tracks.ids[scene.extras["objects_of_interest"]]) == facts["of_interest"]
    assert Counter(f.kind for f in scene.map_features) == facts["map"]
    assert len(scene.map_features) == sum(facts["map"].values())


@pytest.mark.real_data
@pytest.mark.parametrize("name", list(SCENARIO_FACTS))
def test_scenario_arrays_follow_the_contract(folder, name):
    scene = _one(folder / name)
    tracks, valid = scene.tracks, scene.tracks.valid
    a, t = valid.shape
    assert tracks.positions.shape == (a, t, 2)
    assert tracks.extents.shape == (a, t, 3)
    assert scene.extras["z"].shape == (a, t)
    for arr in (tracks.positions, tracks.velocities, tracks.extents):
        assert np.isfinite(arr).all()
        assert (arr[~valid] == 0).all()
    assert (tracks.headings[~valid] == 0).all()
    # WOMD stores headings beyond [-pi, pi) (up to ~10 rad here); the contract wraps them.
    assert np.isfinite(tracks.headings).all()
    assert (tracks.headings >= -math.pi).all() and (tracks.headings < math.pi).all()
    assert (tracks.extents[valid] > 0).all()  # every valid box has a size
    assert tracks.has_extent.all()
    assert len(set(tracks.ids)) == a
    for feature in scene.map_features:
        assert feature.points.ndim == 2 and feature.points.shape[1] == 2 and len(feature.points) >= 1
        if feature.kind == "stop_sign":
            assert feature.points.shape == (1, 2)


@pytest.mark.real_data
def test_scenario_values_are_the_proto_values(folder):
    """The SDC's state at the current step, read straight off the proto, lands unchanged in the arrays."""
    message = _scenario(folder / SCENARIO_1)
    scene = _one(folder / SCENARIO_1)
    state = message.tracks[82].states[10]
    tracks = scene.tracks
    np.testing.assert_array_equal(tracks.positions[82, 10], [state.center_x, state.center_y])
    np.testing.assert_array_equal(tracks.velocities[82, 10], [state.velocity_x, state.velocity_y])
    np.testing.assert_array_equal(tracks.extents[82, 10], [state.length, state.width, state.height])
    assert tracks.headings[82, 10] == state.heading
    assert tracks.ids[82] == str(message.tracks[82].id)
    lane = next(f for f in message.map_features if f.WhichOneof("feature_data") == "lane")
    converted = next(f for f in scene.map_features if f.id == str(lane.id))
    np.testing.assert_array_equal(converted.points, [(p.x, p.y) for p in lane.lane.polyline])


# --- tf.Example file ---------------------------------------------------------------------------


@pytest.mark.real_data
def test_example_file_matches_source_md(folder):
    scene = _one(folder / EXAMPLE)
    tracks = scene.tracks
    assert scene.id == "a3bb37c25ce56418"
    assert tracks.num_agents == 128  # every slot has a valid step, so none is dropped as padding
    assert tracks.num_steps == 91
    assert scene.current_index == 10
    assert tracks.dt == 0.1
    assert scene.timestamps is None  # tf.Example keeps per-slot times only
    assert Counter(tracks.types) == {"vehicle": 119, "pedestrian": 8, "cyclist": 1}
    assert int(tracks.valid[:, 10].sum()) == 73
    assert int(tracks.fully_valid().sum()) == 20
    assert tracks.ego_index == 8
    assert list(np.flatnonzero(tracks.predict)) == list(range(8))
    assert list(np.flatnonzero(scene.extras["objects_of_interest"])) == [0, 7]
    assert tracks.extents.shape == (128, 91, 3)
    assert (tracks.positions[~tracks.valid] == 0).all()


@pytest.mark.real_data
def test_example_roadgraph_grouped_into_polylines(folder):
    scene = _one(folder / EXAMPLE)
    assert sum(len(f.points) for f in scene.map_features) == 20000  # all 20000 samples are valid
    assert len({f.id for f in scene.map_features}) == len(scene.map_features)
    # This sample's roadgraph (types 2, 3, 6, 7, 11, 12, 15, 16) holds only lanes, lines and edges.
    assert set(f.kind for f in scene.map_features) == {"lane", "road_line", "road_edge"}
    example = schema.Example()
    example.ParseFromString(_payload(folder / EXAMPLE))
    feats = example.features.feature
    ids = np.asarray(feats["roadgraph_samples/id"].int64_list.value)
    xyz = np.asarray(feats["roadgraph_samples/xyz"].float_list.value).reshape(-1, 3)
    first = scene.map_features[0]
    np.testing.assert_array_equal(first.points, xyz[ids == int(first.id), :2])


@pytest.mark.real_data
def test_example_padding_slots_are_dropped(folder, tmp_path):
    example = schema.Example()
    example.ParseFromString(_payload(folder / EXAMPLE))
    feats = example.features.feature
    for part, steps in (("past", 10), ("current", 1), ("future", 80)):
        values = feats[f"state/{part}/valid"].int64_list.value
        values[5 * steps : 6 * steps] = [0] * steps  # slot 5 becomes all-invalid padding
    path = tmp_path / "padded.tfrecord"
    write_records(path, [example.SerializeToString()])
    tracks = _one(path).tracks
    assert tracks.num_agents == 127
    assert tracks.ego_index == 7  # slot 8 is now agent 7
    assert list(np.flatnonzero(tracks.predict)) == list(range(7))


# --- files, folders, timing ----------------------------------------------------------------------


@pytest.mark.real_data
def test_format_is_decided_per_record(folder, tmp_path):
    path = tmp_path / "mixed.tfrecord"
    write_records(path, [_payload(folder / EXAMPLE), _payload(folder / SCENARIO_1)])
    assert [s.id for s in womd.read_source(path)] == ["a3bb37c25ce56418", "637f20cafde22ff8"]


@pytest.mark.real_data
def test_folder_streams_lazily_through_iter_scenes(folder, tmp_path):
    scenes = iter_scenes(folder, format="womd")
    first = next(scenes)
    assert first.id == "a3bb37c25ce56418"  # sorted file names: motion_data_one_example first
    assert [s.id for s in scenes] == ["637f20cafde22ff8", "ee519cf571686d19"]

    # A corrupt second file only fails once reached: the first scene arrives before it is read.
    (tmp_path / "a.tfrecord").write_bytes(frame_record(_payload(folder / SCENARIO_1)))
    (tmp_path / "b.tfrecord").write_bytes(b"\x00" * 5)
    scenes = iter_scenes(tmp_path, format="womd")
    assert next(scenes).id == "637f20cafde22ff8"
    with pytest.raises(DataError) as info:
        next(scenes)
    assert (info.value.file, info.value.record, info.value.field) == (str(tmp_path / "b.tfrecord"), 0, "length")


@pytest.mark.real_data
def test_iter_scenes_auto_detects_womd_files(folder):
    paths = [folder / SCENARIO_2, folder / EXAMPLE]
    assert [s.id for s in iter_scenes(paths)] == ["ee519cf571686d19", "a3bb37c25ce56418"]


# --- bad records ---------------------------------------------------------------------------------


def _error(path: Path) -> DataError:
    with pytest.raises(DataError) as info:
        list(womd.read_source(path))
    assert info.value.file == str(path)
    return info.value


def _rewrite(tmp_path: Path, message, *, before: bytes | None = None) -> Path:
    """A file holding ``message`` re-serialized, optionally after an intact record ``before``."""
    path = tmp_path / "edited.tfrecord"
    write_records(path, [p for p in (before, message.SerializeToString()) if p is not None])
    return path


@pytest.mark.parametrize(
    "payload", [b"this is not a protobuf", b"\xff" * 64, b"\x0a\x05hello"], ids=["text", "ff", "bad-example"]
)
def test_garbage_payload(tmp_path, payload):
    path = tmp_path / "garbage.tfrecord"
    write_records(path, [payload])
    err = _error(path)
    assert (err.record, err.field) == (0, "data")


def test_empty_payload_is_not_a_scene(tmp_path):
    path = tmp_path / "empty.tfrecord"
    write_records(path, [b""])
    assert (_error(path).record, _error(path).field) == (0, "data")


@pytest.mark.real_data
def test_nan_center_x_at_valid_step(folder, tmp_path):
    message = _scenario(folder / SCENARIO_1)
    state = message.tracks[3].states[20]
    assert state.valid
    state.center_x = float("nan")
    path = _rewrite(tmp_path, message, before=_payload(folder / SCENARIO_2))
    err = _error(path)
    assert (err.record, err.field) == (1, "positions")
    assert "agent 3, step 20" in str(err)


@pytest.mark.real_data
def test_nan_at_invalid_step_is_ignored(folder, tmp_path):
    message = _scenario(folder / SCENARIO_1)
    track, step = next(
        (i, j) for i, tr in enumerate(message.tracks) for j, s in enumerate(tr.states) if not s.valid
    )
    message.tracks[track].states[step].center_x = float("nan")
    scene = _one(_rewrite(tmp_path, message))
    assert scene.tracks.positions[track, step, 0] == 0.0


@pytest.mark.real_data
def test_unknown_object_type(folder, tmp_path):
    message = _scenario(folder / SCENARIO_1)
    message.tracks[5].object_type = 7
    err = _error(_rewrite(tmp_path, message))
    assert (err.record, err.field) == (0, "object_type")
    assert "track 5" in str(err) and "7" in err.problem


@pytest.mark.real_data
def test_unknown_type_in_example(folder, tmp_path):
    example = schema.Example()
    example.ParseFromString(_payload(folder / EXAMPLE))
    example.features.feature["state/type"].float_list.value[2] = 9.0
    err = _error(_rewrite(tmp_path, example))
    assert (err.record, err.field) == (0, "state/type")


@pytest.mark.real_data
def test_example_missing_a_state_feature(folder, tmp_path):
    example = schema.Example()
    example.ParseFromString(_payload(folder / EXAMPLE))
    del example.features.feature["state/future/bbox_yaw"]
    err = _error(_rewrite(tmp_path, example))
    assert (err.record, err.field) == (0, "state/future/bbox_yaw")


@pytest.mark.real_data
def test_example_with_wrong_length_feature(folder, tmp_path):
    example = schema.Example()
    example.ParseFromString(_payload(folder / EXAMPLE))
    example.features.feature["state/past/velocity_x"].float_list.value.append(0.0)
    err = _error(_rewrite(tmp_path, example))
    assert (err.record, err.field) == (0, "state/past/velocity_x")


@pytest.mark.real_data
def test_track_with_missing_states(folder, tmp_path):
    message = _scenario(folder / SCENARIO_1)
    del message.tracks[4].states[-1]
    err = _error(_rewrite(tmp_path, message))
    assert (err.record, err.field) == (0, "states")


@pytest.mark.real_data
def test_tracks_to_predict_out_of_range(folder, tmp_path):
    message = _scenario(folder / SCENARIO_1)
    message.tracks_to_predict[0].track_index = 500
    err = _error(_rewrite(tmp_path, message))
    assert (err.record, err.field) == (0, "tracks_to_predict")


@pytest.mark.real_data
def test_corrupt_frame_in_real_bytes(folder, tmp_path):
    raw = (folder / SCENARIO_2).read_bytes()
    for cut, field in ((6, "length"), (500, "data"), (len(raw) - 2, "data_crc")):
        path = tmp_path / f"cut{cut}.tfrecord"
        path.write_bytes(raw[:cut])
        err = _error(path)
        assert (err.record, err.field) == (0, field)


# --- found by fuzzing (tests/datasets/test_fuzz_loaders.py) ------------------------------------


@pytest.mark.real_data
def test_an_empty_tfrecord_is_refused_not_read_as_no_scenes(folder, tmp_path):
    # the real file truncated to 0 bytes read as a file of no scenes: it vanished from every count
    path = tmp_path / "cut.tfrecord"
    path.write_bytes((folder / SCENARIO_1).read_bytes()[:0])
    err = _error(path)
    assert (err.record, err.field) == (0, "length") and "empty" in err.problem


@pytest.mark.real_data
@pytest.mark.parametrize("value", [math.inf, -math.inf, 1e300], ids=["inf", "-inf", "out-of-order"])
def test_a_non_finite_or_out_of_order_timestamp_is_refused(folder, tmp_path, value):
    # an inf left the median step at 0.1 s and came back in Scene.timestamps
    message = _scenario(folder / SCENARIO_1)
    message.timestamps_seconds[40] = value
    err = _error(_rewrite(tmp_path, message))
    assert (err.record, err.field) == (0, "timestamps_seconds") and "step 4" in err.problem


@pytest.mark.real_data
@pytest.mark.parametrize("index", [-1, 91, 2**31 - 1])
def test_a_current_time_index_outside_the_steps_is_refused(folder, tmp_path, index):
    message = _scenario(folder / SCENARIO_1)
    message.current_time_index = index
    err = _error(_rewrite(tmp_path, message))
    assert (err.record, err.field) == (0, "current_time_index") and str(index) in err.problem


@pytest.mark.real_data
def test_a_track_id_used_twice_is_refused(folder, tmp_path):
    message = _scenario(folder / SCENARIO_1)
    message.tracks[9].id = message.tracks[2].id
    err = _error(_rewrite(tmp_path, message))
    assert (err.record, err.field) == (0, "id") and "agents 2 and 9" in err.problem
    example = schema.Example()
    example.ParseFromString(_payload(folder / EXAMPLE))
    ids = example.features.feature["state/id"].float_list.value
    ids[5] = ids[1]
    err = _error(_rewrite(tmp_path, example))
    assert (err.record, err.field) == (0, "id")


@pytest.mark.real_data
def test_a_negative_box_size_is_refused(folder, tmp_path):
    message = _scenario(folder / SCENARIO_1)
    state = message.tracks[3].states[20]
    assert state.valid
    state.width = -2.0
    err = _error(_rewrite(tmp_path, message))
    assert (err.record, err.field) == (0, "extents") and "agent 3, step 20" in err.problem
