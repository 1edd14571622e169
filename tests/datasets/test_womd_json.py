"""GPUDrive WOMD JSON loader: the four real scenarios read exactly as SOURCE.md counts them, and
every kind of bad input fails with a DataError that names the file, the record and the field."""

from __future__ import annotations

import importlib
import json
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from navsds.datasets import DataError, iter_scenes, womd_json
from navsds.datasets.scene_checks import NO_EGO, occlusion_problem
from navsds.datasets.selection import select_trajectories
from navsds.datasets.sources import FORMAT_MODULES
from navsds.datasets.types import wrap_angle
from navsds.datasets.womd_json import SENTINEL

pytestmark = pytest.mark.real_data

FOLDER = "womd_gpudrive_json"
SMALL = "tfrecord-00002-of-01000_407.json"  # 15 objects: the cheapest base for edited copies

# file: (scenario_id, objects by type, fully valid over 91 steps, sdc_track_index,
#        tracks_to_predict, road features) -- the SOURCE.md table
COUNTS = {
    "tfrecord-00000-of-00150_2af8a17d6cee3f8.json": (
        "2af8a17d6cee3f8",
        {"vehicle": 98, "pedestrian": 2},
        31,
        99,
        [6, 56],
        174,
    ),
    "tfrecord-00000-of-01000_325.json": ("ef3a8f65142f41ac", {"vehicle": 54, "pedestrian": 8}, 23, 61, [3, 32, 1], 157),
    "tfrecord-00000-of-01000_4.json": (
        "db4edc9bd0c9d18c",
        {"vehicle": 68, "pedestrian": 12, "cyclist": 1},
        33,
        80,
        [16, 79, 68, 71, 47, 40, 36],
        102,
    ),
    "tfrecord-00002-of-01000_407.json": ("bada21415c031740", {"vehicle": 15}, 5, 14, [1, 5], 177),
}


@pytest.fixture(scope="module")
def folder(shared_data) -> Path:
    return shared_data(FOLDER)


def read_one(path: Path):
    scenes = list(womd_json.read_source(path))
    assert len(scenes) == 1
    return scenes[0]


@pytest.mark.parametrize("name", sorted(COUNTS))
def test_counts_match_source_md(folder: Path, name: str) -> None:
    scenario_id, by_type, fully_valid, sdc, to_predict, roads = COUNTS[name]
    scene = read_one(folder / name)
    tracks = scene.tracks
    assert scene.id == scenario_id
    assert dict(Counter(tracks.types)) == by_type
    assert tracks.num_agents == sum(by_type.values())
    assert tracks.num_steps == 91
    assert int(tracks.fully_valid(91).sum()) == fully_valid
    assert tracks.ego_index == sdc == tracks.num_agents - 1  # SOURCE.md: the SDC is the last object
    assert sorted(np.flatnonzero(tracks.predict).tolist()) == sorted(to_predict)
    assert len(scene.map_features) == roads


