"""Argoverse 2 (AV2) motion-forecasting scenarios and sensor-dataset logs with 3-D cuboid tracks, read
with pyarrow into :class:`Scene` objects in the city frame. The layouts and the conventions fixed
here (quaternions, sweep timing, the ego track, ``num_interior_pts``): :doc:`/data`."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pyarrow.parquet as pq

from navsds.datasets.errors import DataError
from navsds.datasets.types import MapFeature, Scene, check_grid, make_tracks

log = logging.getLogger(__name__)

#: Steps and spacing of the AV2 motion-forecasting protocol (5 s history + 6 s future at 10 Hz).
SCENARIO_STEPS = 110
SCENARIO_DT = 0.1
SENSOR_DT = 0.1
SCENARIO_CURRENT_INDEX = 49
#: ``object_category`` values: 0 track fragment, 1 unscored, 2 scored, 3 focal.
SCORED_CATEGORY = 2
FOCAL_CATEGORY = 3
#: The ego's track id in motion-forecasting scenarios.
SCENARIO_EGO_ID = "AV"

#: ``object_type`` values of motion-forecasting scenarios.
SCENARIO_TYPES = (
    "vehicle",
    "pedestrian",
    "motorcyclist",
    "cyclist",
    "bus",
    "static",
    "background",
    "construction",
    "riderless_bicycle",
    "unknown",
)
#: Sensor-dataset annotation categories, lower-cased (AV2's ``AnnotationCategories``, 30 names).
SENSOR_CATEGORIES = (
    "animal",
    "articulated_bus",
    "bicycle",
    "bicyclist",
    "bollard",
    "box_truck",
    "bus",
    "construction_barrel",
    "construction_cone",
    "dog",
    "large_vehicle",
    "message_board_trailer",
    "mobile_pedestrian_crossing_sign",
    "motorcycle",
    "motorcyclist",
    "official_signaler",
    "pedestrian",
    "railed_vehicle",
    "regular_vehicle",
    "school_bus",
    "sign",
    "stop_sign",
    "stroller",
    "traffic_light_trailer",
    "truck",
    "truck_cab",
    "vehicular_trailer",
    "wheelchair",
    "wheeled_device",
    "wheeled_rider",
)
#: The sensor-log ego track: it has no annotation, so it gets a motion-forecasting type name that
#: maps to the "vehicle" category.
EGO_ID = "ego"
EGO_TYPE = "vehicle"

SCENARIO_COLUMNS = (
    "track_id",
    "object_type",
    "object_category",
    "timestep",
    "position_x",
    "position_y",
    "heading",
    "velocity_x",
    "velocity_y",
    "scenario_id",
)
ANNOTATION_COLUMNS = (
    "timestamp_ns",
    "track_uuid",
    "category",
    "length_m",
    "width_m",
    "height_m",
    "qw",
    "qx",
    "qy",
    "qz",
    "tx_m",
    "ty_m",
    "tz_m",
    "num_interior_pts",
)
POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")
#: Columns whose nulls cannot be left to make_tracks: they index rows into the grid or are labels.
_KEY_COLUMNS = frozenset(
    {
        "track_id",
        "object_type",
        "object_category",
        "timestep",
        "scenario_id",
        "focal_track_id",
        "num_timestamps",
        "timestamp_ns",
        "track_uuid",
        "category",
        "num_interior_pts",
    }
)

ANNOTATIONS_FILE = "annotations.feather"
POSES_FILE = "city_SE3_egovehicle.feather"
#: A sweep gap above this multiple of the median spacing is reported as a dropped sweep.
_GAP_WARNING = 1.5


# ---------------------------------------------------------------------------------------------
# Registry entry points


def _is_log(path: Path) -> bool:
    # either table makes a sensor log: one without the other is a broken log, refused on reading
    return (path / ANNOTATIONS_FILE).is_file() or (path / POSES_FILE).is_file()


def _is_scenario_file(path: Path) -> bool:
    return path.name.startswith("scenario_") and path.suffix == ".parquet"


def is_source(path: Path) -> bool:
    """Whether ``path`` looks like an AV2 source: a ``scenario_*.parquet`` file, a folder holding one,
    or a sensor-log folder (holding ``annotations.feather`` or ``city_SE3_egovehicle.feather``).

    By name alone: a log missing one of its tables, or an unreadable table, is refused on reading.
    """
    path = Path(path)
    if path.is_file():
        return _is_scenario_file(path)
    if path.is_dir():
        return _is_log(path) or any(path.glob("scenario_*.parquet"))
    return False


def companion(path: Path) -> str | None:
    """Why ``path`` is an AV2 file that is read only with its source (a map archive, a log's
    table), or None."""
    path = Path(path)
    if not path.is_file():
        return None
    if path.name.startswith("log_map_archive_") and path.suffix == ".json":
        return "an AV2 map archive, read with its scenario or sensor-log folder"
    if path.name in (ANNOTATIONS_FILE, POSES_FILE):
        return "an AV2 sensor-log table, read with its log folder"
    return None


def read_source(path: Path) -> Iterator[Scene]:
    """The scene(s) of an AV2 source: one per ``scenario_*.parquet``, or the sensor log.

    Raises:
        DataError: malformed input (see :func:`read_scenario`, :func:`read_sensor_log`), or ``path``
            is not an AV2 source.
    """
    path = Path(path)
    if path.is_file() and _is_scenario_file(path):
        yield read_scenario(path)
    elif path.is_dir() and _is_log(path):
        yield read_sensor_log(path)
    elif path.is_dir() and any(path.glob("scenario_*.parquet")):
        for file in sorted(path.glob("scenario_*.parquet")):
            yield read_scenario(file)
    else:
        raise DataError(path, "not an Argoverse 2 scenario (scenario_*.parquet) or sensor-log folder")


# ---------------------------------------------------------------------------------------------
# Column access


def _read_table(path: Path, columns: Sequence[str], optional: Sequence[str] = ()) -> pa.Table:
    """The ``columns`` (and whichever ``optional`` ones exist) of a parquet / feather file.

    Raises:
        DataError: the file cannot be read, a column is missing (field = column), or a key column
            holds a null (record = row, field = column).
    """
    parquet = path.suffix == ".parquet"
    try:
        if parquet:
            # ParquetFile, not pq.read_table: the latter starts pyarrow.dataset, a fixed cost per process
            source = pq.ParquetFile(path)
            names = source.schema_arrow.names
        else:
            # Feather is memory-mapped, so reading it whole to learn its columns costs nothing.
            table = feather.read_table(path, memory_map=True)
            names = table.schema.names
        for name in columns:
            if name not in names:
                raise DataError(path, f"missing column {name!r} (has {sorted(names)})", field=name)
        wanted = [*columns, *(c for c in optional if c in names)]
        table = source.read(columns=wanted) if parquet else table.select(wanted)
        # Arrow IPC (feather) is read as its bytes lie: a corrupt offset in an unchecked file makes
        # the first access to its strings read outside the buffer (a crash, not an error). The full
        # validation checks every offset and index first.
        table.validate(full=True)
    except (OSError, pa.ArrowException) as exc:
        raise DataError(path, f"cannot read table: {exc}") from exc
    for name in wanted:
        column = table.column(name)
        if name in _KEY_COLUMNS and column.null_count:
            row = int(np.flatnonzero(~_validity(column.combine_chunks()))[0])
            raise DataError(path, f"null value ({column.null_count} in all)", record=row, field=name)
    return table


def _validity(arr: pa.Array) -> np.ndarray:
    """[N] bool, False at the nulls of ``arr``."""
    return ~arr.is_null().to_numpy(zero_copy_only=False)


def _numbers(path: Path, table: pa.Table, name: str, dtype: type = np.float64) -> np.ndarray:
    """Column ``name`` [N] as ``dtype``; float nulls become NaN so make_tracks reports them.

    Raises:
        DataError: the column is not numeric, or holds fractions where integers are due.
    """
    arr = table.column(name).combine_chunks()
    if not (pa.types.is_integer(arr.type) or pa.types.is_floating(arr.type)):
        raise DataError(path, f"expected a numeric column, got {arr.type}", field=name)
    valid = _validity(arr)
    values = arr.fill_null(0).to_numpy(zero_copy_only=False)
    out = values.astype(dtype)
    if np.issubdtype(np.dtype(dtype), np.integer) and values.dtype.kind == "f":
        bad = np.flatnonzero(valid & (out != values))
        if bad.size:
            raise DataError(path, f"expected integers, got {values[bad[0]]}", record=int(bad[0]), field=name)
    elif not valid.all():
        out[~valid] = np.nan
    return out


def _strings(table: pa.Table, name: str) -> np.ndarray:
    """Column ``name`` [N] as a numpy unicode array (fixed width, so np.unique sorts it fast).

    The column is known to be null-free (a key column).
    """
    arr = table.column(name).combine_chunks()
    if not pa.types.is_dictionary(arr.type):
        arr = arr.dictionary_encode()
    labels = np.array([str(v) for v in arr.dictionary.to_pylist()], dtype=str)
    return labels[arr.indices.to_numpy(zero_copy_only=False)]


def _per_track(
    path: Path, values: np.ndarray, track: np.ndarray, first: np.ndarray, name: str, ids: np.ndarray
) -> np.ndarray:
    """The value of a per-track column at each track's first row; refuses tracks that change it."""
    per = values[first]
    bad = np.flatnonzero(values != per[track])
    if bad.size:
        row = int(bad[0])
        raise DataError(
            path,
            f"track {str(ids[track[row]])!r} changes {name} from {per[track[row]].item()!r} to {values[row].item()!r}",
            record=row,
            field=name,
        )
    return per


