"""Waymo Open Motion Dataset scenarios as JSON, one scenario per file, in either of two public layouts
told apart by their fields: GPUDrive's (``scenario_id``, ``metadata``; headings in radians) and
Nocturne's (``name``, ``objects``, ``roads``; headings in degrees, no track ids, no ego). The -10000
sentinel of invalid steps becomes the mask, and is refused at a step marked valid (:doc:`/data`)."""

from __future__ import annotations

import json
import logging
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from navsds.datasets.errors import DataError
from navsds.datasets.types import MapFeature, Scene, make_tracks

# Both convert WOMD: the same 10 Hz grid (DT), and WOMD's ObjectType names (KNOWN_TYPES)
from navsds.datasets.womd import DT, KNOWN_TYPES

logger = logging.getLogger(__name__)

#: WOMD's "current" step: 1.1 s of history (steps 0..10), 8 s of future.
CURRENT_INDEX = 10

#: Value GPUDrive and Nocturne write into position / velocity / heading at invalid steps.
SENTINEL = -10000.0

#: The layouts read, and the fields that make each (the error for any other JSON lists them).
LAYOUTS = {
    "GPUDrive": "scenario_id, objects, roads, metadata (sdc_track_index, tracks_to_predict); headings in radians",
    "Nocturne": "objects (without height) and roads, no scenario_id or metadata (name, tl_states); headings in "
    "degrees, no track ids, no ego unless one object has is_av",
}


def is_source(path: Path) -> bool:
    """Whether ``path`` looks like a WOMD JSON scenario: a regular ``*.json`` file, other than an
    Argoverse 2 map archive (``log_map_archive_*.json``, read with its AV2 scenario).

    By name alone: which layout the file holds (GPUDrive or Nocturne), and whether it is well formed,
    :func:`read_source` decides, so a broken or empty file is refused with its reason instead of
    being passed over as not data.
    """
    path = Path(path)
    return path.suffix.lower() == ".json" and not path.name.startswith("log_map_archive_") and path.is_file()


def layout_of(path: Path, data: Mapping[str, Any]) -> str:
    """The layout of a parsed scenario file, by its fields: "GPUDrive" when it has ``scenario_id`` or
    ``metadata``, else "Nocturne" when it has ``objects`` and ``roads`` and no object has a ``height``
    (Nocturne's converter writes none, GPUDrive's always does: a GPUDrive file that lost its
    ``scenario_id`` and ``metadata`` must not have its radians read as degrees).

    Raises:
        DataError: neither layout, naming the keys the file has and the layouts read; or GPUDrive's
            objects without its top-level fields.
    """
    if "scenario_id" in data or "metadata" in data:
        return "GPUDrive"
    if "objects" in data and "roads" in data:
        objects = data["objects"]
        if isinstance(objects, list) and any(isinstance(o, Mapping) and "height" in o for o in objects):
            raise DataError(
                path, "missing, and metadata too: GPUDrive's objects (they have a height) without its fields",
                field="scenario_id",
            )
        return "Nocturne"
    keys = sorted(str(k) for k in data)
    shown = ", ".join(keys[:8]) + (", ..." if len(keys) > 8 else "")
    read = "; ".join(f"{name}: {fields}" for name, fields in LAYOUTS.items())
    raise DataError(path, f"not a WOMD JSON layout read here (top-level keys: {shown or 'none'}); layouts read: {read}")


