"""ScenarioNet pickle loader: the six nuScenes-mini scenes read exactly as SOURCE.md counts them,
pickles are unpickled through an allow-list (a pickle that asks for os.system is refused, never
run), and bad input fails with a DataError that names the file, the track and the field."""

from __future__ import annotations

import importlib
import os
import pickle
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from navsds.datasets import DataError, iter_scenes, scenarionet
from navsds.datasets.sources import FORMAT_MODULES
from navsds.datasets.types import wrap_angle

pytestmark = pytest.mark.real_data

FOLDER = "nuscenes_mini_scenarionet"
SMALL = "nuscenes_2/0.pkl"  # scene-0757, 30 tracks: the cheapest base for edited copies

# file: (scene id, steps, tracks by type, map features) -- the SOURCE.md table
COUNTS = {
    "nuscenes_0/sd_nuscenes_v1.0-mini_scene-0061.pkl": (
        "scene-0061",
        191,
        {"vehicle": 24, "pedestrian": 60, "cyclist": 6, "traffic_cone": 71, "traffic_barrier": 65},
        586,
    ),
    "nuscenes_0/sd_nuscenes_v1.0-mini_scene-0103.pkl": (
        "scene-0103",
        196,
        {"vehicle": 61, "pedestrian": 46, "cyclist": 7, "traffic_cone": 8},
        513,
    ),
    "nuscenes_1/sd_nuscenes_v1.0-mini_scene-0553.pkl": (
        "scene-0553",
        201,
        {"vehicle": 28, "pedestrian": 12, "cyclist": 1, "traffic_barrier": 16},
        577,
    ),
    "nuscenes_1/sd_nuscenes_v1.0-mini_scene-0655.pkl": (
        "scene-0655",
        201,
        {"vehicle": 111, "pedestrian": 7, "traffic_cone": 23},
        460,
    ),
    "nuscenes_2/0.pkl": ("scene-0757", 201, {"vehicle": 22, "pedestrian": 2, "cyclist": 1, "traffic_cone": 5}, 192),
    "nuscenes_2/1.pkl": (
        "scene-0796",
        196,
        {"vehicle": 39, "pedestrian": 11, "cyclist": 1, "traffic_barrier": 1},
        445,
    ),
}
TRACKS = {"scene-0061": 226, "scene-0103": 122, "scene-0553": 57, "scene-0655": 141, "scene-0757": 30, "scene-0796": 52}


@pytest.fixture(scope="module")
def folder(shared_data) -> Path:
    return shared_data(FOLDER)


def read_one(path: Path):
    scenes = list(scenarionet.read_source(path))
    assert len(scenes) == 1
    return scenes[0]


@pytest.mark.parametrize("name", sorted(COUNTS))
def test_counts_match_source_md(folder: Path, name: str) -> None:
    scene_id, steps, by_type, features = COUNTS[name]
    scene = read_one(folder / name)
    assert scene.id == scene_id
    assert scene.tracks.num_steps == steps
    assert dict(Counter(scene.tracks.types)) == by_type
    assert scene.tracks.num_agents == TRACKS[scene_id] == sum(by_type.values())
    assert len(scene.map_features) == features
    assert scene.tracks.dt == pytest.approx(0.1)
    assert scene.tracks.ids[scene.tracks.ego_index] == "ego"


def test_six_scenes_under_the_folder_index_pickles_not_counted(folder: Path) -> None:
    assert not scenarionet.is_source(folder / "nuscenes_0" / "dataset_mapping.pkl")
    assert not scenarionet.is_source(folder / "nuscenes_1" / "dataset_summary.pkl")
    assert not scenarionet.is_source(folder / "SOURCE.md")
    assert not scenarionet.is_source(folder / "nuscenes_0")
    scenes = list(iter_scenes(folder, format="scenarionet"))
    assert [s.id for s in scenes] == [COUNTS[name][0] for name in sorted(COUNTS)]


def test_auto_detection_reads_the_folder(folder: Path) -> None:
    for module in FORMAT_MODULES.values():
        # Other loaders are written alongside this one; until they all import, auto cannot run.
        try:
            importlib.import_module(module)
        except ImportError as exc:
            pytest.skip(f"format module {module} not importable yet: {exc}")
    assert len(list(iter_scenes(folder))) == 6