def test_arrays_follow_the_contract(folder: Path) -> None:
    path = folder / "tfrecord-00000-of-01000_4.json"
    raw = json.loads(path.read_text())
    scene = read_one(path)
    tracks = scene.tracks
    a = len(raw["objects"])
    assert tracks.positions.shape == (a, 91, 2) and tracks.velocities.shape == (a, 91, 2)
    assert tracks.headings.shape == (a, 91) and tracks.extents.shape == (a, 91, 3)
    assert tracks.dt == 0.1 and scene.current_index == 10 and scene.source == str(path)

    valid = np.array([o["valid"] for o in raw["objects"]])
    np.testing.assert_array_equal(tracks.valid, valid)
    xy = np.array([[(p["x"], p["y"]) for p in o["position"]] for o in raw["objects"]])
    np.testing.assert_array_equal(tracks.positions[valid], xy[valid])
    heading = np.array([o["heading"] for o in raw["objects"]])
    np.testing.assert_allclose(tracks.headings[valid], wrap_angle(heading[valid]), atol=1e-12)
    # The -10000 sentinel at invalid steps is masked to exactly 0 in every geometric field.
    for arr in (tracks.positions, tracks.velocities, tracks.headings, tracks.extents):
        assert not np.any(arr[~valid])
    assert np.all(tracks.positions != -10000.0)

    size = np.array([(o["length"], o["width"], o["height"]) for o in raw["objects"]])
    np.testing.assert_array_equal(tracks.extents[valid], np.repeat(size[:, None], 91, axis=1)[valid])
    assert tracks.has_extent.all()
    assert list(tracks.ids) == [str(o["id"]) for o in raw["objects"]]

    road = raw["roads"][0]
    feature = scene.map_features[0]
    assert (feature.kind, feature.id) == (road["type"], str(road["id"]))
    np.testing.assert_array_equal(feature.points, [(p["x"], p["y"]) for p in road["geometry"]])
    assert {f.kind for f in scene.map_features} <= {
        "lane",
        "road_line",
        "road_edge",
        "crosswalk",
        "stop_sign",
        "speed_bump",
        "driveway",
    }


def test_is_source_claims_json_files_by_name_and_reading_names_the_layouts(folder: Path, tmp_path: Path) -> None:
    assert all(womd_json.is_source(folder / name) for name in COUNTS)
    assert not womd_json.is_source(folder / "SOURCE.md")
    assert not womd_json.is_source(folder)
    av2_map = tmp_path / "log_map_archive_0a1b.json"
    # Named like an AV2 map: refused even if it happened to contain an "objects" key.
    av2_map.write_text(json.dumps({"objects": [], "lane_segments": {}, "drivable_areas": {}}))
    assert not womd_json.is_source(av2_map)
    # Any other .json looks like data by its name: reading it says which layouts are read.
    other = tmp_path / "config.json"
    other.write_text(json.dumps({"lane_segments": {}, "pedestrian_crossings": {}}))
    assert womd_json.is_source(other)
    with pytest.raises(DataError) as info:
        list(iter_scenes(other))
    err = info.value
    assert err.file == str(other) and "not a WOMD JSON layout" in err.problem
    assert "lane_segments" in err.problem and "GPUDrive" in err.problem and "Nocturne" in err.problem


def test_iter_scenes_reads_the_folder(folder: Path) -> None:
    scenes = list(iter_scenes(folder, format="womd-json"))
    assert [s.id for s in scenes] == [COUNTS[name][0] for name in sorted(COUNTS)]


def test_auto_detection_reads_the_folder(folder: Path) -> None:
    for module in FORMAT_MODULES.values():
        # Other loaders are written alongside this one; until they all import, auto cannot run.
        try:
            importlib.import_module(module)
        except ImportError as exc:
            pytest.skip(f"format module {module} not importable yet: {exc}")
    assert sorted(s.id for s in iter_scenes(folder)) == sorted(c[0] for c in COUNTS.values())


# --- bad input -------------------------------------------------------------------------------


@pytest.fixture
def raw(folder: Path) -> dict:
    """The smallest real scenario, parsed, for editing."""
    return json.loads((folder / SMALL).read_text())


def dump(tmp_path: Path, data: dict, name: str = "edited.json") -> Path:
    path = tmp_path / name
    path.write_text(json.dumps(data))  # allow_nan: NaN is written as the (non-standard) NaN literal
    return path


def fails(path: Path) -> DataError:
    with pytest.raises(DataError) as info:
        read_one(path)
    return info.value


def first_valid_step(obj: dict) -> int:
    return obj["valid"].index(True)


@pytest.mark.parametrize("field", ["valid", "position", "velocity", "heading", "length", "type", "id"])
def test_object_missing_a_field_names_object_and_field(raw: dict, tmp_path: Path, field: str) -> None:
    del raw["objects"][3][field]
    path = dump(tmp_path, raw)
    err = fails(path)
    assert (err.file, err.record, err.field) == (str(path), 3, field)


