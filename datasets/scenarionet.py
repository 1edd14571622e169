"""ScenarioNet "scenario description" pickles (one scenario per ``.pkl``, e.g. nuScenes), loaded by a
restricted unpickler that admits only numpy arrays and builtin containers, since a pickle can run
arbitrary code when loaded (:doc:`/data`)."""

from __future__ import annotations

import importlib
import io
import logging
import os
import pickle
import struct
from collections.abc import Callable, Iterator, Mapping
from functools import cache
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from navsds.datasets.errors import DataError
from navsds.datasets.types import MapFeature, Scene, make_tracks

logger = logging.getLogger(__name__)

#: ScenarioNet's per-folder index files: file name -> scenario summary / sub-folder. Not scenes.
INDEX_FILES = frozenset({"dataset_summary.pkl", "dataset_mapping.pkl"})

#: Track types ScenarioNet writes (MetaDrive type names, lower-cased).
KNOWN_TYPES = frozenset({"vehicle", "pedestrian", "cyclist", "traffic_cone", "traffic_barrier", "other", "unset"})

#: Per-step fields every ``tracks[id]["state"]`` must hold.
_STATE_FIELDS = ("position", "velocity", "heading", "valid", "length", "width", "height")


@cache
def _allowed_globals() -> dict[tuple[str, str], Callable[..., Any]]:
    """(module, name) -> object for every global a scenario pickle may reference.

    numpy 2 moved ``numpy.core`` to ``numpy._core``; pickles written under either name are
    accepted and resolved to whichever the installed numpy has, so no deprecated shim is imported.
    """
    try:
        core_multiarray = importlib.import_module("numpy._core.multiarray")
        core_numeric = importlib.import_module("numpy._core.numeric")
    except ImportError:  # numpy < 1.26 has no numpy._core
        core_multiarray = importlib.import_module("numpy.core.multiarray")
        core_numeric = importlib.import_module("numpy.core.numeric")
    allowed: dict[tuple[str, str], Callable[..., Any]] = {
        ("numpy", "ndarray"): np.ndarray,
        ("numpy", "dtype"): np.dtype,
    }
    def reconstruct(subtype: type, shape: Any, dtype: Any) -> np.ndarray:
        # numpy pickles an array as an empty one filled by __setstate__ from its bytes (whose size
        # numpy checks); a non-empty shape here would allocate whatever size the file names
        if subtype is not np.ndarray or tuple(shape) != (0,):
            raise pickle.UnpicklingError(f"_reconstruct of {subtype!r} with shape {shape!r}, not numpy's (0,)")
        return core_multiarray._reconstruct(subtype, shape, dtype)

    for core in ("numpy.core", "numpy._core"):
        # _reconstruct + ndarray.__setstate__ is how arrays pickle up to protocol 4; scalar is how
        # numpy scalars pickle; _frombuffer is how contiguous arrays pickle under protocol 5.
        allowed[(f"{core}.multiarray", "_reconstruct")] = reconstruct
        allowed[(f"{core}.multiarray", "scalar")] = core_multiarray.scalar
        allowed[(f"{core}.numeric", "_frombuffer")] = core_numeric._frombuffer
    for container in (dict, list, tuple, set, frozenset):
        allowed[("builtins", container.__name__)] = container
    return allowed


class _RestrictedUnpickler(pickle._Unpickler):
    """An Unpickler that resolves only :func:`_allowed_globals` and refuses any other global.

    Python's own unpickler, not the C one: the C unpickler grows its memo to twice the largest
    index a file names and zero-fills it, so one flipped byte (``LONG_BINPUT 2266851476``, found by
    fuzzing) has it write 36 GB; this one keeps the memo in a dict. It is slower (about 35 ms for a
    650 KB scene against 6 ms), which reading the scene and its checks dwarf only on large files.
    """

    def __init__(self, file: BinaryIO, source: str | os.PathLike[str]) -> None:
        super().__init__(file)
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        try:
            return _allowed_globals()[(module, name)]
        except KeyError:
            raise DataError(
                self._source, f"pickle asks for {module}.{name}, which is not allowed", field="pickle"
            ) from None


def restricted_load(path: str | os.PathLike[str]) -> object:
    """Unpickle ``path`` admitting only numpy arrays, dtypes, scalars and builtin containers.

    Raises:
        DataError: the pickle references any other global (it is refused before being called,
            field ``"pickle"``), or the file is not a readable pickle.
    """
    # From memory, not the file: a corrupt length field then meets the end of the bytes instead of
    # asking the file for terabytes.
    data = Path(path).read_bytes()
    try:
        return _RestrictedUnpickler(io.BytesIO(data), path).load()
    except DataError:
        raise
    except (
        pickle.UnpicklingError,
        EOFError,
        ValueError,
        TypeError,
        AttributeError,
        IndexError,
        KeyError,  # a memo reference that was never stored
        OverflowError,  # a frame or item length beyond the platform's sizes
        struct.error,  # Python's unpickler meeting the end of the bytes inside an opcode's argument
    ) as exc:
        raise DataError(path, f"not a readable pickle: {exc!r}", field="pickle") from exc
    except MemoryError:
        # every size the file names is checked against its bytes (the memo is a dict, arrays start
        # empty); a file of a few MB that still asks for more memory than the host has is corrupt
        raise DataError(
            path, f"not a readable pickle: its {len(data)} bytes ask for more memory than the host has", field="pickle"
        ) from None