def test_arrays_follow_the_contract(folder: Path) -> None:
    path = folder / "nuscenes_0/sd_nuscenes_v1.0-mini_scene-0103.pkl"
    raw = scenarionet.restricted_load(path)
    scene = read_one(path)
    tracks = scene.tracks
    assert list(tracks.ids) == list(raw["tracks"])
    assert scene.source == str(path) and scene.current_index is None
    for i, (tid, track) in enumerate(raw["tracks"].items()):
        state = track["state"]
        valid = state["valid"] > 0
        np.testing.assert_array_equal(tracks.valid[i], valid)
        np.testing.assert_array_equal(tracks.positions[i, valid], state["position"][valid, :2])
        np.testing.assert_array_equal(tracks.velocities[i, valid], state["velocity"][valid])
        np.testing.assert_allclose(tracks.headings[i, valid], wrap_angle(state["heading"][valid]), atol=1e-12)
        assert not tracks.positions[i, ~valid].any()
        if tid != "ego":
            size = np.concatenate([state["length"], state["width"], state["height"]], axis=1)
            np.testing.assert_array_equal(tracks.extents[i, valid], size[valid])
        assert scene.extras["detailed_type"][i] == track["metadata"]["type"]

    fid, feature = next(iter(raw["map_features"].items()))
    assert (scene.map_features[0].kind, scene.map_features[0].id) == (feature["type"].lower(), fid)
    np.testing.assert_array_equal(scene.map_features[0].points, np.asarray(feature["polyline"])[:, :2])
    assert all(f.points.ndim == 2 and f.points.shape[1] == 2 for f in scene.map_features)
    assert {f.kind for f in scene.map_features} == {
        "lane_surface_street",
        "road_line_broken_single_white",
        "road_line_solid_single_yellow",
        "road_line_solid_single_white",
    }


@pytest.mark.parametrize("name", sorted(COUNTS))
def test_ego_box_is_longer_than_wide(folder: Path, name: str) -> None:
    """SOURCE.md: the converter stores the ego as 1.73 long x 4.08 wide; the loader transposes it."""
    tracks = read_one(folder / name).tracks
    ego = tracks.ego_index
    valid = tracks.valid[ego]
    assert (tracks.extents[ego, valid, 0] > tracks.extents[ego, valid, 1]).all()
    np.testing.assert_allclose(tracks.extents[ego, valid][0], [4.08, 1.73, 1.56])
    # Other vehicles are stored the right way round and are left as they are.
    vehicles = (tracks.types == "vehicle") & (np.arange(tracks.num_agents) != ego)
    length, width = tracks.extents[vehicles, :, 0], tracks.extents[vehicles, :, 1]
    assert (length[tracks.valid[vehicles]] >= width[tracks.valid[vehicles]]).mean() > 0.95


# --- the restricted unpickler ----------------------------------------------------------------


class _RunsACommand:
    """Pickles as a call to os.system: what a malicious scenario file would contain."""

    def __init__(self, command: str) -> None:
        self.command = command

    def __reduce__(self):
        return (os.system, (self.command,))


class _CallsEval:
    def __reduce__(self):
        return (eval, ("1 + 1",))


def test_pickle_asking_for_os_system_is_refused_not_run(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"id": "x", "tracks": _RunsACommand(f"touch {marker}")}, protocol=4))
    assert scenarionet.is_source(path)  # a .pkl like any other: the refusal happens on loading
    for load in (scenarionet.restricted_load, read_one):
        with pytest.raises(DataError) as info:
            load(path)
        err = info.value
        assert (err.file, err.record, err.field) == (str(path), None, "pickle")
        assert f"{os.system.__module__}.system" in err.problem and "not allowed" in err.problem
    assert not marker.exists()


def test_builtins_beyond_containers_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "eval.pkl"
    path.write_bytes(pickle.dumps(_CallsEval(), protocol=4))
    with pytest.raises(DataError) as info:
        scenarionet.restricted_load(path)
    assert info.value.field == "pickle" and "builtins.eval" in info.value.problem


def test_arrays_pickled_by_either_numpy_or_protocol_load(folder: Path, tmp_path: Path) -> None:
    # The real files name numpy.core (numpy 1); a re-dump here names numpy._core (numpy 2), and
    # protocol 5 pickles contiguous arrays through _frombuffer.
    raw = scenarionet.restricted_load(folder / SMALL)
    for protocol in (3, 4, 5):
        path = tmp_path / f"p{protocol}.pkl"
        path.write_bytes(pickle.dumps(raw, protocol=protocol))
        again = scenarionet.restricted_load(path)
        np.testing.assert_array_equal(
            again["tracks"]["ego"]["state"]["position"], raw["tracks"]["ego"]["state"]["position"]
        )
        assert read_one(path).id == "scene-0757"