def _check_unique_cells(
    path: Path, track: np.ndarray, step: np.ndarray, labels: np.ndarray, ids: np.ndarray, step_field: str
) -> None:
    """Refuse two rows for one (track, step) cell: the grid would silently keep only one.

    ``track``, ``step``: [N] grid indices of the rows; ``labels``: [T] the step values as the file
    spells them (timestep or timestamp_ns), for the message.
    """
    cell = track.astype(np.int64) * labels.size + step
    order = np.argsort(cell, kind="stable")
    dup = np.flatnonzero(np.diff(cell[order]) == 0)
    if dup.size:
        first, second = int(order[dup[0]]), int(order[dup[0] + 1])
        raise DataError(
            path,
            f"duplicate row for track {str(ids[track[second]])!r} at {step_field} "
            f"{int(labels[step[second]])} "
            f"(rows {first} and {second}; {dup.size} duplicates in all)",
            record=second,
            field=step_field,
        )


# ---------------------------------------------------------------------------------------------
# Motion forecasting


def read_scenario(path: Path) -> Scene:
    """Read one motion-forecasting scenario (a ``scenario_*.parquet`` file or its folder).

    Tracks lie on the timestep grid (``num_timestamps`` steps where the column exists, else 110;
    dt 0.1 s); a cell is valid where a row exists. Track order is sorted ``track_id``.
    ``ego_index`` is the ``AV`` track (typed "vehicle" in the data); ``predict`` is
    ``object_category >= 2`` (scored and focal). Extras: ``object_category`` [A] int64 and
    ``focal`` [A] bool. Map: the ``log_map_archive_*.json`` beside the file (see :func:`read_map`).

    Raises:
        DataError: a missing column (field = column), a null key value (record = row), a
            duplicate (track, timestep) row or a timestep off the grid (field "timestep"),
            several scenario ids, a non-finite geometry value or an unknown type (via make_tracks,
            record = scenario id).
    """
    path = Path(path)
    if path.is_dir():
        files = sorted(path.glob("scenario_*.parquet"))
        if len(files) != 1:
            raise DataError(path, f"expected one scenario_*.parquet, found {len(files)}")
        path = files[0]
    table = _read_table(path, SCENARIO_COLUMNS, optional=("num_timestamps", "focal_track_id"))
    if table.num_rows == 0:
        raise DataError(path, "scenario has no rows", field="track_id")

    scenario_ids = np.unique(_strings(table, "scenario_id"))
    if scenario_ids.size != 1:
        raise DataError(path, f"rows of several scenarios: {[str(x) for x in scenario_ids[:5]]}", field="scenario_id")
    scene_id = str(scenario_ids[0])

    steps = SCENARIO_STEPS
    if "num_timestamps" in table.column_names:
        counts = np.unique(_numbers(path, table, "num_timestamps", np.int64))
        if counts.size != 1:
            raise DataError(path, f"inconsistent num_timestamps {counts.tolist()}", field="num_timestamps")
        steps = int(counts[0])
    step = _numbers(path, table, "timestep", np.int64)
    check_grid(path, scene_id, np.unique(_strings(table, "track_id")).size, steps, "num_timestamps")
    off = np.flatnonzero((step < 0) | (step >= steps))
    if off.size:
        raise DataError(path, f"timestep {step[off[0]]} outside 0..{steps - 1}", record=int(off[0]), field="timestep")

    ids, first, track = np.unique(_strings(table, "track_id"), return_index=True, return_inverse=True)
    _check_unique_cells(path, track, step, np.arange(steps), ids, "timestep")
    types = _per_track(path, _strings(table, "object_type"), track, first, "object_type", ids)
    category = _per_track(
        path, _numbers(path, table, "object_category", np.int64), track, first, "object_category", ids
    )
    off = np.flatnonzero((category < 0) | (category > FOCAL_CATEGORY))
    if off.size:
        raise DataError(
            path,
            f"track {str(ids[off[0]])!r} has object_category {category[off[0]]}, outside 0..{FOCAL_CATEGORY}",
            record=int(first[off[0]]),
            field="object_category",
        )

    a = ids.size
    valid = np.zeros((a, steps), dtype=bool)
    valid[track, step] = True
    positions = np.zeros((a, steps, 2))
    positions[track, step, 0] = _numbers(path, table, "position_x")
    positions[track, step, 1] = _numbers(path, table, "position_y")
    velocities = np.zeros((a, steps, 2))
    velocities[track, step, 0] = _numbers(path, table, "velocity_x")
    velocities[track, step, 1] = _numbers(path, table, "velocity_y")
    headings = np.zeros((a, steps))
    headings[track, step] = _numbers(path, table, "heading")

    ego_hits = np.flatnonzero(ids == SCENARIO_EGO_ID)
    ego_index = int(ego_hits[0]) if ego_hits.size else None
    if ego_index is None:
        log.warning("%s: no %r track; ego_index is None", path, SCENARIO_EGO_ID)
    if "focal_track_id" in table.column_names:
        focal_ids = np.unique(_strings(table, "focal_track_id"))
        focal = np.isin(ids, focal_ids)
    else:
        focal = category == FOCAL_CATEGORY

    tracks = make_tracks(
        source=path,
        record=scene_id,
        positions=positions,
        valid=valid,
        types=types,
        ids=ids,
        dt=SCENARIO_DT,
        velocities=velocities,
        headings=headings,
        ego_index=ego_index,
        predict=category >= SCORED_CATEGORY,
        known_types=SCENARIO_TYPES,
    )
    return Scene(
        id=scene_id,
        tracks=tracks,
        map_features=_map_beside(path.parent, "log_map_archive_*.json"),
        source=str(path),
        current_index=min(SCENARIO_CURRENT_INDEX, steps - 1),
        extras={"object_category": category.astype(np.int64), "focal": focal},
    )