def read_source(path: Path) -> Iterator[Scene]:
    """The one scenario in a WOMD JSON file, GPUDrive or Nocturne layout (:func:`layout_of`).

    Yields a :class:`Scene` with ``A`` objects over ``T`` steps (91 in WOMD training / validation):
    positions [A, T, 2] m (z dropped), velocities [A, T, 2] m/s, headings [A, T] rad, extents
    [A, T, 3] m (length, width, height, constant per object), types, dt 0.1 s, current step 10, and
    the ``roads`` as map polylines [n, 2] m. GPUDrive: ids are the WOMD track ids, the SDC is
    ``ego_index``, ``tracks_to_predict`` is ``predict``, the id is ``scenario_id``. Nocturne (no
    such fields): ids are the objects' indices in the file ("0", "1", ...) unless every object has
    an ``id``; headings are converted from degrees; height is 0 (unknown) where absent; the ego is
    the one object with ``is_av`` true, else None (never guessed); nothing to predict; the id is
    ``name`` (the converter's file name), else the file name; road ids are their indices.

    Raises:
        DataError: an empty file or malformed JSON (with json's line and column), a layout that is
            neither (naming both), a missing field (naming the object index as record), a sentinel
            or NaN at a valid step, an unknown type, no objects.
    """
    path = Path(path)
    data = _parse(path)
    layout = layout_of(path, data)
    nocturne = layout == "Nocturne"
    if nocturne:
        name = data.get("name")
        scenario_id = name if isinstance(name, str) and name else path.name
        metadata: Mapping[str, Any] = {}
    else:
        scenario_id = _require(path, data, "scenario_id", None)
        metadata = _require(path, data, "metadata", None)
        if not isinstance(metadata, Mapping):
            raise DataError(path, "expected an object", field="metadata")
    objects = _require(path, data, "objects", None)
    if not isinstance(objects, list):
        raise DataError(path, f"expected a list of objects, got {type(objects).__name__}", field="objects")
    if not objects:
        raise DataError(path, "scenario has no objects", field="objects")

    columns = _object_columns(path, objects, nocturne=nocturne)
    valid = columns["valid"]
    a, t = valid.shape
    for field in ("position", "velocity", "heading"):
        _check_valid_steps(path, field, columns[field], valid)
    if nocturne:
        # Nocturne's converter writes math.degrees(heading); the sentinel at invalid steps stays as is
        columns["heading"] = np.where(valid, np.deg2rad(columns["heading"]), 0.0)
        ego = _nocturne_ego(path, objects)
        predict = np.zeros(a, dtype=bool)
    else:
        sdc = _require(path, metadata, "sdc_track_index", None, prefix="metadata.")
        if not _is_int(sdc) or not 0 <= sdc < a:
            raise DataError(
                path, f"expected an object index in 0..{a - 1}, got {sdc!r}", field="metadata.sdc_track_index"
            )
        ego = int(sdc)
        predict = _predict_mask(path, metadata, a)

    tracks = make_tracks(
        source=path,
        record=None,
        positions=columns["position"],
        valid=valid,
        types=columns["type"],
        ids=columns["id"],
        dt=DT,
        velocities=columns["velocity"],
        headings=columns["heading"],
        extents=columns["extent"],
        ego_index=ego,
        predict=predict,
        known_types=KNOWN_TYPES,
    )
    roads = _require(path, data, "roads", None)
    features = _map_features(path, roads, ids_optional=nocturne)
    logger.debug(
        "%s: %s scenario %s, %d objects x %d steps, %d road features%s",
        path,
        layout,
        scenario_id,
        a,
        t,
        len(features),
        "" if ego is not None else ", no ego",
    )
    yield Scene(
        id=str(scenario_id),
        tracks=tracks,
        map_features=features,
        source=str(path),
        current_index=CURRENT_INDEX if t > CURRENT_INDEX else None,
    )


def _nocturne_ego(path: Path, objects: Sequence[Any]) -> int | None:
    """The one object flagged ``is_av`` (a field later Nocturne loaders read), else None."""
    flags = [obj.get("is_av", False) for obj in objects]  # objects are mappings: _object_columns checked
    bad = [i for i, f in enumerate(flags) if not isinstance(f, bool)]
    if bad:
        raise DataError(path, f"expected true or false, got {flags[bad[0]]!r}", record=bad[0], field="is_av")
    hits = [i for i, f in enumerate(flags) if f]
    if len(hits) > 1:
        raise DataError(path, f"{len(hits)} objects flagged as the ego (objects {hits[:5]})", field="is_av")
    return hits[0] if hits else None


def _parse(path: Path) -> Mapping[str, Any]:
    try:
        with path.open("rb") as fh:
            raw = fh.read()
    except OSError as exc:
        raise DataError(path, f"cannot read: {exc.strerror or exc}") from exc
    if not raw.strip():
        raise DataError(path, "empty file: no JSON scenario")
    try:
        data = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise DataError(path, f"malformed JSON: {exc.msg} at line {exc.lineno}, column {exc.colno}") from exc
    except UnicodeDecodeError as exc:
        raise DataError(path, f"not UTF-8 text: {exc}") from exc
    if not isinstance(data, dict):
        raise DataError(path, f"top level must be a JSON object, got {type(data).__name__}")
    return data


def _require(path: Path, obj: Any, key: str, record: int | str | None, prefix: str = "") -> Any:
    """``obj[key]``, or a DataError naming the record and the field (``prefix + key``)."""
    if not isinstance(obj, Mapping):
        raise DataError(
            path,
            f"expected an object, got {type(obj).__name__}",
            record=record,
            field=prefix.rstrip(".") or None,
        )
    try:
        return obj[key]
    except KeyError:
        raise DataError(path, "missing", record=record, field=prefix + key) from None