def test_truncated_pickle(folder: Path, tmp_path: Path) -> None:
    path = tmp_path / "cut.pkl"
    path.write_bytes((folder / SMALL).read_bytes()[:5000])
    with pytest.raises(DataError) as info:
        read_one(path)
    assert (info.value.file, info.value.record, info.value.field) == (str(path), None, "pickle")


# --- bad input -------------------------------------------------------------------------------


@pytest.fixture
def raw(folder: Path) -> dict:
    """The smallest real scene, unpickled, for editing."""
    return scenarionet.restricted_load(folder / SMALL)


def dump(tmp_path: Path, data: object) -> Path:
    path = tmp_path / "edited.pkl"
    path.write_bytes(pickle.dumps(data, protocol=4))
    return path


def fails(path: Path) -> DataError:
    with pytest.raises(DataError) as info:
        read_one(path)
    return info.value


def some_track(raw: dict) -> str:
    """A non-ego track with at least one valid step."""
    return next(t for t, v in raw["tracks"].items() if t != "ego" and v["state"]["valid"].any())


@pytest.mark.parametrize(
    ("key", "field"),
    [("tracks", "tracks"), ("metadata", "metadata"), ("map_features", "map_features")],
)
def test_scene_missing_a_field(raw: dict, tmp_path: Path, key: str, field: str) -> None:
    del raw[key]
    path = dump(tmp_path, raw)
    err = fails(path)
    assert (err.file, err.record, err.field) == (str(path), None, field)


@pytest.mark.parametrize("key", ["sdc_id", "sample_rate"])
def test_metadata_missing_a_field(raw: dict, tmp_path: Path, key: str) -> None:
    del raw["metadata"][key]
    err = fails(dump(tmp_path, raw))
    assert (err.record, err.field) == (None, f"metadata.{key}")


def test_sdc_id_not_a_track(raw: dict, tmp_path: Path) -> None:
    raw["metadata"]["sdc_id"] = "nobody"
    err = fails(dump(tmp_path, raw))
    assert (err.record, err.field) == (None, "metadata.sdc_id")


def test_empty_tracks(raw: dict, tmp_path: Path) -> None:
    raw["tracks"] = {}
    err = fails(dump(tmp_path, raw))
    assert (err.record, err.field) == (None, "tracks")


@pytest.mark.parametrize("key", ["position", "velocity", "heading", "valid", "length", "width", "height"])
def test_track_missing_a_state_field(raw: dict, tmp_path: Path, key: str) -> None:
    tid = some_track(raw)
    del raw["tracks"][tid]["state"][key]
    path = dump(tmp_path, raw)
    err = fails(path)
    assert (err.file, err.record, err.field) == (str(path), tid, f"state.{key}")


@pytest.mark.parametrize("key", ["type", "state"])
def test_track_missing_type_or_state(raw: dict, tmp_path: Path, key: str) -> None:
    tid = some_track(raw)
    del raw["tracks"][tid][key]
    err = fails(dump(tmp_path, raw))
    assert (err.record, err.field) == (tid, key)


@pytest.mark.parametrize(
    ("key", "field"),
    [("position", "state.position"), ("heading", "state.heading"), ("width", "state.length/width/height")],
)
def test_nan_at_a_valid_step(raw: dict, tmp_path: Path, key: str, field: str) -> None:
    tid = some_track(raw)
    state = raw["tracks"][tid]["state"]
    step = int(np.flatnonzero(state["valid"])[0])
    state[key][step] = np.nan
    path = dump(tmp_path, raw)
    err = fails(path)
    assert (err.file, err.record, err.field) == (str(path), tid, field)
    assert f"step {step}" in err.problem


def test_nan_at_an_invalid_step_is_masked(raw: dict, tmp_path: Path) -> None:
    tid, track = next((t, v) for t, v in raw["tracks"].items() if not v["state"]["valid"].all())
    step = int(np.flatnonzero(track["state"]["valid"] == 0)[0])
    track["state"]["position"][step] = np.nan
    tracks = read_one(dump(tmp_path, raw)).tracks
    i = list(tracks.ids).index(tid)
    assert not tracks.positions[i, step].any()