# ---------------------------------------------------------------------------------------------
# Sensor logs


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices [..., 3, 3] of scalar-first unit quaternions ``q`` [..., 4] (qw, qx, qy, qz).

    Quaternions are normalised first (AV2 stores them to float precision); a zero quaternion gives
    NaN, which make_tracks then reports as a non-finite heading.
    """
    q = np.asarray(q, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def compose_poses(
    parent_rotation: np.ndarray,
    parent_translation: np.ndarray,
    rotation: np.ndarray,
    translation: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """``parent_SE3_object = parent_SE3_child ∘ child_SE3_object`` for batches of poses.

    Args:
        parent_rotation: [N, 3, 3], child frame -> parent frame (e.g. ego -> city).
        parent_translation: [N, 3] metres, the child origin in the parent frame.
        rotation: [N, 3, 3], object frame -> child frame.
        translation: [N, 3] metres, the object centre in the child frame.

    Returns:
        ([N, 3, 3] rotation, [N, 3] translation) of the object in the parent frame.
    """
    out_rotation = parent_rotation @ rotation
    out_translation = np.einsum("nij,nj->ni", parent_rotation, translation) + parent_translation
    return out_rotation, out_translation


def yaw_of(rotation: np.ndarray) -> np.ndarray:
    """Heading [...] radians (counter-clockwise from +x) of the x axis of ``rotation`` [..., 3, 3]."""
    return np.arctan2(rotation[..., 1, 0], rotation[..., 0, 0])


def read_sensor_log(folder: Path) -> Scene:
    """Read one AV2 sensor-dataset log folder as a city-frame scene.

    Steps are the sorted unique ``timestamp_ns`` of ``annotations.feather``; every box is composed
    with the ego pose at exactly its timestamp. Tracks: every ``track_uuid`` (sorted), then the
    ego (id ``"ego"``, type ``"vehicle"``, valid at every step, no extent) at ``ego_index``.
    Extents per step (length_m, width_m, height_m); headings the yaw of the city-frame box
    rotation; velocities differentiated by make_tracks. Extras: ``num_interior_pts`` [A, T]
    int64 (-1 where there is no box and for the ego). Map: ``map/log_map_archive_*.json``.

    Raises:
        DataError: a missing column (field = column); a null key value (record = row); an
            annotation timestamp without an exact ego pose (file = the pose file, record = the
            timestamp, field "timestamp_ns"); a duplicate (track, timestamp) row (record = row,
            field "timestamp_ns"); a non-finite value or an unknown category (via make_tracks,
            record = log id).
    """
    folder = Path(folder)
    ann_path = folder / ANNOTATIONS_FILE
    pose_path = folder / POSES_FILE
    for table in (ann_path, pose_path):
        if not table.is_file():
            raise DataError(folder, f"sensor log without {table.name} (it needs {ANNOTATIONS_FILE} and {POSES_FILE})")
    ann = _read_table(ann_path, ANNOTATION_COLUMNS)
    poses = _read_table(pose_path, POSE_COLUMNS)
    if ann.num_rows == 0:
        raise DataError(ann_path, "log has no annotations", field="timestamp_ns")
    scene_id = folder.name

    stamps, step = np.unique(_numbers(ann_path, ann, "timestamp_ns", np.int64), return_inverse=True)
    ids, first, track = np.unique(_strings(ann, "track_uuid"), return_index=True, return_inverse=True)
    check_grid(ann_path, scene_id, ids.size + 1, stamps.size, "timestamp_ns")
    _check_unique_cells(ann_path, track, step, stamps, ids, "timestamp_ns")
    categories = np.char.lower(_per_track(ann_path, _strings(ann, "category"), track, first, "category", ids))

    # Exact timestamp match only: interpolating a pose would hide a log whose files disagree.
    pose_stamps = _numbers(pose_path, poses, "timestamp_ns", np.int64)
    order = np.argsort(pose_stamps, kind="stable")
    twice = np.flatnonzero(np.diff(pose_stamps[order]) == 0)
    if twice.size:
        row = int(order[twice[0] + 1])
        raise DataError(
            pose_path,
            f"two ego poses at timestamp {int(pose_stamps[row])} (rows {int(order[twice[0]])} and {row})",
            record=row,
            field="timestamp_ns",
        )
    at = np.minimum(np.searchsorted(pose_stamps, stamps, sorter=order), pose_stamps.size - 1)
    pose_row = order[np.maximum(at, 0)] if pose_stamps.size else np.zeros(stamps.size, dtype=np.int64)
    found = pose_stamps[pose_row] == stamps if pose_stamps.size else np.zeros(stamps.size, dtype=bool)
    if not found.all():
        missing = np.flatnonzero(~found)
        stamp = int(stamps[missing[0]])
        raise DataError(
            pose_path,
            f"no ego pose at annotation timestamp {stamp} ({missing.size} of {stamps.size} sweeps lack one)",
            record=stamp,
            field="timestamp_ns",
        )
    ego_rotation = quaternion_to_matrix(
        np.stack([_numbers(pose_path, poses, c)[pose_row] for c in ("qw", "qx", "qy", "qz")], axis=-1)
    )
    ego_translation = np.stack([_numbers(pose_path, poses, c)[pose_row] for c in ("tx_m", "ty_m", "tz_m")], axis=-1)

    box_rotation = quaternion_to_matrix(
        np.stack([_numbers(ann_path, ann, c) for c in ("qw", "qx", "qy", "qz")], axis=-1)
    )
    box_translation = np.stack([_numbers(ann_path, ann, c) for c in ("tx_m", "ty_m", "tz_m")], axis=-1)
    city_rotation, city_translation = compose_poses(
        ego_rotation[step], ego_translation[step], box_rotation, box_translation
    )

    diffs = np.diff(stamps) * 1e-9
    spacing = float(np.median(diffs)) if diffs.size else SENSOR_DT
    if not abs(spacing - SENSOR_DT) <= 0.05 * SENSOR_DT:
        raise DataError(ann_path, f"median sweep spacing {spacing:.4f} s is not the 10 Hz lidar rate",
                        field="timestamp_ns")
    if diffs.size and diffs.max() > _GAP_WARNING * spacing:
        log.warning("%s: sweep gap of %.3f s (median spacing %.3f s)", ann_path, diffs.max(), spacing)

    a, t = ids.size + 1, stamps.size
    ego = a - 1
    valid = np.zeros((a, t), dtype=bool)
    valid[track, step] = True
    valid[ego] = True
    positions = np.zeros((a, t, 2))
    positions[track, step] = city_translation[:, :2]
    positions[ego] = ego_translation[:, :2]
    headings = np.zeros((a, t))
    headings[track, step] = yaw_of(city_rotation)
    headings[ego] = yaw_of(ego_rotation)
    extents = np.zeros((a, t, 3))
    extents[track, step] = np.stack([_numbers(ann_path, ann, c) for c in ("length_m", "width_m", "height_m")], axis=-1)
    interior = np.full((a, t), -1, dtype=np.int64)
    counts = _numbers(ann_path, ann, "num_interior_pts", np.int64)
    negative = np.flatnonzero(counts < 0)
    if negative.size:
        row = int(negative[0])
        raise DataError(ann_path, f"a count of {counts[row]} lidar points", record=row, field="num_interior_pts")
    interior[track, step] = counts

    tracks = make_tracks(
        source=ann_path,
        record=scene_id,
        positions=positions,
        valid=valid,
        types=[*categories, EGO_TYPE],
        ids=[*ids, EGO_ID],
        dt=SENSOR_DT,
        headings=headings,
        extents=extents,
        ego_index=ego,
        known_types=(*SENSOR_CATEGORIES, EGO_TYPE),
    )
    return Scene(
        id=scene_id,
        tracks=tracks,
        map_features=_map_beside(folder, "map/log_map_archive_*.json"),
        source=str(folder),
        current_index=None,
        timestamps=(stamps - stamps[0]) * 1e-9,
        extras={"num_interior_pts": interior},
    )


# ---------------------------------------------------------------------------------------------
# Vector map


def _map_beside(folder: Path, pattern: str) -> tuple[MapFeature, ...]:
    """The features of the one map archive matching glob ``pattern`` under ``folder``; none (with a
    warning) where there is no archive, since a scene without a map is still a scene."""
    files = sorted(folder.glob(pattern))
    if not files:
        log.warning("%s: no map archive %s; scene has no map features", folder, pattern)
        return ()
    if len(files) > 1:
        raise DataError(folder, f"several map archives: {[f.name for f in files]}", field="map")
    return read_map(files[0])


def _points(path: Path, feature_id: str, name: str, raw: Any) -> np.ndarray:
    """[n, 2] metres of an AV2 JSON point list ``[{"x", "y", "z"}, ...]`` (z dropped)."""
    try:
        points = np.array([[p["x"], p["y"]] for p in raw], dtype=np.float64).reshape(-1, 2)
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(path, f"malformed point list: {exc!r}", record=feature_id, field=name) from exc
    if points.shape[0] < 2 or not np.isfinite(points).all():
        raise DataError(path, f"needs >= 2 finite points, got {points.shape[0]}", record=feature_id, field=name)
    return points


def resample_polyline(points: np.ndarray, n: int) -> np.ndarray:
    """``n`` points [n, 2] evenly spaced by arc length along polyline ``points`` [m, 2] (m >= 2)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] == 0:
        return np.repeat(points[:1], n, axis=0)
    target = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(target, s, points[:, 0]), np.interp(target, s, points[:, 1])], axis=-1)