@pytest.mark.parametrize(
    ("drop", "field"),
    [
        (("objects",), "objects"),
        (("scenario_id",), "scenario_id"),
        (("roads",), "roads"),
        (("metadata",), "metadata"),
        (("metadata", "sdc_track_index"), "metadata.sdc_track_index"),
        (("metadata", "tracks_to_predict"), "metadata.tracks_to_predict"),
    ],
)
def test_file_missing_a_field_names_the_field(raw: dict, tmp_path: Path, drop: tuple, field: str) -> None:
    parent = raw
    for key in drop[:-1]:
        parent = parent[key]
    del parent[drop[-1]]
    path = dump(tmp_path, raw)
    err = fails(path)
    assert (err.file, err.record, err.field) == (str(path), None, field)


def test_position_step_without_y_names_object(raw: dict, tmp_path: Path) -> None:
    del raw["objects"][2]["position"][7]["y"]
    err = fails(dump(tmp_path, raw))
    assert (err.record, err.field) == (2, "position")


def test_short_step_list_names_object(raw: dict, tmp_path: Path) -> None:
    raw["objects"][4]["heading"] = raw["objects"][4]["heading"][:-1]
    err = fails(dump(tmp_path, raw))
    assert (err.record, err.field) == (4, "heading")
    assert "91" in err.problem


@pytest.mark.parametrize("field", ["position", "velocity"])
def test_nan_at_a_valid_step(raw: dict, tmp_path: Path, field: str) -> None:
    obj = raw["objects"][6]
    obj[field][first_valid_step(obj)]["x"] = float("nan")
    path = dump(tmp_path, raw)
    err = fails(path)
    assert (err.file, err.record, err.field) == (str(path), 6, field)


def test_null_heading_at_a_valid_step(raw: dict, tmp_path: Path) -> None:
    obj = raw["objects"][1]
    obj["heading"][first_valid_step(obj)] = None
    err = fails(dump(tmp_path, raw))
    assert (err.record, err.field) == (1, "heading")


@pytest.mark.parametrize("field", ["position", "velocity", "heading"])
def test_sentinel_at_a_valid_step(raw: dict, tmp_path: Path, field: str) -> None:
    obj = raw["objects"][5]
    step = first_valid_step(obj)
    if field == "heading":
        obj["heading"][step] = -10000
    else:
        obj[field][step] = {**obj[field][step], "x": -10000.0}
    path = dump(tmp_path, raw)
    err = fails(path)
    assert (err.file, err.record, err.field) == (str(path), 5, field)
    assert f"step {step}" in err.problem


def test_nan_at_an_invalid_step_is_masked(raw: dict, tmp_path: Path) -> None:
    i = next(k for k, o in enumerate(raw["objects"]) if not all(o["valid"]))
    step = raw["objects"][i]["valid"].index(False)
    raw["objects"][i]["position"][step]["x"] = float("nan")
    tracks = read_one(dump(tmp_path, raw)).tracks
    assert tracks.positions[i, step, 0] == 0.0


def test_unknown_type_names_object(raw: dict, tmp_path: Path) -> None:
    raw["objects"][9]["type"] = "hovercraft"
    path = dump(tmp_path, raw)
    err = fails(path)
    assert (err.file, err.record, err.field) == (str(path), 9, "type")
    assert "hovercraft" in err.problem


def test_non_boolean_valid_flag(raw: dict, tmp_path: Path) -> None:
    raw["objects"][8]["valid"][0] = 0.5
    err = fails(dump(tmp_path, raw))
    assert (err.record, err.field) == (8, "valid")


def test_empty_objects_list(raw: dict, tmp_path: Path) -> None:
    raw["objects"] = []
    path = dump(tmp_path, raw)
    err = fails(path)
    assert (err.file, err.record, err.field) == (str(path), None, "objects")


