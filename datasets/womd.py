"""Waymo Open Motion Dataset (WOMD) TFRecord files, Scenario protos and tf.Example records alike
(decided per record), read into :class:`Scene` objects without TensorFlow. The formats, the extras
kept and what is not converted: :doc:`/data`."""

from __future__ import annotations

import logging
import operator
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf.message import DecodeError

from navsds.datasets import womd_schema as schema
from navsds.datasets.errors import DataError
from navsds.datasets.tfrecord import iter_records
from navsds.datasets.types import MapFeature, Scene, make_tracks

logger = logging.getLogger(__name__)

#: The WOMD time step: every record is on a 10 Hz grid.
DT = 0.1

#: The type names a WOMD track can have (Track.object_type 0..4).
KNOWN_TYPES = tuple(schema.OBJECT_TYPES.values())

#: tf.Example roadgraph sample type code -> map feature kind; codes not listed are "other".
ROADGRAPH_KINDS: dict[int, str] = {
    **dict.fromkeys(range(1, 4), "lane"),
    **dict.fromkeys(range(6, 14), "road_line"),
    15: "road_edge",
    16: "road_edge",
    17: "stop_sign",
    18: "crosswalk",
    19: "speed_bump",
}

# ObjectState fields in the column order of the [A, T, 10] array the Scenario converter builds.
_STATE_NAMES = ("center_x", "center_y", "center_z", "length", "width", "height", "heading",
                "velocity_x", "velocity_y", "valid")
_STATE_FIELDS = operator.attrgetter(*_STATE_NAMES)

_EXAMPLE_MARKER = "state/current/x"
_EXAMPLE_STATE = ("x", "y", "z", "length", "width", "height", "bbox_yaw", "velocity_x", "velocity_y")
_EXAMPLE_PARTS = ("past", "current", "future")


def is_source(path: Path) -> bool:
    """Whether ``path`` is a WOMD TFRecord file: a regular file named ``*.tfrecord`` or ``*.tfrecord-*``."""
    path = Path(path)
    return (path.name.endswith(".tfrecord") or ".tfrecord-" in path.name) and path.is_file()


def read_source(path: Path) -> Iterator[Scene]:
    """The scenes of the WOMD TFRecord file ``path``, one per record, read lazily.

    Raises:
        DataError: naming the file, the 0-based record and the field, for a corrupt frame (see
            :func:`navsds.datasets.tfrecord.iter_records`), a payload that is neither a Scenario nor a
            WOMD tf.Example, or content that breaks the data contract.
    """
    path = Path(path)
    count = 0
    for index, payload in iter_records(path):
        yield parse_record(payload, source=path, record=index)
        count += 1
    if count == 0:
        # a TFRecord of no records is well formed, but a data file that holds no scene is no data
        raise DataError(path, "no records: an empty TFRecord file", record=0, field="length")


def parse_record(payload: bytes, *, source: str | Path, record: int | str | None = None) -> Scene:
    """One record's payload (a serialized Scenario or tf.Example) as a :class:`Scene`."""
    message = _decode(payload, source, record)
    if isinstance(message, schema.Example):
        return example_to_scene(message, source=source, record=record)
    return scenario_to_scene(message, source=source, record=record)


def _decode(payload: bytes, source: str | Path, record: int | str | None) -> Any:
    # A Scenario starts with field 1 as fixed64 timestamps, which an Example parser skips as an
    # unknown field: it parses "successfully" with no features. So an Example counts only if it has
    # WOMD state features; everything else must parse as a Scenario with tracks.
    example = schema.Example()
    try:
        example.ParseFromString(payload)
    except DecodeError:
        pass
    else:
        if _EXAMPLE_MARKER in example.features.feature:
            return example
        if len(example.features.feature):
            raise DataError(
                source,
                f"tf.Example without WOMD state features (no {_EXAMPLE_MARKER!r}; keys: "
                f"{sorted(example.features.feature)[:5]}...)",
                record=record,
                field=_EXAMPLE_MARKER,
            )
    scenario = schema.Scenario()
    try:
        scenario.ParseFromString(payload)
    except DecodeError as err:
        raise DataError(
            source,
            f"payload of {len(payload)} bytes is neither a Scenario nor a tf.Example ({err})",
            record=record,
            field="data",
        ) from None
    if not scenario.tracks and not scenario.scenario_id:
        raise DataError(
            source,
            f"payload of {len(payload)} bytes decodes to neither a Scenario (no tracks, no id) "
            "nor a WOMD tf.Example",
            record=record,
            field="data",
        )
    return scenario


# ---------------------------------------------------------------------------------------------
# Scenario protos