def is_source(path: Path) -> bool:
    """Whether ``path`` looks like a ScenarioNet scenario: a regular ``*.pkl`` file other than the
    index files ``dataset_summary.pkl`` / ``dataset_mapping.pkl``.

    By name alone: a pickle that is truncated, of another kind or refused by the restricted
    unpickler is claimed all the same and fails in :func:`read_source` with its reason.
    """
    path = Path(path)
    return path.suffix.lower() == ".pkl" and path.name not in INDEX_FILES and path.is_file()


def companion(path: Path) -> str | None:
    """Why ``path`` is a ScenarioNet file that is not a scene (an index file), or None."""
    path = Path(path)
    return "a ScenarioNet index file" if path.name in INDEX_FILES and path.is_file() else None


def read_source(path: Path) -> Iterator[Scene]:
    """The one scenario in a ScenarioNet pickle.

    Yields a :class:`Scene` with ``A`` tracks (in the pickle's order, ids = the track keys) over
    ``T`` steps of ``metadata.sample_rate`` seconds: positions [A, T, 2] m (z dropped), velocities
    [A, T, 2] m/s, headings [A, T] rad, extents [A, T, 3] m (length, width, height), types
    lower-cased, ``metadata.sdc_id`` as ``ego_index``; ``map_features`` as polylines [n, 2] m.
    ``extras["detailed_type"]`` [A] holds the source dataset's category (e.g. nuScenes
    ``human.pedestrian.adult``) where given, else "".

    Raises:
        DataError: a refused or unreadable pickle, a missing field (naming the track id as
            record), a non-finite value at a valid step, an unknown type, no tracks.
    """
    path = Path(path)
    data = restricted_load(path)
    if not isinstance(data, Mapping):
        raise DataError(path, f"top level must be a dict, got {type(data).__name__}")
    metadata = _require(path, data, "metadata", None)
    scene_id = data.get("id", metadata.get("scenario_id") if isinstance(metadata, Mapping) else None)
    if scene_id is None:
        raise DataError(path, "missing (nor metadata.scenario_id)", field="id")
    sdc_id = _require(path, metadata, "sdc_id", None, prefix="metadata.")
    dt = _require(path, metadata, "sample_rate", None, prefix="metadata.")
    if isinstance(dt, bool) or not isinstance(dt, (int, float, np.number)) or not np.isfinite(dt) or dt <= 0:
        raise DataError(path, f"expected a positive number of seconds, got {dt!r}", field="metadata.sample_rate")
    tracks_in = _require(path, data, "tracks", None)
    if not isinstance(tracks_in, Mapping):
        raise DataError(path, f"expected a dict, got {type(tracks_in).__name__}", field="tracks")
    if not tracks_in:
        raise DataError(path, "scenario has no tracks", field="tracks")

    ids = list(tracks_in)
    columns = _track_columns(path, tracks_in)
    valid = columns["valid"]
    for name in ("position", "velocity", "heading", "extent"):
        _check_valid_steps(path, name, columns[name], valid, ids)
    try:
        ego = ids.index(sdc_id)
    except ValueError:
        raise DataError(path, f"sdc id {sdc_id!r} is not a track id", field="metadata.sdc_id") from None
    extents = columns["extent"]
    ego_valid = valid[ego]
    length, width = extents[ego, ego_valid, 0], extents[ego, ego_valid, 1]
    if ego_valid.any() and (length < width).all():
        # ScenarioNet's nuScenes converter stores the ego box transposed (1.73 long, 4.08 wide).
        # The ego's heading follows its velocity (median 0.005 rad off in these scenes), so the
        # long side lies along the heading and must be the length; other vehicles read the right way.
        extents[ego, :, :2] = extents[ego, :, 1::-1].copy()
        logger.debug("%s: ego box had length < width at every valid step; swapped", path)

    tracks = make_tracks(
        source=path,
        record=None,
        positions=columns["position"],
        valid=valid,
        types=columns["type"],
        ids=ids,
        dt=float(dt),
        velocities=columns["velocity"],
        headings=columns["heading"],
        extents=extents,
        ego_index=ego,
        known_types=KNOWN_TYPES,
    )
    features = _map_features(path, _require(path, data, "map_features", None))
    logger.debug(
        "%s: scene %s, %d tracks x %d steps, %d map features",
        path,
        scene_id,
        tracks.num_agents,
        tracks.num_steps,
        len(features),
    )
    yield Scene(
        id=str(scene_id),
        tracks=tracks,
        map_features=features,
        source=str(path),
        current_index=None,
        extras={"detailed_type": columns["detailed_type"]},
    )


