"""Specification of the Argoverse 2 loader (navsds.datasets.argoverse2).

Counts come from /work/shared/data/argoverse2/SOURCE.md (one motion-forecasting scenario, one
sensor log). Bad inputs are derived from the real files with pyarrow and written to tmp_path.
"""

from __future__ import annotations

import math
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pyarrow.parquet as pq
import pytest
from shapely.geometry import LineString, Point, Polygon
from shapely.ops import unary_union

from navsds.datasets import DataError, iter_scenes, iter_sources
from navsds.datasets import argoverse2 as av2
from navsds.datasets.types import TYPE_CATEGORY

SCENARIO_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
LOG_ID = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"

pytestmark = pytest.mark.real_data


# ---------------------------------------------------------------------------------------------
# fixtures


@pytest.fixture(scope="module")
def root(shared_data) -> Path:
    return shared_data("argoverse2")


@pytest.fixture(scope="module")
def scenario_dir(root: Path) -> Path:
    return root / "motion_forecasting" / SCENARIO_ID


@pytest.fixture(scope="module")
def scenario_file(scenario_dir: Path) -> Path:
    return scenario_dir / f"scenario_{SCENARIO_ID}.parquet"


@pytest.fixture(scope="module")
def log_dir(root: Path) -> Path:
    return root / "sensor" / LOG_ID


@pytest.fixture(scope="module")
def scenario(scenario_dir: Path):
    (scene,) = av2.read_source(scenario_dir)
    return scene


@pytest.fixture(scope="module")
def sensor(log_dir: Path):
    (scene,) = av2.read_source(log_dir)
    return scene


def path_length(points: np.ndarray) -> float:
    """Sum of step displacements of a [T, 2] path, metres."""
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


# ---------------------------------------------------------------------------------------------
# source detection


def test_sources_are_the_scenario_folder_or_file_and_the_log_folder(root, scenario_dir, scenario_file, log_dir):
    assert av2.is_source(scenario_dir)
    assert av2.is_source(scenario_file)
    assert av2.is_source(log_dir)
    assert not av2.is_source(root)
    assert not av2.is_source(root / "motion_forecasting")
    assert not av2.is_source(root / "SOURCE.md")
    assert not av2.is_source(log_dir / "annotations.feather")


def test_registry_finds_both_sources_without_descending_into_them(root, scenario_dir, log_dir):
    found = list(iter_sources(root, format="av2"))
    assert found == [("av2", scenario_dir), ("av2", log_dir)]
    assert [s.id for s in iter_scenes(root, format="av2")] == [SCENARIO_ID, LOG_ID]


def test_the_parquet_file_reads_as_its_folder(scenario_file, scenario):
    (scene,) = av2.read_source(scenario_file)
    assert scene.id == scenario.id
    np.testing.assert_array_equal(scene.tracks.positions, scenario.tracks.positions)


def test_every_av2_type_name_has_a_model_category():
    assert set(av2.SCENARIO_TYPES) <= set(TYPE_CATEGORY)
    assert set(av2.SENSOR_CATEGORIES) <= set(TYPE_CATEGORY)
    assert len(av2.SENSOR_CATEGORIES) == 30


# ---------------------------------------------------------------------------------------------
# motion-forecasting scenario


def test_scenario_grid_is_110_steps_of_a_tenth_of_a_second(scenario, scenario_file):
    tracks = scenario.tracks
    assert scenario.id == SCENARIO_ID
    assert scenario.source == str(scenario_file)
    assert tracks.num_steps == 110
    assert tracks.dt == pytest.approx(0.1)
    assert scenario.current_index == 49


def test_scenario_has_58_tracks_by_type_with_the_av_typed_vehicle(scenario):
    tracks = scenario.tracks
    assert tracks.num_agents == 58
    assert Counter(tracks.types) == {
        "vehicle": 32,  # includes the AV, which the data types "vehicle"
        "pedestrian": 12,
        "static": 8,
        "riderless_bicycle": 4,
        "background": 2,
    }
    assert tracks.ids[tracks.ego_index] == "AV"
    assert tracks.types[tracks.ego_index] == "vehicle"
    assert tracks.valid[tracks.ego_index].sum() == 110