def scenario_to_scene(scenario: Any, *, source: str | Path, record: int | str | None = None) -> Scene:
    """A parsed :class:`~navsds.datasets.womd_schema.Scenario` as a :class:`Scene` (A tracks, T steps)."""

    def fail(problem: str, field: str) -> DataError:
        return DataError(source, problem, record=record, field=field)

    tracks = scenario.tracks
    a = len(tracks)
    if a == 0:
        raise fail("scenario has no tracks", "tracks")
    timestamps = np.asarray(scenario.timestamps_seconds, dtype=np.float64)
    with np.errstate(invalid="ignore"):  # inf - inf in a corrupt record: refused just below
        steps = np.diff(timestamps)
    if timestamps.size and not (np.isfinite(timestamps).all() and (steps > 0).all()):
        k = int(np.flatnonzero(~np.isfinite(timestamps) | np.r_[False, ~(steps > 0)])[0])
        raise fail(f"timestamps must be finite and increase, got {timestamps[k]} at step {k}", "timestamps_seconds")
    counts = np.fromiter((len(tr.states) for tr in tracks), dtype=np.int64, count=a)
    t = len(timestamps) if len(timestamps) else int(counts.max())
    bad = np.flatnonzero(counts != t)
    if bad.size:
        raise fail(f"track {bad[0]} has {counts[bad[0]]} states, expected {t} (one per timestamp)", "states")

    # protobuf gives no columnar access to repeated messages: one flat pass over all states, every
    # field of a state fetched by one attrgetter call, is the cheapest way out of Python objects.
    rows = np.fromiter(
        (_STATE_FIELDS(s) for tr in tracks for s in tr.states),
        dtype=np.dtype((np.float64, len(_STATE_NAMES))),
        count=a * t,
    ).reshape(a, t, len(_STATE_NAMES))
    valid = rows[..., 9] != 0

    codes = np.fromiter((tr.object_type for tr in tracks), dtype=np.int64, count=a)
    unknown = np.flatnonzero(~np.isin(codes, list(schema.OBJECT_TYPES)))
    if unknown.size:
        i = int(unknown[0])
        raise fail(
            f"track {i} (id {tracks[i].id}) has object_type {codes[i]}, outside "
            f"{min(schema.OBJECT_TYPES)}..{max(schema.OBJECT_TYPES)}",
            "object_type",
        )
    types = [schema.OBJECT_TYPES[int(c)] for c in codes]
    ids = np.fromiter((tr.id for tr in tracks), dtype=np.int64, count=a)

    predict = np.zeros(a, dtype=bool)
    difficulty = np.full(a, -1, dtype=np.int64)
    for req in scenario.tracks_to_predict:
        if not 0 <= req.track_index < a:
            raise fail(f"track_index {req.track_index} outside 0..{a - 1}", "tracks_to_predict")
        predict[req.track_index] = True
        difficulty[req.track_index] = req.difficulty
    of_interest = np.isin(ids, np.asarray(scenario.objects_of_interest, dtype=np.int64))

    agents = make_tracks(
        source=source,
        record=record,
        positions=rows[..., 0:2],
        valid=valid,
        types=types,
        ids=ids,
        dt=_dt_from_seconds(timestamps, source, record),
        velocities=rows[..., 7:9],
        headings=rows[..., 6],
        extents=rows[..., 3:6],
        ego_index=scenario.sdc_track_index if scenario.HasField("sdc_track_index") else None,
        predict=predict,
        known_types=KNOWN_TYPES,
    )
    z = rows[..., 2]
    if not np.isfinite(z[valid]).all():
        raise fail("non-finite center_z at a valid step", "center_z")
    current = scenario.current_time_index if scenario.HasField("current_time_index") else None
    if current is not None and not 0 <= current < t:
        raise fail(f"current_time_index {current} outside 0..{t - 1}", "current_time_index")
    return Scene(
        id=scenario.scenario_id,
        tracks=agents,
        map_features=_scenario_map(scenario.map_features, source, record),
        source=str(source),
        current_index=current,
        timestamps=timestamps - timestamps[0] if timestamps.size == t else None,
        extras={
            "z": np.where(valid, z, 0.0),
            "difficulty": difficulty,
            "objects_of_interest": of_interest,
        },
    )


def _dt_from_seconds(timestamps: np.ndarray, source: str | Path, record: int | str | None) -> float:
    """The step of the WOMD 10 Hz grid, after checking ``timestamps`` [T] seconds agree with it.

    WOMD's recorded timestamps jitter by a few tenths of a millisecond around 0.1 s (the median
    step is 0.09964 to 0.10025 s in the sample files); the steps *are* the dataset's 10 Hz grid, and
    one nominal dt lets scenes from different files batch together.
    """
    if timestamps.size < 2:
        logger.warning("%s: record %s: fewer than 2 timestamps, assuming dt = %s s", source, record, DT)
        return DT
    step = float(np.median(np.diff(timestamps)))
    if not (np.isfinite(step) and abs(step - DT) <= 0.05 * DT):
        raise DataError(source, f"median time step {step} s is not the 10 Hz grid of WOMD",
                        record=record, field="timestamps_seconds")
    return DT