def test_sdc_index_out_of_range(raw: dict, tmp_path: Path) -> None:
    raw["metadata"]["sdc_track_index"] = len(raw["objects"])
    err = fails(dump(tmp_path, raw))
    assert (err.record, err.field) == (None, "metadata.sdc_track_index")


def test_track_to_predict_out_of_range(raw: dict, tmp_path: Path) -> None:
    raw["metadata"]["tracks_to_predict"].append({"track_index": 999, "difficulty": 0})
    err = fails(dump(tmp_path, raw))
    assert err.field == "metadata.tracks_to_predict.track_index"
    assert err.record == len(raw["metadata"]["tracks_to_predict"]) - 1


def test_road_without_geometry_names_the_road(raw: dict, tmp_path: Path) -> None:
    del raw["roads"][12]["geometry"]
    err = fails(dump(tmp_path, raw))
    assert (err.record, err.field) == ("roads[12]", "geometry")


def test_malformed_json_names_file_line_and_column(tmp_path: Path) -> None:
    path = tmp_path / "broken.json"
    path.write_text('{\n  "scenario_id": "x",\n  "objects": [1, 2,,]\n}')
    err = fails(path)
    assert (err.file, err.record, err.field) == (str(path), None, None)
    assert "line 3, column 20" in err.problem


def test_top_level_not_an_object(tmp_path: Path) -> None:
    path = tmp_path / "list.json"
    path.write_text("[1, 2, 3]")
    err = fails(path)
    assert (err.file, err.record, err.field) == (str(path), None, None)


# --- found by fuzzing (tests/datasets/test_fuzz_loaders.py) ------------------------------------


@pytest.mark.parametrize("value", [True, "12.5", [1.0]], ids=["true", "string", "list"])
def test_json_true_or_a_string_where_a_number_is_due_is_refused(raw: dict, tmp_path: Path, value) -> None:
    # numpy read true as 1.0 and "12.5" as 12.5 without a word: a position moved, silently
    obj = raw["objects"][6]
    step = first_valid_step(obj)
    obj["position"][step]["x"] = value
    err = fails(dump(tmp_path, raw))
    assert (err.record, err.field) == (6, "position") and f"step {step}" in err.problem
    raw["objects"][6]["position"][step]["x"] = 1.0
    raw["objects"][2]["width"] = "2.0"
    assert (fails(dump(tmp_path, raw)).record, fails(dump(tmp_path, raw)).field) == (2, "width")


def test_a_json_integer_beyond_float_range_is_a_data_error(raw: dict, tmp_path: Path) -> None:
    # json reads 1e400 written as an integer exactly; numpy's float conversion raised OverflowError
    obj = raw["objects"][6]
    obj["heading"][first_valid_step(obj)] = 10**400
    err = fails(dump(tmp_path, raw))
    assert (err.record, err.field) == (6, "heading")


def test_a_track_id_used_twice_is_refused(raw: dict, tmp_path: Path) -> None:
    raw["objects"][9]["id"] = raw["objects"][3]["id"]
    err = fails(dump(tmp_path, raw))
    assert err.field == "id" and "agents 3 and 9" in err.problem


# --- the Nocturne layout (the conversion a real file goes through: tests/conftest.py) -----