def _require(path: Path, obj: Any, key: str, record: int | str | None, prefix: str = "") -> Any:
    """``obj[key]``, or a DataError naming the record and the field (``prefix + key``)."""
    if not isinstance(obj, Mapping):
        raise DataError(
            path, f"expected a dict, got {type(obj).__name__}", record=record, field=prefix.rstrip(".") or None
        )
    try:
        return obj[key]
    except KeyError:
        raise DataError(path, "missing", record=record, field=prefix + key) from None


def _state_array(path: Path, state: Mapping[str, Any], name: str, record: str, t: int | None) -> np.ndarray:
    """``state[name]`` as float64 with the step axis first: [T, 2] for position / velocity (z
    dropped), [T] otherwise ((T, 1) sizes are squeezed)."""
    raw = _require(path, state, name, record, prefix="state.")
    try:
        arr = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DataError(path, f"not numeric ({exc})", record=record, field=f"state.{name}") from None
    if name in ("position", "velocity"):
        ok = arr.ndim == 2 and arr.shape[1] >= 2
        arr = arr[:, :2] if ok else arr
    else:
        if arr.ndim == 2 and arr.shape[1] == 1:
            arr = arr[:, 0]
        ok = arr.ndim == 1
    if not ok or (t is not None and arr.shape[0] != t):
        want = f"{t if t is not None else 'T'} steps"
        raise DataError(path, f"unexpected shape {np.shape(raw)} ({want})", record=record, field=f"state.{name}")
    return arr


def _track_columns(path: Path, tracks: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Per-track fields stacked: valid [A, T] bool, position / velocity [A, T, 2], heading
    [A, T], extent [A, T, 3], type [A], detailed_type [A]. ``T`` is the first track's step count."""
    rows: dict[str, list[Any]] = {k: [] for k in (*_STATE_FIELDS, "type", "detailed_type")}
    t: int | None = None
    for track_id, track in tracks.items():
        record = str(track_id)
        kind = _require(path, track, "type", record)
        if not isinstance(kind, str) or kind.lower() not in KNOWN_TYPES:
            raise DataError(
                path, f"unknown track type {kind!r}; known: {sorted(KNOWN_TYPES)}", record=record, field="type"
            )
        rows["type"].append(kind.lower())
        meta = track.get("metadata")
        rows["detailed_type"].append(str(meta.get("type", "")) if isinstance(meta, Mapping) else "")
        state = _require(path, track, "state", record)
        for name in _STATE_FIELDS:
            arr = _state_array(path, state, name, record, t)
            t = arr.shape[0]
            rows[name].append(arr)
        flags = rows["valid"][-1]
        if not np.isin(flags, (0.0, 1.0)).all():
            raise DataError(path, "expected 0/1 flags", record=record, field="state.valid")
    out = {name: np.stack(rows[name]) for name in ("position", "velocity", "heading")}
    out["valid"] = np.stack(rows["valid"]) > 0.5
    out["extent"] = np.stack([np.stack(rows[k]) for k in ("length", "width", "height")], axis=-1)
    out["type"] = np.array(rows["type"], dtype=object)
    out["detailed_type"] = np.array(rows["detailed_type"], dtype=object)
    return out


def _check_valid_steps(path: Path, name: str, values: np.ndarray, valid: np.ndarray, ids: list[Any]) -> None:
    """Refuse a non-finite value at a valid step, naming the track (make_tracks only names the file)."""
    bad = ~np.isfinite(values)
    if bad.ndim == 3:
        bad = bad.any(axis=2)
    bad &= valid
    if bad.any():
        i, s = np.argwhere(bad)[0]
        field = "state.length/width/height" if name == "extent" else f"state.{name}"
        raise DataError(
            path,
            f"non-finite value at valid step {s} ({int(bad.sum())} such steps in all)",
            record=str(ids[i]),
            field=field,
        )


def _map_features(path: Path, features: Any) -> tuple[MapFeature, ...]:
    """``map_features`` as MapFeatures: points from ``polyline`` (a lane's centre line, a road line)
    or, where a feature has none, its ``polygon`` outline; [n, 2] m. Records are ``map_features/<id>``."""
    if not isinstance(features, Mapping):
        raise DataError(path, f"expected a dict, got {type(features).__name__}", field="map_features")
    out = []
    for fid, feature in features.items():
        record = f"map_features/{fid}"
        kind = _require(path, feature, "type", record)
        key = "polyline" if "polyline" in feature else "polygon"
        if key not in feature:
            raise DataError(path, "missing (and no polygon either)", record=record, field="polyline")
        raw = feature[key]
        try:
            points = np.asarray(raw, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise DataError(path, f"not numeric ({exc})", record=record, field=key) from None
        if points.ndim != 2 or points.shape[1] < 2 or points.shape[0] == 0:
            raise DataError(path, f"expected [n, 2 or 3] points, got shape {points.shape}", record=record, field=key)
        points = np.ascontiguousarray(points[:, :2])
        if not np.isfinite(points).all():
            raise DataError(path, "non-finite point", record=record, field=key)
        out.append(MapFeature(kind=str(kind).lower(), id=str(fid), points=points))
    return tuple(out)