def _scenario_map(features: Any, source: str | Path, record: int | str | None) -> tuple[MapFeature, ...]:
    """The Scenario's map features as polylines [n, 2]; features with no data set are skipped."""
    out = []
    skipped = 0
    for feature in features:
        kind = feature.WhichOneof("feature_data")
        if kind is None:
            skipped += 1
            continue
        data = getattr(feature, kind)
        attr = schema.MAP_FEATURE_POINTS[kind]
        if attr == "position":
            pts = [(data.position.x, data.position.y)] if data.HasField("position") else []
        else:
            pts = [(p.x, p.y) for p in getattr(data, attr)]
        points = np.array(pts, dtype=np.float64).reshape(-1, 2)
        if not np.isfinite(points).all():
            raise DataError(
                source, f"non-finite point in {kind} {feature.id}", record=record, field=f"map_features.{attr}"
            )
        out.append(MapFeature(kind=kind, id=str(feature.id), points=points))
    if skipped:
        logger.debug("%s: record %s: skipped %d map features of a kind not in the schema", source, record, skipped)
    return tuple(out)


# ---------------------------------------------------------------------------------------------
# tf.Example records


class _Features:
    """Typed, shape-checked access to the features of one tf.Example."""

    def __init__(self, example: Any, source: str | Path, record: int | str | None) -> None:
        self.map = example.features.feature
        self.source = source
        self.record = record

    def fail(self, problem: str, key: str) -> DataError:
        return DataError(self.source, problem, record=self.record, field=key)

    def has(self, key: str) -> bool:
        return key in self.map

    def get(self, key: str, kind: str, dtype: type, size: int | None = None) -> np.ndarray:
        """Feature ``key`` of list ``kind`` ("float_list", "int64_list") as a flat array, of ``size``."""
        if key not in self.map:
            raise self.fail("feature missing", key)
        feature = self.map[key]
        got = feature.WhichOneof("kind")
        if got != kind:
            raise self.fail(f"expected a {kind}, got {got}", key)
        values = np.asarray(getattr(feature, kind).value, dtype=dtype)
        if size is not None and values.size != size:
            raise self.fail(f"expected {size} values, got {values.size}", key)
        return values