def _is_int(value: Any) -> bool:
    # bool is an int subclass, but `true` is no index.
    return isinstance(value, int) and not isinstance(value, bool)


def _steps(path: Path, record: int, name: str, seq: Any, keys: tuple[str, ...] | None, t: int) -> list:
    """One object's per-step list as rows for numpy: ``[(x, y), ...]`` or ``[v, ...]``."""
    if not isinstance(seq, list):
        raise DataError(path, f"expected a list of steps, got {type(seq).__name__}", record=record, field=name)
    if len(seq) != t:
        raise DataError(path, f"expected {t} steps (as in 'valid'), got {len(seq)}", record=record, field=name)
    if keys is None:
        rows = seq
    else:
        try:
            rows = [tuple(step[k] for k in keys) for step in seq]
        except (KeyError, TypeError) as exc:
            raise DataError(
                path, f"every step must be an object with {', '.join(keys)} ({exc!r})", record=record, field=name
            ) from None
    if name != "valid":
        _check_numbers(path, record, name, rows)
    return rows


def _is_number(value: Any) -> bool:
    # JSON numbers only: numpy would read true as 1.0 and "2.5" as 2.5 without a word
    return type(value) is float or type(value) is int


def _check_numbers(path: Path, record: int | str, name: str, rows: Sequence[Any]) -> None:
    """Refuse a per-step value that is not a JSON number or null (null at a valid step becomes NaN,
    which the finite check then reports)."""
    for s, row in enumerate(rows):
        for value in row if isinstance(row, tuple) else (row,):
            if value is not None and not _is_number(value):
                raise DataError(path, f"step {s}: expected a number, got {value!r}", record=record, field=name)


def _object_columns(path: Path, objects: Sequence[Any], nocturne: bool = False) -> dict[str, np.ndarray]:
    """Per-object fields stacked into arrays: valid [A, T], position / velocity [A, T, 2],
    heading [A, T] (as written: degrees in Nocturne's layout), extent [A, 3], type [A], id [A].
    ``T`` is the first object's step count. ``nocturne``: ``height`` may be absent (0, unknown) and
    ``id`` absent from every object (the object's index instead)."""
    first = _require(path, objects[0], "valid", 0)
    t = len(first) if isinstance(first, list) else 0
    rows: dict[str, list] = {k: [] for k in ("valid", "position", "velocity", "heading", "extent", "type", "id")}
    for i, obj in enumerate(objects):
        rows["valid"].append(_steps(path, i, "valid", _require(path, obj, "valid", i), None, t))
        rows["position"].append(_steps(path, i, "position", _require(path, obj, "position", i), ("x", "y"), t))
        rows["velocity"].append(_steps(path, i, "velocity", _require(path, obj, "velocity", i), ("x", "y"), t))
        rows["heading"].append(_steps(path, i, "heading", _require(path, obj, "heading", i), None, t))
        height = obj.get("height", 0.0) if nocturne else _require(path, obj, "height", i)
        size = (_require(path, obj, "length", i), _require(path, obj, "width", i), height)
        for key, value in zip(("length", "width", "height"), size, strict=True):
            if not _is_number(value):
                raise DataError(path, f"expected a number, got {value!r}", record=i, field=key)
        rows["extent"].append(size)
        kind = _require(path, obj, "type", i)
        if not isinstance(kind, str) or kind.lower() not in KNOWN_TYPES:
            raise DataError(path, f"unknown object type {kind!r}; known: {sorted(KNOWN_TYPES)}", record=i, field="type")
        rows["type"].append(kind.lower())
        track_id = obj.get("id", i) if nocturne else _require(path, obj, "id", i)
        if type(track_id) not in (int, str):
            raise DataError(path, f"expected an integer or a string, got {track_id!r}", record=i, field="id")
        rows["id"].append(track_id)
    if nocturne:
        has_id = ["id" in obj for obj in objects]
        if any(has_id) and not all(has_id):
            raise DataError(path, "present on some objects only", record=has_id.index(False), field="id")

    out: dict[str, np.ndarray] = {}
    for name, dtype in (
        ("valid", bool),
        ("position", float),
        ("velocity", float),
        ("heading", float),
        ("extent", float),
    ):
        try:
            # JSON null becomes NaN here, which the finite check then reports at valid steps.
            out[name] = np.array(rows[name], dtype=dtype)
        except (TypeError, ValueError, OverflowError) as exc:  # OverflowError: an integer beyond float range
            bad = _first_non_numeric(rows[name], allow_bool=name == "valid")
            raise DataError(
                path,
                f"non-numeric value ({exc})",
                record=bad,
                field="length/width/height" if name == "extent" else name,
            ) from None
    # np.array(..., dtype=bool) would quietly turn 0.5 or "no" into True.
    not_bool = _first_non_bool(rows["valid"])
    if not_bool is not None:
        raise DataError(path, "every step must be true or false", record=not_bool, field="valid")
    bad_extent = ~np.isfinite(out["extent"]) | (out["extent"] < 0)
    if bad_extent.any():
        i, k = np.argwhere(bad_extent)[0]
        raise DataError(
            path,
            f"expected a finite size >= 0, got {out['extent'][i, k]}",
            record=int(i),
            field=("length", "width", "height")[k],
        )
    out["type"] = np.array(rows["type"], dtype=object)
    out["id"] = np.array(rows["id"], dtype=object)
    return out


