"""The two in-memory types of the data contract: agent tracks and scenes.

Every loader returns :class:`Scene` objects and nothing else; every model consumes their arrays.
Arrays are numpy, float64 for geometry. At steps where an agent is not valid every geometric field
is exactly 0, so no sentinel or NaN can travel into a model: the ``valid`` mask is the only truth.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from navsds.datasets.errors import DataError

#: The agent categories models reason about; every source type maps to one of them.
CATEGORIES = ("vehicle", "pedestrian", "cyclist", "other")

#: Source type names (lower-case, as the sources spell them) and the category each belongs to.
#: A loader refuses a type that is in neither this table nor its own list of known types.
TYPE_CATEGORY: dict[str, str] = {
    # WOMD, GPUDrive JSON, ScenarioNet
    "vehicle": "vehicle",
    "pedestrian": "pedestrian",
    "cyclist": "cyclist",
    "unset": "other",
    "other": "other",
    "traffic_cone": "other",
    "traffic_barrier": "other",
    # Argoverse 2 motion forecasting
    "motorcyclist": "cyclist",
    "bus": "vehicle",
    "static": "other",
    "background": "other",
    "construction": "other",
    "riderless_bicycle": "other",
    "unknown": "other",
    # Argoverse 2 sensor annotations (categories lower-cased)
    "regular_vehicle": "vehicle",
    "large_vehicle": "vehicle",
    "box_truck": "vehicle",
    "truck": "vehicle",
    "truck_cab": "vehicle",
    "vehicular_trailer": "vehicle",
    "school_bus": "vehicle",
    "articulated_bus": "vehicle",
    "motorcycle": "cyclist",
    "bicycle": "cyclist",
    "bicyclist": "cyclist",
    "wheeled_rider": "cyclist",
    "wheelchair": "pedestrian",
    "stroller": "pedestrian",
    "dog": "other",
    "official_signaler": "pedestrian",
    "bollard": "other",
    "construction_cone": "other",
    "construction_barrel": "other",
    "sign": "other",
    "stop_sign": "other",
    "mobile_pedestrian_crossing_sign": "other",
    "message_board_trailer": "other",
    "traffic_light_trailer": "other",
    "wheeled_device": "other",
    "animal": "other",
    "railed_vehicle": "vehicle",
}


#: The most agent-steps one scene may hold (2**25, about 33 million; the largest real scene read here,
#: an ETH/UCY file, has 0.7 million). A larger grid comes from a corrupt size, count or time field,
#: and is refused before its arrays are allocated (:func:`check_grid`).
MAX_GRID_CELLS = 2**25


def check_grid(
    source: str | os.PathLike[str], record: int | str | None, agents: int | float, steps: int | float, field: str
) -> None:
    """Refuse a scene grid of ``agents`` x ``steps`` over :data:`MAX_GRID_CELLS` before it is built.

    Raises:
        DataError: naming ``source``, ``record`` and the ``field`` the size comes from.
    """
    if not (agents * steps <= MAX_GRID_CELLS):  # also refuses a NaN size
        raise DataError(
            source,
            f"{agents:.0f} agents x {steps:.0f} steps is more than {MAX_GRID_CELLS} agent-steps: "
            "a corrupt size or time value",
            record=record,
            field=field,
        )


def category_of(agent_type: str) -> str:
    """The model category (one of :data:`CATEGORIES`) of a source type name."""
    try:
        return TYPE_CATEGORY[agent_type]
    except KeyError:
        raise ValueError(
            f"unknown agent type {agent_type!r}; known: {sorted(TYPE_CATEGORY)}"
        ) from None


@dataclass(frozen=True, eq=False)
class AgentTracks:
    """Tracks of ``A`` agents over ``T`` steps of ``dt`` seconds, in one planar frame.

    Attributes:
        positions: [A, T, 2] metres, box centre (x, y).
        velocities: [A, T, 2] m/s. Sources without velocities get central differences of the
            positions (one-sided at the ends of each valid run; 0 for an isolated valid step).
        headings: [A, T] radians in [-pi, pi), counter-clockwise from +x. Sources without headings get
            the direction of the velocity (held over stops).
        extents: [A, T, 3] metres, box (length, width, height); 0 where unknown.
        types: [A] str, the source's type name, lower-case ("vehicle", "regular_vehicle", ...).
        valid: [A, T] bool; every geometric field is exactly 0 where False.
        ids: [A] str, the source's track ids.
        dt: seconds between steps.
        ego_index: index of the ego / self-driving car, or None where the source has none.
        predict: [A] bool, the source's tracks-to-predict (focal / scored agents).
        has_extent: [A] bool, whether the source gave a box size for the agent.
    """

    positions: np.ndarray
    velocities: np.ndarray
    headings: np.ndarray
    extents: np.ndarray
    types: np.ndarray
    valid: np.ndarray
    ids: np.ndarray
    dt: float
    ego_index: int | None = None
    predict: np.ndarray | None = None
    has_extent: np.ndarray | None = None

    def __post_init__(self) -> None:
        a, t = self.valid.shape
        expected = {
            "positions": (a, t, 2),
            "velocities": (a, t, 2),
            "headings": (a, t),
            "extents": (a, t, 3),
            "types": (a,),
            "ids": (a,),
        }
        for name, shape in expected.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"AgentTracks.{name} has shape {got}, expected {shape}")
        if self.predict is None:
            object.__setattr__(self, "predict", np.zeros(a, dtype=bool))
        if self.has_extent is None:
            object.__setattr__(self, "has_extent", np.zeros(a, dtype=bool))
        if self.ego_index is not None and not 0 <= self.ego_index < a:
            raise ValueError(f"AgentTracks.ego_index {self.ego_index} outside 0..{a - 1}")
        if not self.dt > 0:
            raise ValueError(f"AgentTracks.dt must be positive, got {self.dt}")

    @property
    def num_agents(self) -> int:
        return self.valid.shape[0]

    @property
    def num_steps(self) -> int:
        return self.valid.shape[1]

    @property
    def categories(self) -> np.ndarray:
        """[A] str, the model category of every agent (see :data:`CATEGORIES`)."""
        return np.array([category_of(t) for t in self.types], dtype=object)

    def fully_valid(self, steps: int | None = None) -> np.ndarray:
        """[A] bool: valid at every one of the first ``steps`` steps (default: all steps)."""
        steps = self.num_steps if steps is None else steps
        if steps > self.num_steps:
            return np.zeros(self.num_agents, dtype=bool)
        return self.valid[:, :steps].all(axis=1)

    def roles(self) -> tuple[int, np.ndarray, np.ndarray]:
        """(ego index, indices of the other vehicles [V], indices of the pedestrians [P]): who
        occludes and who may be hidden, as the visibility models see a scene.

        Raises:
            ValueError: the tracks have no ego.
        """
        if self.ego_index is None:
            raise ValueError("the tracks have no ego (ego_index is None)")
        cats = self.categories
        others = np.arange(self.num_agents) != self.ego_index
        return self.ego_index, np.flatnonzero((cats == "vehicle") & others), np.flatnonzero(cats == "pedestrian")

    def subset(self, index: np.ndarray | Sequence[int]) -> AgentTracks:
        """The tracks at ``index`` (integer indices or a boolean mask), ego index kept if selected."""
        index = np.asarray(index)
        if index.dtype == bool:
            index = np.flatnonzero(index)
        ego = None
        if self.ego_index is not None:
            hits = np.flatnonzero(index == self.ego_index)
            ego = int(hits[0]) if hits.size else None
        return AgentTracks(
            positions=self.positions[index],
            velocities=self.velocities[index],
            headings=self.headings[index],
            extents=self.extents[index],
            types=self.types[index],
            valid=self.valid[index],
            ids=self.ids[index],
            dt=self.dt,
            ego_index=ego,
            predict=self.predict[index],
            has_extent=self.has_extent[index],
        )

    def steps(self, start: int, stop: int) -> AgentTracks:
        """The same agents over steps ``start:stop``."""
        sl = slice(start, stop)
        return replace(
            self,
            positions=self.positions[:, sl],
            velocities=self.velocities[:, sl],
            headings=self.headings[:, sl],
            extents=self.extents[:, sl],
            valid=self.valid[:, sl],
        )


@dataclass(frozen=True, eq=False)
class MapFeature:
    """One map element as a polyline (or polygon outline, for crosswalks and areas).

    Attributes:
        kind: "lane", "road_line", "road_edge", "crosswalk", "stop_sign", "speed_bump",
            "driveway", "drivable_area", ... (lower-case).
        id: the source's feature id.
        points: [n, 2] metres, in the scene's frame.
    """

    kind: str
    id: str
    points: np.ndarray


@dataclass(frozen=True, eq=False)
class Scene:
    """One recorded (or generated) traffic scene.

    Attributes:
        id: the source's scenario / scene / log id.
        tracks: every agent of the scene.
        map_features: polylines of the map, empty where the source has no map.
        source: the file (or folder) the scene was read from.
        current_index: the source's "current" step (WOMD 10, AV2 49), None where it has none.
        timestamps: [T] seconds since the first step as recorded, where the source records them
            (they jitter around ``k * dt``); None where the source has only the nominal grid.
        extras: source-specific per-agent arrays that have no place in the contract, keyed by
            name, each with a leading [A] axis (e.g. AV2's ``num_interior_pts`` [A, T]).
    """

    id: str
    tracks: AgentTracks
    map_features: tuple[MapFeature, ...] = ()
    source: str = ""
    current_index: int | None = None
    timestamps: np.ndarray | None = None
    extras: Mapping[str, np.ndarray] = field(default_factory=dict)


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles (radians) wrapped to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def _runs_derivative(values: np.ndarray, valid: np.ndarray, dt: float) -> np.ndarray:
    """Time derivative of ``values`` [A, T, D] over each valid run: central differences inside,
    one-sided at run ends, 0 at isolated valid steps and at invalid steps."""
    prev_ok = np.zeros_like(valid)
    prev_ok[:, 1:] = valid[:, 1:] & valid[:, :-1]
    next_ok = np.zeros_like(valid)
    next_ok[:, :-1] = valid[:, :-1] & valid[:, 1:]
    prev = np.concatenate([values[:, :1], values[:, :-1]], axis=1)
    nxt = np.concatenate([values[:, 1:], values[:, -1:]], axis=1)
    lo = np.where(prev_ok[..., None], prev, values)
    hi = np.where(next_ok[..., None], nxt, values)
    span = (prev_ok.astype(float) + next_ok.astype(float))[..., None] * dt
    out = np.divide(hi - lo, span, out=np.zeros_like(values), where=span > 0)
    return np.where(valid[..., None], out, 0.0)


def headings_from_velocities(velocities: np.ndarray, valid: np.ndarray, min_speed: float = 0.2) -> np.ndarray:
    """[A, T] heading of the velocity; below ``min_speed`` m/s the last moving heading is held
    (the first moving heading is used before the agent first moves; 0 for an agent that never does)."""
    speed = np.linalg.norm(velocities, axis=-1)
    moving = valid & (speed >= min_speed)
    # arctan2 gives (-pi, pi]: exactly pi (moving along -x) is wrapped to -pi, the contract's [-pi, pi)
    raw = wrap_angle(np.arctan2(velocities[..., 1], velocities[..., 0]))
    t = valid.shape[1]
    idx = np.where(moving, np.arange(t)[None, :], -1)
    last = np.maximum.accumulate(idx, axis=1)
    first = np.where(moving.any(axis=1), np.argmax(moving, axis=1), 0)
    src = np.where(last >= 0, last, first[:, None])
    out = np.take_along_axis(raw, src, axis=1)
    out = np.where(moving.any(axis=1)[:, None], out, 0.0)
    return np.where(valid, out, 0.0)


def make_tracks(
    *,
    source: str | os.PathLike[str],
    record: int | str | None,
    positions: np.ndarray,
    valid: np.ndarray,
    types: Iterable[str],
    ids: Iterable[Any],
    dt: float,
    velocities: np.ndarray | None = None,
    headings: np.ndarray | None = None,
    extents: np.ndarray | None = None,
    ego_index: int | None = None,
    predict: np.ndarray | None = None,
    known_types: Iterable[str] | None = None,
    allow_empty: bool = False,
) -> AgentTracks:
    """Build validated :class:`AgentTracks` from a loader's raw arrays.

    Every loader goes through here, so bad input fails the same way everywhere, with a
    :class:`DataError` naming ``source``, ``record`` and the field: an empty scene, a non-finite
    value at a valid step, a negative box size, an unknown agent type, a track id used twice,
    inconsistent shapes. Values at invalid steps are ignored (sources put sentinels there) and set
    to 0.

    Args:
        positions: [A, T, 2] metres.
        valid: [A, T] bool.
        types: A source type names (lower-cased here).
        ids: A track ids (converted to str).
        velocities: [A, T, 2] m/s, or None to differentiate positions.
        headings: [A, T] rad (any branch; wrapped to [-pi, pi)), or None to take the velocity direction.
        extents: [A, T, 3] or [A, 3] (length, width, height) metres, or None when unknown.
        known_types: the type names this source may use; defaults to :data:`TYPE_CATEGORY`.
    """

    def fail(problem: str, name: str | None = None) -> DataError:
        return DataError(source, problem, record=record, field=name)

    valid = np.asarray(valid, dtype=bool)
    if valid.ndim != 2:
        raise fail(f"valid mask must be [agents, steps], got shape {valid.shape}", "valid")
    a, t = valid.shape
    if a == 0 and not allow_empty:
        raise fail("scene has no agents", "tracks")
    if t == 0:
        raise fail("scene has no time steps", "valid")
    if not dt > 0 or not np.isfinite(dt):
        raise fail(f"time step must be positive and finite, got {dt}", "dt")

    def geometry(name: str, arr: np.ndarray | None, tail: tuple[int, ...]) -> np.ndarray | None:
        if arr is None:
            return None
        arr = np.asarray(arr, dtype=np.float64)
        if arr.shape != (a, t, *tail):
            raise fail(f"expected shape {(a, t, *tail)}, got {arr.shape}", name)
        bad = ~np.isfinite(arr)
        if tail:
            bad = bad.any(axis=tuple(range(2, arr.ndim)))
        bad &= valid
        if bad.any():
            i, s = np.argwhere(bad)[0]
            raise fail(f"non-finite value at agent {i}, step {s} ({int(bad.sum())} in all)", name)
        mask = valid.reshape(a, t, *([1] * len(tail)))
        return np.where(mask, arr, 0.0)

    positions = geometry("positions", positions, (2,))
    velocities = geometry("velocities", velocities, (2,))
    headings = geometry("headings", headings, ())
    has_extent = np.zeros(a, dtype=bool)
    if extents is not None:
        extents = np.asarray(extents, dtype=np.float64)
        if extents.shape == (a, 3):
            extents = np.broadcast_to(extents[:, None, :], (a, t, 3))
        extents = geometry("extents", extents, (3,))
        negative = (extents < 0).any(axis=2)
        if negative.any():
            i, s = np.argwhere(negative)[0]
            raise fail(f"negative box size {extents[i, s].tolist()} at agent {i}, step {s}", "extents")
        has_extent = (extents > 0).any(axis=(1, 2))
    else:
        extents = np.zeros((a, t, 3))

    types_arr = np.array([str(x).lower() for x in types], dtype=object)
    if types_arr.shape != (a,):
        raise fail(f"expected {a} agent types, got {types_arr.shape[0]}", "types")
    allowed = set(TYPE_CATEGORY if known_types is None else known_types)
    unknown = sorted(set(types_arr) - allowed)
    if unknown:
        i = int(np.flatnonzero(types_arr == unknown[0])[0])
        raise fail(f"unknown agent type {unknown[0]!r} (agent {i}); known: {sorted(allowed)}", "type")
    ids_arr = np.array([str(x) for x in ids], dtype=object)
    if ids_arr.shape != (a,):
        raise fail(f"expected {a} track ids, got {ids_arr.shape[0]}", "id")
    # an id names one track: a second track of the same id would make every lookup by id ambiguous
    seen: dict[str, int] = {}
    for i, track_id in enumerate(ids_arr):
        if track_id in seen:
            raise fail(f"track id {track_id!r} is used by agents {seen[track_id]} and {i}", "id")
        seen[track_id] = i

    if velocities is None:
        velocities = _runs_derivative(positions, valid, dt)
    if headings is None:
        headings = headings_from_velocities(velocities, valid)
    else:
        # Some sources (WOMD) store unwrapped headings; one convention for every model.
        headings = np.where(valid, wrap_angle(headings), 0.0)
    if ego_index is not None and not 0 <= ego_index < a:
        raise fail(f"ego index {ego_index} outside 0..{a - 1}", "ego_index")
    predict_arr = np.zeros(a, dtype=bool) if predict is None else np.asarray(predict, dtype=bool)
    if predict_arr.shape != (a,):
        raise fail(f"expected {a} predict flags, got shape {predict_arr.shape}", "predict")
    return AgentTracks(
        positions=positions,
        velocities=velocities,
        headings=headings,
        extents=extents,
        types=types_arr,
        valid=valid,
        ids=ids_arr,
        dt=float(dt),
        ego_index=None if ego_index is None else int(ego_index),
        predict=predict_arr,
        has_extent=has_extent,
    )