def lane_centerline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Lane centre [n, 2]: the mean of both boundaries resampled to a common arc-length grid.

    AV2 boundaries seldom have the same number of points (and equal counts need not correspond),
    so pointwise means of the raw vertices would be wrong; n is the larger vertex count.
    """
    n = max(left.shape[0], right.shape[0])
    return 0.5 * (resample_polyline(left, n) + resample_polyline(right, n))


def read_map(path: Path) -> tuple[MapFeature, ...]:
    """Map features of an AV2 ``log_map_archive_*.json``, in the city frame, z dropped.

    - ``lane_segments`` -> "lane": the archive's ``centerline`` where present (motion-forecasting
      archives), else :func:`lane_centerline` of ``left_lane_boundary`` / ``right_lane_boundary``.
    - ``pedestrian_crossings`` -> "crosswalk": closed polygon edge1[0], edge1[1], edge2[1],
      edge2[0], edge1[0] (both edges point the same way, so edge2 is walked backwards).
    - ``drivable_areas`` -> "drivable_area": ``area_boundary``.

    Raises:
        DataError: unreadable JSON, or a feature without its point lists (record = feature id).
    """
    path = Path(path)
    try:
        with open(path, encoding="utf-8") as fh:
            archive = json.load(fh)
    except (OSError, ValueError, RecursionError) as exc:  # ValueError: bad JSON, or bytes that are not UTF-8
        raise DataError(path, f"cannot read map archive: {exc}") from exc
    if not isinstance(archive, dict):
        raise DataError(path, "map archive is not a JSON object")

    def items(key: str) -> list[tuple[str, dict[str, Any]]]:
        group = archive.get(key, {})
        if not isinstance(group, dict):
            raise DataError(path, f"expected an object of features, got {type(group).__name__}", field=key)
        return sorted(group.items(), key=lambda kv: kv[0])

    def need(fid: str, feature: dict[str, Any], name: str) -> Any:
        if not isinstance(feature, dict) or name not in feature:
            raise DataError(path, "feature lacks this key", record=fid, field=name)
        return feature[name]

    features: list[MapFeature] = []
    for fid, lane in items("lane_segments"):
        if isinstance(lane, dict) and lane.get("centerline"):
            centre = _points(path, fid, "centerline", lane["centerline"])
        else:
            left = _points(path, fid, "left_lane_boundary", need(fid, lane, "left_lane_boundary"))
            right = _points(path, fid, "right_lane_boundary", need(fid, lane, "right_lane_boundary"))
            centre = lane_centerline(left, right)
        features.append(MapFeature("lane", fid, centre))
    for fid, crossing in items("pedestrian_crossings"):
        e1 = _points(path, fid, "edge1", need(fid, crossing, "edge1"))
        e2 = _points(path, fid, "edge2", need(fid, crossing, "edge2"))
        features.append(MapFeature("crosswalk", fid, np.concatenate([e1, e2[::-1], e1[:1]])))
    for fid, area in items("drivable_areas"):
        features.append(
            MapFeature("drivable_area", fid, _points(path, fid, "area_boundary", need(fid, area, "area_boundary")))
        )
    return tuple(features)