def test_unknown_type(raw: dict, tmp_path: Path) -> None:
    tid = some_track(raw)
    raw["tracks"][tid]["type"] = "HOVERCRAFT"
    err = fails(dump(tmp_path, raw))
    assert (err.record, err.field) == (tid, "type")
    assert "'HOVERCRAFT'" in err.problem  # as the file spells it


def test_steps_disagree_between_tracks(raw: dict, tmp_path: Path) -> None:
    tid = some_track(raw)
    raw["tracks"][tid]["state"]["heading"] = raw["tracks"][tid]["state"]["heading"][:-1]
    err = fails(dump(tmp_path, raw))
    assert (err.record, err.field) == (tid, "state.heading")


def test_valid_flags_must_be_zero_or_one(raw: dict, tmp_path: Path) -> None:
    tid = some_track(raw)
    raw["tracks"][tid]["state"]["valid"][0] = 0.5
    err = fails(dump(tmp_path, raw))
    assert (err.record, err.field) == (tid, "state.valid")


def test_map_feature_without_points(raw: dict, tmp_path: Path) -> None:
    fid = next(iter(raw["map_features"]))
    del raw["map_features"][fid]["polyline"]
    raw["map_features"][fid].pop("polygon", None)
    err = fails(dump(tmp_path, raw))
    assert (err.record, err.field) == (f"map_features/{fid}", "polyline")


# --- found by fuzzing (tests/datasets/test_fuzz_loaders.py) ------------------------------------


def test_a_pickle_frame_longer_than_the_platform_allows_is_a_data_error(folder: Path, tmp_path: Path) -> None:
    # protocol 4 opens with FRAME and an 8-byte length: one past sys.maxsize raised OverflowError
    data = bytearray((folder / SMALL).read_bytes())
    assert data[2] == pickle.FRAME[0]
    data[3:11] = (2**63 + 5).to_bytes(8, "little")
    path = tmp_path / "frame.pkl"
    path.write_bytes(bytes(data))
    assert fails(path).field == "pickle"


def test_a_memo_index_of_billions_is_refused_without_allocating_its_memo(folder: Path, tmp_path: Path) -> None:
    # The flipped byte the fuzzer found: BININT1 0 + BINPUT ... becomes LONG_BINPUT 2266851476, which
    # made the C unpickler grow its memo to 4.5 billion entries and zero-fill them (36 GB: a
    # MemoryError here, a machine swapping where that much can be had). Now the memo is a dict and the
    # index costs nothing: the pickle fails on the bytes that follow it.
    import tracemalloc

    data = bytearray((folder / SMALL).read_bytes())
    assert data[11059] == 0x85
    data[11059] = 0x72  # LONG_BINPUT
    path = tmp_path / "memo.pkl"
    path.write_bytes(bytes(data))
    tracemalloc.start()
    try:
        err = fails(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert err.field == "pickle"
    assert peak < 100 * 2**20, f"reading a 650 KB pickle took {peak / 2**20:.0f} MB"


def test_an_array_rebuilt_at_a_size_the_file_names_is_refused(tmp_path: Path) -> None:
    # numpy builds arrays empty and fills them from their bytes; a _reconstruct of a named size would
    # allocate it before any check
    import numpy._core.multiarray as multiarray

    class Huge:
        def __reduce__(self):
            return (multiarray._reconstruct, (np.ndarray, (2**40,), b"b"))

    path = tmp_path / "huge.pkl"
    path.write_bytes(pickle.dumps({"tracks": Huge()}, protocol=4))
    err = fails(path)
    assert err.field == "pickle" and "(0,)" in err.problem


def test_a_negative_box_size_is_refused(raw: dict, tmp_path: Path) -> None:
    track = some_track(raw)
    state = raw["tracks"][track]["state"]
    step = int(np.flatnonzero(state["valid"])[0])
    state["width"][step] = -state["width"][step]  # one flipped sign bit
    err = fails(dump(tmp_path, raw))
    assert err.field == "extents"


def test_a_pickle_cut_inside_an_opcode_argument_is_a_data_error(folder: Path, tmp_path: Path) -> None:
    # Python's unpickler raised struct.error where the bytes ended inside a 4- or 8-byte argument
    data = (folder / SMALL).read_bytes()
    path = tmp_path / "cut.pkl"
    for cut in (5, 7):  # inside FRAME's 8-byte length
        path.write_bytes(data[:cut])
        assert fails(path).field == "pickle"