def test_a_nocturne_file_reads_as_its_gpudrive_original(folder: Path, raw: dict, tmp_path: Path, nocturne_layout):
    original = read_one(folder / SMALL)
    path = dump(tmp_path, nocturne_layout(raw, SMALL), "scenario.json")
    scene = read_one(path)
    tracks, want = scene.tracks, original.tracks
    assert scene.id == SMALL and scene.current_index == 10 and tracks.dt == 0.1
    # SOURCE.md: 15 vehicles, 5 of them valid at all 91 steps, 177 road features
    assert dict(Counter(tracks.types)) == {"vehicle": 15} and int(tracks.fully_valid(91).sum()) == 5
    np.testing.assert_array_equal(tracks.valid, want.valid)
    np.testing.assert_array_equal(tracks.positions, want.positions)
    np.testing.assert_array_equal(tracks.velocities, want.velocities)
    # degrees back to radians: the original's headings to rounding
    np.testing.assert_allclose(wrap_angle(tracks.headings - want.headings), 0.0, atol=1e-12)
    obj = raw["objects"][0]
    assert obj["valid"][0] and obj["heading"][0] == pytest.approx(-1.6920893828021448)
    assert nocturne_layout(raw, SMALL)["objects"][0]["heading"][0] == pytest.approx(-96.9495, abs=1e-4)
    assert tracks.headings[0, 0] == pytest.approx(-1.6920893828021448, abs=1e-12)
    # no height in the layout: length and width kept, height 0 (unknown)
    np.testing.assert_array_equal(tracks.extents[..., :2], want.extents[..., :2])
    assert not tracks.extents[..., 2].any() and tracks.has_extent.all()
    # no ids: the objects' indices; no ego: None, never guessed; nothing to predict
    assert list(tracks.ids) == [str(i) for i in range(15)]
    assert tracks.ego_index is None and not tracks.predict.any()
    assert len(scene.map_features) == 177
    assert [f.kind for f in scene.map_features] == [f.kind for f in original.map_features]
    assert [f.id for f in scene.map_features[:3]] == ["0", "1", "2"]
    for got, exp in zip(scene.map_features, original.map_features, strict=True):
        np.testing.assert_array_equal(got.points, exp.points)


def test_a_nocturne_scene_serves_prediction_and_says_why_not_occlusion(raw: dict, tmp_path: Path, nocturne_layout):
    scene = read_one(dump(tmp_path, nocturne_layout(raw, SMALL), "scenario.json"))
    assert len(select_trajectories([scene], "vehicle")) == 5
    assert occlusion_problem(scene) == NO_EGO


def test_nocturne_ego_flag_and_ids_where_a_file_has_them(raw: dict, tmp_path: Path, nocturne_layout) -> None:
    data = nocturne_layout(raw, SMALL)
    data["objects"][14]["is_av"] = True  # the SDC of the original
    for i, obj in enumerate(data["objects"]):
        obj["id"] = 100 + i
    tracks = read_one(dump(tmp_path, data)).tracks
    assert tracks.ego_index == 14 and tracks.ids[14] == "114"
    del data["objects"][3]["id"]  # ids on some objects only: which is which?
    err = fails(dump(tmp_path, data))
    assert (err.record, err.field) == (3, "id")
    data["objects"][3]["id"] = 103
    data["objects"][2]["is_av"] = True
    assert fails(dump(tmp_path, data)).field == "is_av"


def test_a_nocturne_heading_is_read_in_degrees_at_valid_steps_only(raw: dict, tmp_path: Path, nocturne_layout) -> None:
    data = nocturne_layout(raw, SMALL)
    obj = data["objects"][6]
    step = first_valid_step(obj)
    obj["heading"][step] = 90.0
    invalid = obj["valid"].index(False) if False in obj["valid"] else None
    tracks = read_one(dump(tmp_path, data)).tracks
    assert tracks.headings[6, step] == pytest.approx(math.pi / 2)
    if invalid is not None:
        assert tracks.headings[6, invalid] == 0.0
    obj["heading"][step] = SENTINEL  # the sentinel at a valid step is refused, as in GPUDrive's layout
    assert (fails(dump(tmp_path, data)).record, fails(dump(tmp_path, data)).field) == (6, "heading")


def test_a_gpudrive_file_without_its_top_level_fields_is_not_read_as_nocturne(raw: dict, tmp_path: Path) -> None:
    # the layouts differ in their fields: objects with a height are GPUDrive's, whose headings are
    # radians; reading them as Nocturne's degrees would shrink every heading 57-fold, silently
    del raw["scenario_id"], raw["metadata"]
    err = fails(dump(tmp_path, raw))
    assert (err.record, err.field) == (None, "scenario_id") and "GPUDrive's objects" in err.problem