def _first_non_numeric(rows: list, allow_bool: bool) -> int | None:
    for i, row in enumerate(rows):
        try:
            np.array(row, dtype=bool if allow_bool else float)
        except (TypeError, ValueError, OverflowError):
            return i
    return None


def _first_non_bool(rows: list[list[Any]]) -> int | None:
    for i, row in enumerate(rows):
        if not all(isinstance(v, bool) for v in row):
            return i
    return None


def _check_valid_steps(path: Path, name: str, values: np.ndarray, valid: np.ndarray) -> None:
    """Refuse the -10000 sentinel or a non-finite value at a step marked valid; names the object."""
    bad = ~np.isfinite(values) | (values == SENTINEL)
    if bad.ndim == 3:
        bad = bad.any(axis=2)
    bad &= valid
    if bad.any():
        i, s = np.argwhere(bad)[0]
        value = values[i, s]
        raise DataError(
            path,
            f"value {value.tolist()} at valid step {s} ({int(bad.sum())} such steps in all)",
            record=int(i),
            field=name,
        )


def _predict_mask(path: Path, metadata: Mapping[str, Any], a: int) -> np.ndarray:
    """[A] bool from ``metadata.tracks_to_predict[*].track_index`` (absent list: none to predict)."""
    entries = _require(path, metadata, "tracks_to_predict", None, prefix="metadata.")
    field = "metadata.tracks_to_predict"
    if not isinstance(entries, list):
        raise DataError(path, f"expected a list, got {type(entries).__name__}", field=field)
    predict = np.zeros(a, dtype=bool)
    for k, entry in enumerate(entries):
        index = _require(path, entry, "track_index", k, prefix=field + ".")
        if not _is_int(index) or not 0 <= index < a:
            raise DataError(
                path,
                f"expected an object index in 0..{a - 1}, got {index!r}",
                record=k,
                field=field + ".track_index",
            )
        predict[index] = True
    return predict


def _map_features(path: Path, roads: Any, ids_optional: bool = False) -> tuple[MapFeature, ...]:
    """``roads`` as MapFeatures; records are named ``roads[j]`` to tell them from object indices.
    ``ids_optional`` (Nocturne writes no road ids): a road without one is named by its index."""
    if not isinstance(roads, list):
        raise DataError(path, f"expected a list, got {type(roads).__name__}", field="roads")
    features = []
    for j, road in enumerate(roads):
        record = f"roads[{j}]"
        kind = _require(path, road, "type", record)
        if not isinstance(kind, str):
            raise DataError(path, f"expected a string, got {kind!r}", record=record, field="type")
        fid = road.get("id", road.get("map_element_id", j if ids_optional else None))
        if fid is None:
            raise DataError(path, "missing", record=record, field="id")
        geometry = _require(path, road, "geometry", record)
        if not isinstance(geometry, list) or not geometry:
            raise DataError(path, "expected a non-empty list of points", record=record, field="geometry")
        try:
            pairs = [(p["x"], p["y"]) for p in geometry]
            bad = next((xy for xy in pairs if not (_is_number(xy[0]) and _is_number(xy[1]))), None)
            if bad is not None:
                raise TypeError(f"not a pair of numbers: {bad!r}")
            points = np.array(pairs, dtype=np.float64)
        except (KeyError, TypeError, ValueError, OverflowError) as exc:
            raise DataError(
                path,
                f"every point must be an object with numeric x, y ({exc!r})",
                record=record,
                field="geometry",
            ) from None
        if not np.isfinite(points).all():
            raise DataError(path, "non-finite point", record=record, field="geometry")
        features.append(MapFeature(kind=str(kind).lower(), id=str(fid), points=points))
    return tuple(features)