def test_scenario_is_valid_exactly_where_a_row_exists(scenario, scenario_file):
    tracks = scenario.tracks
    assert tracks.valid.sum() == 2434
    table = pq.read_table(scenario_file)
    ids = list(tracks.ids)
    rows = table.to_pylist()
    for row in rows[:: max(1, len(rows) // 50)]:
        a, t = ids.index(row["track_id"]), row["timestep"]
        assert tracks.valid[a, t]
        np.testing.assert_allclose(tracks.positions[a, t], [row["position_x"], row["position_y"]])
        # velocities and headings are the source's, not differentiated
        np.testing.assert_allclose(tracks.velocities[a, t], [row["velocity_x"], row["velocity_y"]])
        assert tracks.headings[a, t] == pytest.approx(row["heading"])
    invalid = ~tracks.valid
    assert not tracks.positions[invalid].any()
    assert not tracks.velocities[invalid].any()


def test_scenario_categories_and_predict_flags(scenario):
    tracks = scenario.tracks
    category = scenario.extras["object_category"]
    assert category.shape == (58,)
    assert np.bincount(category).tolist() == [51, 5, 1, 1]
    np.testing.assert_array_equal(tracks.predict, category >= 2)
    assert tracks.predict.sum() == 2
    (focal,) = np.flatnonzero(scenario.extras["focal"])
    assert tracks.ids[focal] == "138951"
    assert category[focal] == 3
    assert tracks.types[focal] == "vehicle"
    assert tracks.valid[focal].all()


def test_scenario_has_no_extents(scenario):
    assert not scenario.tracks.has_extent.any()
    assert not scenario.tracks.extents.any()


def test_scenario_map_counts_and_shapes(scenario):
    kinds = Counter(f.kind for f in scenario.map_features)
    assert kinds == {"lane": 71, "crosswalk": 6, "drivable_area": 2}
    for feature in scenario.map_features:
        assert feature.points.ndim == 2 and feature.points.shape[1] == 2
        assert np.isfinite(feature.points).all()
    for crosswalk in (f for f in scenario.map_features if f.kind == "crosswalk"):
        # edge1 forward, edge2 backward, closed: a simple (non-self-intersecting) quadrilateral
        assert crosswalk.points.shape == (5, 2)
        np.testing.assert_array_equal(crosswalk.points[0], crosswalk.points[-1])
        assert Polygon(crosswalk.points).is_valid
        assert Polygon(crosswalk.points).area > 1.0


def test_lane_centre_from_boundaries_matches_the_archived_centreline(scenario_dir):
    """Sensor-log archives have no centreline, so the loader averages the boundaries after
    resampling them by arc length; the scenario archive has both and checks that rule."""
    import json

    (archive,) = scenario_dir.glob("log_map_archive_*.json")
    lanes = json.loads(archive.read_text())["lane_segments"]
    worst = 0.0
    for lane in lanes.values():
        left, right, given = (
            np.array([[p["x"], p["y"]] for p in lane[k]])
            for k in ("left_lane_boundary", "right_lane_boundary", "centerline")
        )
        mine = av2.lane_centerline(left, right)
        np.testing.assert_allclose(mine[[0, -1]], given[[0, -1]], atol=0.25)
        line = LineString(given)
        worst = max(worst, max(line.distance(Point(p)) for p in mine))
    assert worst < 0.25


# ---------------------------------------------------------------------------------------------
# sensor log


def test_sensor_log_grid_is_156_sweeps_at_10_hz(sensor, log_dir):
    tracks = sensor.tracks
    assert sensor.id == LOG_ID
    assert sensor.source == str(log_dir)
    assert sensor.current_index is None
    assert tracks.num_steps == 156
    assert tracks.dt == 0.1  # the nominal lidar rate; the recorded sweep times are kept beside it
    stamps = sensor.timestamps
    assert stamps.shape == (156,) and stamps[0] == 0.0 and np.all(np.diff(stamps) > 0)
    assert stamps[-1] == pytest.approx(15.5, abs=0.05)  # SOURCE.md: 15.5 s span
    np.testing.assert_allclose(np.diff(stamps), 0.1, atol=0.01)


def test_sensor_log_has_146_tracks_by_category_plus_the_ego(sensor):
    tracks = sensor.tracks
    assert tracks.num_agents == 147
    assert tracks.ego_index == 146
    assert tracks.ids[146] == "ego"
    assert tracks.types[146] == "vehicle"
    assert tracks.categories[146] == "vehicle"
    assert Counter(tracks.types[:146]) == {
        "regular_vehicle": 47,
        "pedestrian": 38,
        "bollard": 41,
        "construction_cone": 6,
        "sign": 6,
        "bus": 3,
        "box_truck": 2,
        "large_vehicle": 1,
        "truck": 1,
        "bicycle": 1,
    }


def test_sensor_log_boxes_and_their_extents(sensor):
    tracks = sensor.tracks
    boxes = tracks.valid[:146]
    assert boxes.sum() == 12078
    assert tracks.valid[146].all()
    assert (tracks.extents[:146][boxes] > 0).all()
    assert not tracks.extents[:146][~boxes].any()
    np.testing.assert_array_equal(tracks.has_extent, np.arange(147) != 146)
    assert not tracks.extents[146].any()


def test_num_interior_pts_is_minus_one_where_there_is_no_box(sensor):
    interior = sensor.extras["num_interior_pts"]
    valid = sensor.tracks.valid.copy()
    assert interior.shape == (147, 156)
    assert interior.dtype == np.int64
    assert (interior[146] == -1).all()
    valid[146] = False
    assert (interior[~valid] == -1).all()
    assert (interior[valid] >= 0).all()
    assert (interior == 0).sum() == 1266  # annotated boxes with no lidar return


def test_ego_path_over_the_sweeps(sensor, log_dir):
    """SOURCE.md's 40.4 m is the path through *all* 2637 ego poses (15.9 s); the scene samples the
    ego at the 156 sweeps (15.5 s), which gives 38.2 m."""
    ego = sensor.tracks.positions[sensor.tracks.ego_index]
    assert path_length(ego) == pytest.approx(38.2, abs=0.05)
    poses = feather.read_table(log_dir / "city_SE3_egovehicle.feather")
    order = np.argsort(poses.column("timestamp_ns").to_numpy())
    xy = np.stack([poses.column(c).to_numpy()[order] for c in ("tx_m", "ty_m")], axis=1)
    assert poses.num_rows == 2637
    assert path_length(xy) == pytest.approx(40.4, abs=0.05)


def test_sensor_boxes_are_in_the_city_frame(sensor):
    """Composed poses put moving vehicles' headings along their motion, and the ego on the map."""
    tracks = sensor.tracks
    assert np.abs(tracks.positions[tracks.valid]).max() > 1000  # city coordinates, not ego-frame
    speed = np.linalg.norm(tracks.velocities, axis=-1)
    moving = tracks.valid & (speed > 3.0)
    moving[tracks.ego_index] = False
    assert moving.sum() > 500
    motion = np.arctan2(tracks.velocities[..., 1], tracks.velocities[..., 0])
    error = np.abs(np.angle(np.exp(1j * (motion - tracks.headings))))[moving]
    assert np.median(error) < 0.1
    area = unary_union([Polygon(f.points) for f in sensor.map_features if f.kind == "drivable_area"])
    ego = tracks.positions[tracks.ego_index]
    assert all(area.buffer(0.5).contains(Point(p)) for p in ego)


def test_sensor_velocities_are_differentiated_positions(sensor):
    tracks = sensor.tracks
    ego = tracks.ego_index
    inner = (tracks.positions[ego, 2:] - tracks.positions[ego, :-2]) / (2 * tracks.dt)
    np.testing.assert_allclose(tracks.velocities[ego, 1:-1], inner)


def test_sensor_map_counts(sensor):
    assert Counter(f.kind for f in sensor.map_features) == {"lane": 199, "crosswalk": 11, "drivable_area": 8}


# ---------------------------------------------------------------------------------------------
# pose composition


def test_yaw_quaternion_is_a_counter_clockwise_rotation_about_z():
    theta = 0.7
    rotation = av2.quaternion_to_matrix(np.array([math.cos(theta / 2), 0.0, 0.0, math.sin(theta / 2)]))
    c, s = math.cos(theta), math.sin(theta)
    np.testing.assert_allclose(rotation, [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-12)
    assert av2.yaw_of(rotation) == pytest.approx(theta)


def _yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    return math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)


def test_boxes_ahead_and_left_of_a_turned_ego_land_along_its_axes(tmp_path):
    """Ego at (100, 200) heading 30 deg; a box 10 m ahead, one 5 m to the left facing the ego's
    left, over two sweeps (the ego does not move)."""
    yaw = math.radians(30)
    folder = tmp_path / "synthetic-log"
    folder.mkdir()
    stamps = [1_000_000_000, 1_100_000_000]
    qw, qx, qy, qz = _yaw_quaternion(yaw)
    feather.write_feather(
        pa.table(
            {
                # an extra pose between the sweeps: the loader matches timestamps exactly
                "timestamp_ns": [stamps[0], 1_050_000_000, stamps[1]],
                "qw": [qw] * 3,
                "qx": [qx] * 3,
                "qy": [qy] * 3,
                "qz": [qz] * 3,
                "tx_m": [100.0] * 3,
                "ty_m": [200.0] * 3,
                "tz_m": [5.0] * 3,
            }
        ),
        folder / "city_SE3_egovehicle.feather",
    )
    bw, bx, by, bz = _yaw_quaternion(math.pi / 2)
    feather.write_feather(
        pa.table(
            {
                "timestamp_ns": [stamps[0], stamps[0], stamps[1], stamps[1]],
                "track_uuid": ["ahead", "left", "ahead", "left"],
                "category": ["REGULAR_VEHICLE", "PEDESTRIAN"] * 2,
                "length_m": [4.0, 0.5] * 2,
                "width_m": [2.0, 0.5] * 2,
                "height_m": [1.5, 1.8] * 2,
                "qw": [1.0, bw] * 2,
                "qx": [0.0, bx] * 2,
                "qy": [0.0, by] * 2,
                "qz": [0.0, bz] * 2,
                "tx_m": [10.0, 0.0] * 2,
                "ty_m": [0.0, 5.0] * 2,
                "tz_m": [0.0, 0.0] * 2,
                "num_interior_pts": [12, 0] * 2,
            }
        ),
        folder / "annotations.feather",
    )
    scene = av2.read_sensor_log(folder)
    tracks = scene.tracks
    assert list(tracks.ids) == ["ahead", "left", "ego"]
    heading = np.array([math.cos(yaw), math.sin(yaw)])
    left = np.array([-math.sin(yaw), math.cos(yaw)])
    ego = np.array([100.0, 200.0])
    np.testing.assert_allclose(tracks.positions[0], [ego + 10 * heading] * 2, atol=1e-9)
    np.testing.assert_allclose(tracks.positions[1], [ego + 5 * left] * 2, atol=1e-9)
    np.testing.assert_allclose(tracks.positions[2], [ego] * 2, atol=1e-9)
    np.testing.assert_allclose(tracks.headings, [[yaw] * 2, [yaw + math.pi / 2] * 2, [yaw] * 2], atol=1e-9)
    np.testing.assert_allclose(tracks.extents[0], [[4.0, 2.0, 1.5]] * 2)
    assert tracks.dt == pytest.approx(0.1)
    assert scene.extras["num_interior_pts"].tolist() == [[12, 12], [0, 0], [-1, -1]]
    assert scene.map_features == ()  # no map/ folder: a warning, not an error


def test_compose_poses_matches_homogeneous_matrices():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(2, 5, 4))
    rotations = av2.quaternion_to_matrix(q)
    np.testing.assert_allclose(
        rotations @ np.swapaxes(rotations, -1, -2), np.broadcast_to(np.eye(3), (2, 5, 3, 3)), atol=1e-12
    )
    t = rng.normal(size=(2, 5, 3))
    r, p = av2.compose_poses(rotations[0], t[0], rotations[1], t[1])
    h = np.zeros((2, 5, 4, 4))
    h[..., :3, :3], h[..., :3, 3], h[..., 3, 3] = rotations, t, 1.0
    expected = h[0] @ h[1]
    np.testing.assert_allclose(r, expected[:, :3, :3], atol=1e-12)
    np.testing.assert_allclose(p, expected[:, :3, 3], atol=1e-12)


# ---------------------------------------------------------------------------------------------
# bad input


def _bad_scenario(tmp_path: Path, scenario_file: Path, table: pa.Table) -> Path:
    folder = tmp_path / SCENARIO_ID
    folder.mkdir()
    path = folder / scenario_file.name
    pq.write_table(table, path)
    return path


def _bad_log(tmp_path: Path, log_dir: Path, annotations: pa.Table | None = None, poses: pa.Table | None = None) -> Path:
    folder = tmp_path / LOG_ID
    folder.mkdir()
    for name, table in (("annotations.feather", annotations), ("city_SE3_egovehicle.feather", poses)):
        if table is None:
            shutil.copyfile(log_dir / name, folder / name)
        else:
            feather.write_feather(table, folder / name)
    return folder


def _replace(table: pa.Table, name: str, values: list) -> pa.Table:
    i = table.column_names.index(name)
    return table.set_column(i, name, pa.array(values, type=table.schema.field(name).type))


def test_scenario_missing_column(tmp_path, scenario_file):
    table = pq.read_table(scenario_file).drop_columns(["heading"])
    path = _bad_scenario(tmp_path, scenario_file, table)
    with pytest.raises(DataError) as err:
        av2.read_scenario(path)
    assert (err.value.file, err.value.record, err.value.field) == (str(path), None, "heading")


def test_scenario_nan_position_is_named_by_make_tracks(tmp_path, scenario_file):
    table = pq.read_table(scenario_file)
    xs = table.column("position_x").to_pylist()
    xs[100] = float("nan")
    path = _bad_scenario(tmp_path, scenario_file, _replace(table, "position_x", xs))
    with pytest.raises(DataError) as err:
        av2.read_scenario(path.parent)
    assert (err.value.file, err.value.record, err.value.field) == (str(path), SCENARIO_ID, "positions")


def test_scenario_unknown_object_type(tmp_path, scenario_file):
    table = pq.read_table(scenario_file)
    types = ["hovercraft" if t == "static" else t for t in table.column("object_type").to_pylist()]
    path = _bad_scenario(tmp_path, scenario_file, _replace(table, "object_type", types))
    with pytest.raises(DataError, match="hovercraft") as err:
        av2.read_scenario(path)
    assert (err.value.file, err.value.record, err.value.field) == (str(path), SCENARIO_ID, "type")


def test_scenario_duplicate_row(tmp_path, scenario_file):
    table = pq.read_table(scenario_file)
    path = _bad_scenario(tmp_path, scenario_file, pa.concat_tables([table, table.slice(7, 1)]))
    with pytest.raises(DataError, match="duplicate") as err:
        av2.read_scenario(path)
    assert (err.value.file, err.value.record, err.value.field) == (str(path), table.num_rows, "timestep")


def test_scenario_timestep_off_the_grid(tmp_path, scenario_file):
    table = pq.read_table(scenario_file)
    steps = table.column("timestep").to_pylist()
    steps[3] = 110
    path = _bad_scenario(tmp_path, scenario_file, _replace(table, "timestep", steps))
    with pytest.raises(DataError) as err:
        av2.read_scenario(path)
    assert (err.value.file, err.value.record, err.value.field) == (str(path), 3, "timestep")


def test_scenario_null_track_id(tmp_path, scenario_file):
    table = pq.read_table(scenario_file)
    ids = table.column("track_id").to_pylist()
    ids[5] = None
    path = _bad_scenario(tmp_path, scenario_file, _replace(table, "track_id", ids))
    with pytest.raises(DataError) as err:
        av2.read_scenario(path)
    assert (err.value.file, err.value.record, err.value.field) == (str(path), 5, "track_id")


def test_sensor_missing_column(tmp_path, log_dir):
    table = feather.read_table(log_dir / "annotations.feather").drop_columns(["num_interior_pts"])
    folder = _bad_log(tmp_path, log_dir, annotations=table)
    with pytest.raises(DataError) as err:
        av2.read_sensor_log(folder)
    expected = (str(folder / "annotations.feather"), None, "num_interior_pts")
    assert (err.value.file, err.value.record, err.value.field) == expected


def test_sensor_missing_pose_column(tmp_path, log_dir):
    table = feather.read_table(log_dir / "city_SE3_egovehicle.feather").drop_columns(["qz"])
    folder = _bad_log(tmp_path, log_dir, poses=table)
    with pytest.raises(DataError) as err:
        av2.read_sensor_log(folder)
    assert (err.value.file, err.value.record, err.value.field) == (
        str(folder / "city_SE3_egovehicle.feather"),
        None,
        "qz",
    )


def test_sensor_nan_box_centre_is_named_by_make_tracks(tmp_path, log_dir):
    table = feather.read_table(log_dir / "annotations.feather")
    ty = table.column("ty_m").to_pylist()
    ty[42] = float("nan")
    folder = _bad_log(tmp_path, log_dir, annotations=_replace(table, "ty_m", ty))
    with pytest.raises(DataError) as err:
        av2.read_sensor_log(folder)
    expected = (str(folder / "annotations.feather"), LOG_ID, "positions")
    assert (err.value.file, err.value.record, err.value.field) == expected


def test_sensor_unknown_category(tmp_path, log_dir):
    table = feather.read_table(log_dir / "annotations.feather")
    cats = ["UFO" if c == "BICYCLE" else c for c in table.column("category").to_pylist()]
    folder = _bad_log(tmp_path, log_dir, annotations=_replace(table, "category", cats))
    with pytest.raises(DataError, match="'ufo'") as err:
        av2.read_sensor_log(folder)
    expected = (str(folder / "annotations.feather"), LOG_ID, "type")
    assert (err.value.file, err.value.record, err.value.field) == expected


def test_sensor_missing_ego_pose(tmp_path, log_dir):
    annotations = feather.read_table(log_dir / "annotations.feather")
    stamp = sorted(set(annotations.column("timestamp_ns").to_pylist()))[20]
    poses = feather.read_table(log_dir / "city_SE3_egovehicle.feather")
    keep = pa.array(np.asarray(poses.column("timestamp_ns").to_numpy()) != stamp)
    folder = _bad_log(tmp_path, log_dir, poses=poses.filter(keep))
    with pytest.raises(DataError, match="no ego pose") as err:
        av2.read_sensor_log(folder)
    expected = (str(folder / "city_SE3_egovehicle.feather"), stamp, "timestamp_ns")
    assert (err.value.file, err.value.record, err.value.field) == expected


def test_sensor_duplicate_row(tmp_path, log_dir):
    table = feather.read_table(log_dir / "annotations.feather")
    folder = _bad_log(tmp_path, log_dir, annotations=pa.concat_tables([table, table.slice(1000, 1)]))
    with pytest.raises(DataError, match="duplicate") as err:
        av2.read_sensor_log(folder)
    expected = (str(folder / "annotations.feather"), table.num_rows, "timestamp_ns")
    assert (err.value.file, err.value.record, err.value.field) == expected


def test_scenario_track_that_changes_type(tmp_path, scenario_file):
    table = pq.read_table(scenario_file)
    types = table.column("object_type").to_pylist()
    row = next(i for i, t in enumerate(types) if t == "vehicle" and i > 0 and types[i - 1] == "vehicle")
    types[row] = "pedestrian"
    path = _bad_scenario(tmp_path, scenario_file, _replace(table, "object_type", types))
    with pytest.raises(DataError, match="changes object_type") as err:
        av2.read_scenario(path)
    assert (err.value.file, err.value.record, err.value.field) == (str(path), row, "object_type")


def test_sensor_unreadable_annotations(tmp_path, log_dir):
    folder = _bad_log(tmp_path, log_dir)
    (folder / "annotations.feather").write_bytes(b"not arrow")
    with pytest.raises(DataError, match="cannot read") as err:
        av2.read_sensor_log(folder)
    assert (err.value.file, err.value.record, err.value.field) == (str(folder / "annotations.feather"), None, None)


def test_scenario_null_position_counts_as_non_finite(tmp_path, scenario_file):
    table = pq.read_table(scenario_file)
    ys = table.column("position_y").to_pylist()
    ys[9] = None
    path = _bad_scenario(tmp_path, scenario_file, _replace(table, "position_y", ys))
    with pytest.raises(DataError, match="non-finite") as err:
        av2.read_scenario(path)
    assert (err.value.file, err.value.record, err.value.field) == (str(path), SCENARIO_ID, "positions")


def test_sensor_text_where_numbers_are_due(tmp_path, log_dir):
    table = feather.read_table(log_dir / "annotations.feather")
    i = table.column_names.index("tx_m")
    text = pa.array([str(x) for x in table.column("tx_m").to_pylist()])
    folder = _bad_log(tmp_path, log_dir, annotations=table.set_column(i, "tx_m", text))
    with pytest.raises(DataError, match="numeric") as err:
        av2.read_sensor_log(folder)
    assert (err.value.file, err.value.record, err.value.field) == (str(folder / "annotations.feather"), None, "tx_m")


# ---------------------------------------------------------------------------------------------
# found by fuzzing (tests/datasets/test_fuzz_loaders.py)


def test_a_corrupt_feather_offset_is_a_data_error_not_a_crash(tmp_path, log_dir):
    # A flipped byte in a string column's offsets made pyarrow read outside the buffer: a
    # segmentation fault that killed the process. Read in a child process, so a crash fails this test
    # instead of ending the run.
    import struct
    import subprocess
    import sys

    annotations = feather.read_table(log_dir / "annotations.feather")
    folder = _bad_log(tmp_path, log_dir)
    feather.write_feather(annotations, folder / "annotations.feather", compression="uncompressed")
    data = bytearray((folder / "annotations.feather").read_bytes())
    offsets = annotations.column("category").combine_chunks().buffers()[1].to_pybytes()
    at = data.find(offsets[:64])
    assert at > 0
    data[at + 400 : at + 404] = struct.pack("<i", 2**31 - 16)  # slot 100 points 2 GB past the strings
    (folder / "annotations.feather").write_bytes(bytes(data))
    code = (
        "import sys\nfrom navsds.datasets import DataError, iter_scenes\n"
        f"try:\n    list(iter_scenes({str(folder)!r}))\nexcept DataError as err:\n    print(err)\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, f"the read crashed (exit {run.returncode}): {run.stderr[-500:]}"
    assert "annotations.feather" in run.stdout and "offset" in run.stdout


def test_a_huge_num_timestamps_is_refused_before_allocating(tmp_path, scenario_file):
    table = pq.read_table(scenario_file)
    table = _replace(table, "num_timestamps", [10**12] * table.num_rows)
    with pytest.raises(DataError) as err:
        av2.read_scenario(_bad_scenario(tmp_path, scenario_file, table))
    assert err.value.field == "num_timestamps" and "agent-steps" in err.value.problem


def test_two_ego_poses_at_one_timestamp_are_refused(tmp_path, log_dir):
    poses = feather.read_table(log_dir / "city_SE3_egovehicle.feather")
    poses = pa.concat_tables([poses, poses.slice(7, 1)])  # which of the two is the pose?
    with pytest.raises(DataError) as err:
        av2.read_sensor_log(_bad_log(tmp_path, log_dir, poses=poses))
    assert err.value.file.endswith("city_SE3_egovehicle.feather")
    assert (err.value.record, err.value.field) == (poses.num_rows - 1, "timestamp_ns")


def test_a_map_archive_that_is_not_utf8_is_a_data_error(tmp_path, scenario_dir):
    folder = tmp_path / SCENARIO_ID
    shutil.copytree(scenario_dir, folder)
    archive = next(folder.glob("log_map_archive_*.json"))
    archive.write_bytes(b"\xfb" + archive.read_bytes()[1:])
    with pytest.raises(DataError) as err:
        list(av2.read_source(folder))
    assert err.value.file == str(archive) and "map archive" in err.value.problem


def test_an_object_category_outside_0_to_3_is_refused(tmp_path, scenario_file):
    table = pq.read_table(scenario_file)
    categories = table.column("object_category").to_pylist()
    table = _replace(table, "object_category", [7 if c == categories[0] else c for c in categories])
    with pytest.raises(DataError) as err:
        av2.read_scenario(_bad_scenario(tmp_path, scenario_file, table))
    assert err.value.field == "object_category" and "outside 0..3" in err.value.problem


def test_a_negative_lidar_count_or_box_size_is_refused(tmp_path, log_dir):
    annotations = feather.read_table(log_dir / "annotations.feather")
    for name, value, field in (("num_interior_pts", -7, "num_interior_pts"), ("length_m", -4.5, "extents")):
        values = annotations.column(name).to_pylist()
        values[11] = value
        (tmp_path / name).mkdir()
        folder = _bad_log(tmp_path / name, log_dir, annotations=_replace(annotations, name, values))
        with pytest.raises(DataError) as err:
            av2.read_sensor_log(folder)
        assert err.value.field == field, name


def test_a_sensor_log_missing_one_of_its_tables_is_refused_not_passed_over(tmp_path, log_dir):
    # before: a folder with annotations.feather but no pose file was no source, so walked and skipped
    folder = _bad_log(tmp_path, log_dir)
    (folder / "city_SE3_egovehicle.feather").unlink()
    assert av2.is_source(folder)
    with pytest.raises(DataError) as err:
        list(iter_scenes(tmp_path))
    assert err.value.file == str(folder) and "city_SE3_egovehicle.feather" in err.value.problem