def example_to_scene(example: Any, *, source: str | Path, record: int | str | None = None) -> Scene:
    """A parsed WOMD :class:`~navsds.datasets.womd_schema.Example` as a :class:`Scene` (the non-padding slots)."""
    f = _Features(example, source, record)
    ids = f.get("state/id", "float_list", np.float64)
    slots = ids.size
    if slots == 0:
        raise f.fail("no agent slots", "state/id")

    # Steps per part from the sizes of the x features: [slots * steps] each.
    steps = {}
    for part in _EXAMPLE_PARTS:
        n = f.get(f"state/{part}/x", "float_list", np.float64).size
        if n % slots:
            raise f.fail(f"{n} values is not a multiple of {slots} slots", f"state/{part}/x")
        steps[part] = n // slots

    def stacked(name: str, kind: str = "float_list", dtype: type = np.float64) -> np.ndarray:
        """[slots, T] feature ``name`` over past, current and future."""
        return np.concatenate(
            [
                f.get(f"state/{part}/{name}", kind, dtype, slots * steps[part]).reshape(slots, steps[part])
                for part in _EXAMPLE_PARTS
            ],
            axis=1,
        )

    valid_all = stacked("valid", "int64_list", np.int64) != 0
    keep = valid_all.any(axis=1)
    dropped = int(slots - keep.sum())
    if dropped:
        logger.debug("%s: record %s: dropped %d all-invalid padding slots of %d", source, record, dropped, slots)
    valid = valid_all[keep]
    state = {name: stacked(name)[keep] for name in _EXAMPLE_STATE}

    raw_types = f.get("state/type", "float_list", np.float64, slots)[keep]
    codes = np.rint(raw_types)
    bad = np.flatnonzero((codes != raw_types) | ~np.isin(codes, list(schema.OBJECT_TYPES)))
    if bad.size:
        slot = int(np.flatnonzero(keep)[bad[0]])
        raise f.fail(f"slot {slot} has type {raw_types[bad[0]]}, not an object type code 0..4", "state/type")
    types = [schema.OBJECT_TYPES[int(c)] for c in codes]

    def slot_flags(key: str) -> np.ndarray | None:
        return f.get(key, "int64_list", np.int64, slots)[keep] != 0 if f.has(key) else None

    ego_index = None
    is_sdc = slot_flags("state/is_sdc")
    if is_sdc is not None:
        hits = np.flatnonzero(is_sdc)
        if hits.size > 1:
            raise f.fail(f"{hits.size} slots flagged as the SDC", "state/is_sdc")
        ego_index = int(hits[0]) if hits.size else None
    predict = slot_flags("state/tracks_to_predict")
    of_interest = slot_flags("state/objects_of_interest")
    difficulty = np.full(int(keep.sum()), -1, dtype=np.int64)
    if f.has("state/difficulty_level") and predict is not None:
        level = f.get("state/difficulty_level", "int64_list", np.int64, slots)[keep]
        difficulty = np.where(predict, level, -1)

    if all(f.has(f"state/{part}/timestamp_micros") for part in _EXAMPLE_PARTS):
        micros = stacked("timestamp_micros", "int64_list", np.int64)[keep]
        pairs = valid[:, 1:] & valid[:, :-1]
        if pairs.any():
            step = float(np.median(np.diff(micros, axis=1)[pairs])) * 1e-6
            if not abs(step - DT) <= 0.05 * DT:
                raise f.fail(f"median time step {step} s is not the 10 Hz grid of WOMD", "state/past/timestamp_micros")

    agents = make_tracks(
        source=source,
        record=record,
        positions=np.stack([state["x"], state["y"]], axis=-1),
        valid=valid,
        types=types,
        ids=ids[keep].astype(np.int64),
        dt=DT,
        velocities=np.stack([state["velocity_x"], state["velocity_y"]], axis=-1),
        headings=state["bbox_yaw"],
        extents=np.stack([state["length"], state["width"], state["height"]], axis=-1),
        ego_index=ego_index,
        predict=predict,
        known_types=KNOWN_TYPES,
    )
    if not np.isfinite(state["z"][valid]).all():
        raise f.fail("non-finite z at a valid step", "state/current/z")
    extras = {"z": np.where(valid, state["z"], 0.0), "difficulty": difficulty}
    if of_interest is not None:
        extras["objects_of_interest"] = of_interest

    if not f.has("scenario/id"):
        raise f.fail("feature missing", "scenario/id")
    scene_id = f.map["scenario/id"].bytes_list.value
    if len(scene_id) != 1:
        raise f.fail(f"expected one bytes value, got {len(scene_id)}", "scenario/id")
    try:
        scene_id = scene_id[0].decode("utf-8")
    except UnicodeDecodeError as err:
        raise f.fail(f"not UTF-8 ({err})", "scenario/id") from None
    return Scene(
        id=scene_id,
        tracks=agents,
        map_features=_roadgraph_map(f),
        source=str(source),
        current_index=steps["past"],
        extras=extras,
    )


def _roadgraph_map(f: _Features) -> tuple[MapFeature, ...]:
    """The valid roadgraph samples grouped by id into polylines [n, 2], in order of first appearance."""
    if not f.has("roadgraph_samples/xyz"):
        return ()
    ids = f.get("roadgraph_samples/id", "int64_list", np.int64)
    n = ids.size
    xyz = f.get("roadgraph_samples/xyz", "float_list", np.float64, 3 * n).reshape(n, 3)
    codes = f.get("roadgraph_samples/type", "int64_list", np.int64, n)
    valid = f.get("roadgraph_samples/valid", "int64_list", np.int64, n) != 0
    xy, ids, codes = xyz[valid, :2], ids[valid], codes[valid]
    if not np.isfinite(xy).all():
        raise f.fail("non-finite point at a valid sample", "roadgraph_samples/xyz")
    if ids.size == 0:
        return ()
    # A stable sort keeps each feature's samples in their recorded (polyline) order.
    order = np.argsort(ids, kind="stable")
    starts = np.flatnonzero(np.r_[True, ids[order][1:] != ids[order][:-1]])
    ends = np.r_[starts[1:], order.size]
    groups = sorted(zip(order[starts], starts, ends, strict=True))
    return tuple(
        MapFeature(
            kind=ROADGRAPH_KINDS.get(int(codes[first]), "other"),
            id=str(int(ids[first])),
            points=xy[order[lo:hi]],
        )
        for first, lo, hi in groups
    )


__all__ = [
    "DT",
    "KNOWN_TYPES",
    "ROADGRAPH_KINDS",
    "example_to_scene",
    "is_source",
    "parse_record",
    "read_source",
    "scenario_to_scene",
]
