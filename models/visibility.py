"""Visibility: what a sensor at the ego can see past the other vehicles' boxes, as one protocol.

Every consumer (the sensor, the pedestrian models, the slots' CAVI guide and filter, the validation)
goes through :class:`Visibility`: occluders from a step's boxes, a field prepared once per step from the
ego and the occluders, then which points it hides and how likely a point is detected.
:class:`LineOfSight` (the paper's eq. 2) and :class:`OcclusionPolygons` implement it; the shapely
functions build the polygons by an independent route, for validation and plots. The geometry and its
derivations: ``docs/models/visibility.rst``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np
import shapely

#: Distance (metres) from a polygon edge inside which the JAX and shapely classifications may differ.
BOUNDARY_TOLERANCE = 1e-6

#: Vertices of every occlusion polygon: up to three box corners facing the ego, then the two far points.
POLYGON_VERTICES = 5


def cross2(a: jax.Array, b: jax.Array) -> jax.Array:
    """[...] z-component of the 2-D cross product of ``a`` [..., 2] and ``b`` [..., 2]."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def box_corners(boxes: jax.Array) -> jax.Array:
    """[..., 4, 2] corners (metres), counter-clockwise, of ``boxes`` [..., 5] = (cx, cy, heading, length, width)."""
    boxes = jnp.asarray(boxes)
    centre, heading, half_l, half_w = boxes[..., :2], boxes[..., 2], 0.5 * boxes[..., 3], 0.5 * boxes[..., 4]
    sx = jnp.array([-1.0, 1.0, 1.0, -1.0], dtype=boxes.dtype)
    sy = jnp.array([-1.0, -1.0, 1.0, 1.0], dtype=boxes.dtype)
    lx = sx * half_l[..., None]  # [..., 4] in the box frame
    ly = sy * half_w[..., None]
    c, s = jnp.cos(heading)[..., None], jnp.sin(heading)[..., None]
    return centre[..., None, :] + jnp.stack([c * lx - s * ly, s * lx + c * ly], axis=-1)


def box_corners_numpy(boxes: np.ndarray) -> np.ndarray:
    """:func:`box_corners` in numpy float64 (for shapely and plots, whatever JAX's precision)."""
    boxes = np.asarray(boxes, dtype=np.float64)
    c, s = np.cos(boxes[..., 2])[..., None], np.sin(boxes[..., 2])[..., None]
    lx = np.array([-1.0, 1.0, 1.0, -1.0]) * 0.5 * boxes[..., 3:4]
    ly = np.array([-1.0, -1.0, 1.0, 1.0]) * 0.5 * boxes[..., 4:5]
    return boxes[..., None, :2] + np.stack([c * lx - s * ly, s * lx + c * ly], axis=-1)


def boxes_from_tracks(positions: np.ndarray, headings: np.ndarray, extents: np.ndarray) -> np.ndarray:
    """Boxes [..., 5] from track fields: positions [..., 2], headings [...], extents [..., 3] (l, w, h)."""
    return np.concatenate([positions, headings[..., None], extents[..., :2]], axis=-1)


class BoxOccluders(NamedTuple):
    """Oriented boxes as occluders: ``boxes`` [..., K, 5] (cx, cy, heading, length, width), ``valid`` [..., K]."""

    boxes: jax.Array
    valid: jax.Array


class Polygons(NamedTuple):
    """Convex polygons, counter-clockwise.

    Attributes:
        vertices: [..., K, 5, 2] metres. Edge i runs from vertex i to vertex i + 1 (mod 5); when the
            ego sees a single face of the box the second vertex is that face's midpoint (a straight
            angle), so that every polygon has five proper edges and no edge needs a mask.
        valid: [..., K] bool: the box is a real occluder (positive extent, ego outside it, caller's mask).
    """

    vertices: jax.Array
    valid: jax.Array


# --------------------------------------------------------------------------------------------------
# The protocol


class Visibility(Protocol):
    """What a sensor at the ego sees at one step, given the occluders (module docstring).

    A field is one step's: no leading time axis (:func:`hidden_over_time` vmaps over steps). Points
    are metres, ``[P, 2]``; ``owner`` [P] int is the occluder each point belongs to (its own box does
    not hide it), -1 for none.

    - ``occluders(boxes [..., K, 5], valid [..., K])``: the occluders of the step's boxes;
    - ``field(ego [2], occluders)``: the pytree every query of that step reads, built once;
    - ``hidden(field, points, owner=None) -> [P] bool``: the points the ego cannot see;
    - ``detection_probability(field, points, owner=None) -> [P]``: how likely an object at each point
      is detected. A deterministic rule answers bool, ``~hidden`` (certain either way), and its consumers
      keep it an indicator; a learned sensor answers float in [0, 1];
    - ``regions(ego [2], occluders) -> Polygons``: convex regions [K, 5, 2] where a pedestrian nobody
      has seen may stand, one per occluder, inside the hidden set (the slots' t = 0 prior is placed
      in them).
    """

    def occluders(self, boxes: jax.Array, valid: jax.Array) -> Any:
        """The occluders of the step's ``boxes`` [..., K, 5], rows ``valid`` [..., K]."""

    def field(self, ego: jax.Array, occluders: Any) -> Any:
        """The pytree every query of the step reads, from ``ego`` [2] (metres), built once."""

    def hidden(self, field: Any, points: jax.Array, owner: jax.Array | None = None) -> jax.Array:
        """[P] bool: the ``points`` [P, 2] the ego cannot see."""

    def detection_probability(self, field: Any, points: jax.Array, owner: jax.Array | None = None) -> jax.Array:
        """[P]: how likely an object at each point is detected (bool for a deterministic rule)."""

    def regions(self, ego: jax.Array, occluders: Any) -> Polygons:
        """Convex regions [K, 5, 2] inside the hidden set where a pedestrian nobody has seen may stand."""


def hidden_over_time(visibility: Visibility, ego: jax.Array, occluders: Any, points: jax.Array,
                     owner: jax.Array | None = None) -> jax.Array:
    """[T, P] bool: ``visibility.hidden`` at every step, for ``ego`` [T, 2], occluders with a leading
    [T] and ``points`` [T, P, 2] (or [P, 2], the same at every step); ``owner`` [P] as in
    :class:`Visibility`."""

    def one(e: jax.Array, o: Any, p: jax.Array) -> jax.Array:
        return visibility.hidden(visibility.field(e, o), p, owner)

    return jax.vmap(one, in_axes=(0, 0, 0 if points.ndim == 3 else None))(ego, occluders, points)


def _not_owned(hits: jax.Array, owner: jax.Array | None) -> jax.Array:
    """``hits`` [K, P] with each point's own occluder (``owner`` [P], -1 for none) struck off."""
    if owner is None:
        return hits
    return hits & (owner[None, :] != jnp.arange(hits.shape[0])[:, None])


# --------------------------------------------------------------------------------------------------
# The faces a box shows the ego


class _BoxView(NamedTuple):
    """A box seen from the ego, in the box's frame (x along the heading) relative to the ego:
    ``c``, ``s`` the heading's cosine and sine, ``ex``, ``ey`` the ego, ``half_l``, ``half_w`` the box's
    half extents, and the left tangent corner (``lx``, ``ly``), the middle vertex (``mx``, ``my``)
    and the right tangent corner (``rx``, ``ry``)."""

    c: jax.Array
    s: jax.Array
    ex: jax.Array
    ey: jax.Array
    half_l: jax.Array
    half_w: jax.Array
    lx: jax.Array
    ly: jax.Array
    mx: jax.Array
    my: jax.Array
    rx: jax.Array
    ry: jax.Array


def _box_view(ego: jax.Array, box: jax.Array) -> _BoxView:
    """The tangent corners of one box [5] seen from ``ego`` [2], without a search over the corners.

    In the box's frame the faces the ego sees follow from which of the eight regions around the box
    it is in: beyond one end or side (``|e_x| > l/2`` or ``|e_y| > w/2``, not both) it sees that face,
    whose two corners are the tangent corners; beyond a corner (both) it sees the two faces that meet
    there, and the tangent corners are that corner's two neighbours. So the tangents come from the
    ego's signs in that frame: one cosine and sine, a handful of selects, every quantity elementwise
    over a ``vmap`` of boxes."""
    c, s = jnp.cos(box[2]), jnp.sin(box[2])
    half_l, half_w = 0.5 * box[3], 0.5 * box[4]
    dx, dy = ego[0] - box[0], ego[1] - box[1]
    ex, ey = c * dx + s * dy, c * dy - s * dx  # the ego in the box frame, metres
    # The barriers keep what every vertex shares computed once: without them XLA's CPU backend fuses
    # each output coordinate on its own and re-derives the rotation and the tangents inside every fusion.
    c, s, ex, ey = jax.lax.optimization_barrier((c, s, ex, ey))
    # On a face's line (|e_x| = l/2, say) the sight line through that face's corners grazes the face: the
    # farther corner is the tangent one, as beyond the corner, and as the convex hull of the shapely
    # construction has it (it drops the nearer, collinear corner). Hence >= here, > in `ok`.
    out_x, out_y = jnp.abs(ex) >= half_l, jnp.abs(ey) >= half_w
    sx, sy = jnp.where(ex > 0, 1.0, -1.0), jnp.where(ey > 0, 1.0, -1.0)
    at_corner = out_x & out_y
    # The tangent corners a, b as signs of (l/2, w/2): beyond a corner its two neighbours, beyond a face
    # that face's two corners (in either order; sorted below).
    ax = jnp.where(out_x, sx, 1.0)
    ay = jnp.where(out_x, jnp.where(out_y, -sy, -1.0), sy)
    bx = jnp.where(out_y, -ax, ax)
    by = jnp.where(out_y, sy, 1.0)
    pax, pay = ax * half_l - ex, ay * half_w - ey  # corner - ego, box frame
    pbx, pby = bx * half_l - ex, by * half_w - ey
    # The left tangent L has the other on its right (clockwise): cross(L - ego, R - ego) < 0.
    swap = pax * pby - pay * pbx > 0.0
    lx, ly = jnp.where(swap, pbx, pax), jnp.where(swap, pby, pay)
    rx, ry = jnp.where(swap, pax, pbx), jnp.where(swap, pay, pby)
    # Counter-clockwise from L to R along the faces the ego sees: through the corner it faces, if any;
    # otherwise the face's midpoint, on the edge L-R itself.
    mx = jnp.where(at_corner, sx * half_l - ex, 0.5 * (lx + rx))
    my = jnp.where(at_corner, sy * half_w - ey, 0.5 * (ly + ry))
    lx, ly, mx, my, rx, ry = jax.lax.optimization_barrier((lx, ly, mx, my, rx, ry))
    return _BoxView(c, s, ex, ey, half_l, half_w, lx, ly, mx, my, rx, ry)


def _casts_shadow(box: jax.Array, view: _BoxView) -> jax.Array:
    """The box has an area and the ego is outside it: otherwise there is no shadow to speak of."""
    return (box[3] > 0) & (box[4] > 0) & ((jnp.abs(view.ex) > view.half_l) | (jnp.abs(view.ey) > view.half_w))


# --------------------------------------------------------------------------------------------------
# LineOfSight (eq. 2)


def line_of_sight_hidden(ego: jax.Array, corners: jax.Array, inside: jax.Array, valid: jax.Array,
                         points: jax.Array, owner: jax.Array | None = None, near: jax.Array | None = None) -> jax.Array:
    """[P] bool: the paper's eq. 2 against K occluders, hidden iff hidden by any.

    A point is hidden by occluder k when it lies strictly on the occluder's side of the line through
    the ego and the corner: the orientation of (ego, corner, point) has the sign of (ego, corner,
    inside). Points exactly on the line count as visible, as in eq. 2's strict inequality. With
    ``near``, only points beyond ``near`` along the sight line, ``(p - ego) . (corner - ego) > near``,
    are hidden. Only signs of cross and dot products are used: no division.

    Args:
        ego: [2] sensor position (metres).
        corners: [K, 2] each occluder's corner the sight line grazes.
        inside: [K, 2] a point inside each occluder (its centre): it says which side is the shadow.
        valid: [K] bool, occluders to use.
        points: [P, 2] query points.
        owner: [P] int, the occluder each point belongs to (it does not hide its own), -1 for none.
        near: [K] m^2, where each shadow starts along its sight line (None: eq. 2's whole half-plane).
    """
    ray = corners - ego  # [K, 2]
    side_occluder = cross2(ray, inside - ego)  # [K]
    relative = points[None] - ego  # [1, P, 2]
    side_point = cross2(ray[:, None], relative)  # [K, P]
    hit = ((side_point * side_occluder[:, None]) > 0) & valid[:, None]
    if near is not None:
        hit = hit & (jnp.sum(ray[:, None] * relative, -1) > near[:, None])
    return jnp.any(_not_owned(hit, owner), axis=0)


class SightLines(NamedTuple):
    """The field of :class:`LineOfSight` at one step: the ``ego`` [2] and per occluder the ``corners``
    [K, 2] its sight line grazes, a point ``inside`` [K, 2] it (its centre), ``near`` [K] m^2 where its
    shadow starts along the sight line (:func:`line_of_sight_hidden`) and ``valid`` [K] bool."""

    ego: jax.Array
    corners: jax.Array
    inside: jax.Array
    near: jax.Array
    valid: jax.Array


def _sight_line(ego: jax.Array, box: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(the corner [2] eq. 2's sight line grazes, where the box starts along that line, whether the box
    casts a shadow) for one box [5] (class docstring of LineOfSight: which corner and why)."""
    view = _box_view(ego, box)
    left = view.lx**2 + view.ly**2 >= view.rx**2 + view.ry**2
    u, v = jnp.where(left, view.lx, view.rx), jnp.where(left, view.ly, view.ry)  # box frame, from the ego
    corner = jnp.stack([view.c * u - view.s * v, view.s * u + view.c * v]) + ego
    # the box's nearest extent along the ray (u, v): the least (corner - ego) . (u, v) over its corners
    along = [(sx * view.half_l - view.ex) * u + (sy * view.half_w - view.ey) * v for sx in (-1, 1) for sy in (-1, 1)]
    return corner, jnp.min(jnp.stack(along)), _casts_shadow(box, view)


@dataclass(frozen=True)
class LineOfSight:
    """The paper's eq. 2: a point is hidden by an occluder when it lies beyond the straight sight line
    from the ego through the occluder's corner, on the occluder's side, and beyond the occluder along
    that line (:func:`line_of_sight_hidden` with ``near``).

    Corners from the boxes: of the two tangent corners a box shows the ego (the corners its sight lines
    graze), the farther one. In the paper's setting, an ego approaching a parked car beside its lane,
    that is the car's front corner by the road, and its sight line bounds the ground the car hides
    ahead of it; the nearer tangent's line would hide the road beyond the car.

    Beyond the occluder: eq. 2 is the paper's formula for a pedestrian by the car's head, where "the line
    of sight from the ego to the pedestrian crosses the car" and "the pedestrian is on the far side of
    the line" agree. Taken over the whole plane, the half-plane would also hide everything behind the ego
    and between the ego and the car, where no line of sight crosses it; in a street of parked cars the
    half-planes of the two kerbs then hide every other vehicle and pedestrian. So a point nearer than the
    box along the sight line (the least projection of its corners) is visible. One straight line per
    occluder still shows: beyond the box the whole side is hidden (past any reach), and once the ego has
    passed the car's head the line hides ground ahead of the car the ego does see. A box without area,
    or with the ego inside, hides nothing.

    Attributes:
        region_reach: metres that the t = 0 regions (:meth:`regions`) extend beyond the tangent corners.
            Eq. 2 bounds no region of its own, so a pedestrian nobody has seen is placed in the part of
            each shadow behind the box: the box's occlusion polygon, which lies inside it.
    """

    region_reach: float = 20.0

    def __post_init__(self) -> None:
        if not self.region_reach > 0:
            raise ValueError(f"LineOfSight.region_reach must be positive, got {self.region_reach}")

    def occluders(self, boxes: jax.Array, valid: jax.Array) -> BoxOccluders:
        return BoxOccluders(boxes, valid)

    def field(self, ego: jax.Array, occluders: BoxOccluders) -> SightLines:
        """The sight line of every box [K] from ``ego`` [2]."""
        corners, near, ok = jax.vmap(_sight_line, in_axes=(None, 0))(ego, occluders.boxes)
        return SightLines(ego, corners, occluders.boxes[:, :2], near, ok & occluders.valid)

    def hidden(self, field: SightLines, points: jax.Array, owner: jax.Array | None = None) -> jax.Array:
        """[P] bool for ``points`` [P, 2]."""
        return line_of_sight_hidden(field.ego, field.corners, field.inside, field.valid, points, owner, field.near)

    def detection_probability(self, field: SightLines, points: jax.Array,
                              owner: jax.Array | None = None) -> jax.Array:
        """[P] bool: ``~hidden`` (a deterministic rule)."""
        return ~self.hidden(field, points, owner)

    def regions(self, ego: jax.Array, occluders: BoxOccluders) -> Polygons:
        """The occlusion polygons of the boxes with reach ``region_reach`` (class docstring)."""
        return occlusion_polygons(ego, occluders.boxes, occluders.valid, self.region_reach)


# --------------------------------------------------------------------------------------------------
# OcclusionPolygons: JAX


def _polygon(ego: jax.Array, box: jax.Array, reach: float) -> tuple[jax.Array, jax.Array]:
    """The occlusion polygon of one box [5] seen from ``ego`` [2]; see :class:`Polygons`. Vertices are
    computed relative to the ego and shifted back last."""
    view = _box_view(ego, box)
    c, s = view.c, view.s

    # x and y apart, not [2]-vectors: with vectors (and jnp.linalg.norm, a reduction) XLA's CPU code for
    # a batch of frames is slower
    def world(u: jax.Array, v: jax.Array) -> tuple[jax.Array, jax.Array]:
        return c * u - s * v, s * u + c * v

    def far(u: jax.Array, v: jax.Array) -> tuple[jax.Array, jax.Array]:
        # the corner pushed `reach` metres further along its sight line from the ego
        scale = 1.0 + reach * jax.lax.rsqrt(u * u + v * v)
        return world(scale * u, scale * v)

    relative = jnp.stack([jnp.stack(v) for v in (world(view.lx, view.ly), world(view.mx, view.my),
                                                 world(view.rx, view.ry), far(view.rx, view.ry),
                                                 far(view.lx, view.ly))])
    return relative + ego, _casts_shadow(box, view)


def occlusion_polygons(ego: jax.Array, boxes: jax.Array, valid: jax.Array | None = None,
                       reach: float = 20.0) -> Polygons:
    """The occlusion polygon of every box [K, 5] seen from ``ego`` [2] (metres); ``valid`` [K] bool
    masks boxes out (padding, the target itself). Vmap over a leading time axis for sequences."""
    vertices, ok = jax.vmap(_polygon, in_axes=(None, 0, None))(ego, boxes, reach)
    if valid is not None:
        ok = ok & valid
    return Polygons(vertices, ok)


def polygon_halfplanes(polygons: Polygons) -> jax.Array:
    """[..., K, E, 3] half-planes (a, b, c) of every polygon: p is strictly inside polygon k iff
    ``a p_x + b p_y + c > 0`` for all its E edges, i.e. strictly left of each counter-clockwise edge.

    ``a p_x + b p_y + c`` is cross(edge, p - vertex) as a linear function of p, with the constants
    computed once per polygon, so that each point-edge test is two multiply-adds and a compare. Every
    edge of an invalid polygon is (0, 0, -1), which no point passes."""
    v = polygons.vertices
    edges = jnp.roll(v, -1, axis=-2) - v
    a, b = -edges[..., 1], edges[..., 0]
    c = -(a * v[..., 0] + b * v[..., 1])
    ok = polygons.valid[..., None]
    c = jnp.where(ok, c, -1.0)
    a = jnp.where(ok, a, 0.0)
    b = jnp.where(ok, b, 0.0)
    return jnp.stack([a, b, c], -1)


def points_inside_halfplanes(points: jax.Array, planes: jax.Array) -> jax.Array:
    """[..., K, P] bool: point p [P, 2] strictly inside convex region k of ``planes`` [..., K, E, 3]
    (every ``a p_x + b p_y + c > 0``; :func:`polygon_halfplanes`).

    Laid out regions x edges x points, points last, so that XLA vectorises over the points, and ``all``
    over the edges' compares rather than ``min`` over their values: XLA's CPU float min-reduction is the
    slow path here (bench/README.md, the visibility entries)."""
    value = planes[..., 0, None] * points[:, 0] + planes[..., 1, None] * points[:, 1] + planes[..., 2, None]
    return jnp.all(value > 0.0, axis=-2)


def points_in_polygons(polygons: Polygons, points: jax.Array) -> jax.Array:
    """[P, K] bool: point p strictly inside polygon k (strictly left of its every valid edge).

    ``points`` [P, 2]; invalid polygons contain nothing."""
    return points_inside_halfplanes(points, polygon_halfplanes(polygons)).T


def points_hidden(polygons: Polygons, points: jax.Array, owner: jax.Array | None = None) -> jax.Array:
    """[P] bool: point p inside any polygon. ``owner`` [P] int: index of the box a point belongs to
    (its own box does not hide it), -1 for none."""
    inside = points_inside_halfplanes(points, polygon_halfplanes(polygons))  # [K, P]: points last
    return jnp.any(_not_owned(inside, owner), axis=0)


@dataclass(frozen=True)
class OcclusionPolygons:
    """For every occluding box, the convex polygon spanned by the box and the two points where the
    sight lines through its tangent corners reach ``reach`` metres beyond those corners; a point is
    hidden iff it lies strictly inside some polygon. Its field is the step's :class:`Polygons`.

    Attributes:
        reach: metres the shadow extends beyond the tangent corners (default 20).
    """

    reach: float = 20.0

    def __post_init__(self) -> None:
        if not self.reach > 0:
            raise ValueError(f"OcclusionPolygons.reach must be positive, got {self.reach}")

    def occluders(self, boxes: jax.Array, valid: jax.Array) -> BoxOccluders:
        return BoxOccluders(boxes, valid)

    def field(self, ego: jax.Array, occluders: BoxOccluders) -> Polygons:
        """The occlusion polygon [K] of every box seen from ``ego`` [2]."""
        return occlusion_polygons(ego, occluders.boxes, occluders.valid, self.reach)

    def hidden(self, field: Polygons, points: jax.Array, owner: jax.Array | None = None) -> jax.Array:
        """[P] bool for ``points`` [P, 2] (:func:`points_hidden`)."""
        return points_hidden(field, points, owner)

    def detection_probability(self, field: Polygons, points: jax.Array,
                              owner: jax.Array | None = None) -> jax.Array:
        """[P] bool: ``~hidden`` (a deterministic rule)."""
        return ~self.hidden(field, points, owner)

    def regions(self, ego: jax.Array, occluders: BoxOccluders) -> Polygons:
        """The polygons themselves: what the boxes hide is where a pedestrian nobody has seen can be."""
        return self.field(ego, occluders)


# --------------------------------------------------------------------------------------------------
# OcclusionPolygons: shapely (construction, validation, plotting)


def shapely_polygons(ego: np.ndarray, boxes: np.ndarray, valid: np.ndarray | None = None,
                     reach: float = 20.0) -> list[shapely.Polygon | None]:
    """The occlusion polygon of every box [K, 5] from ``ego`` [2], built with shapely; None where the
    box is masked, has no area, or contains the ego. The tangent corners are the ego's neighbours on
    the convex hull of the ego and the box corners. Points within :data:`BOUNDARY_TOLERANCE` of an
    edge may be classified differently from :func:`occlusion_polygons` (float rounding on the edge);
    everywhere else the two agree exactly."""
    ego = np.asarray(ego, dtype=np.float64)
    boxes = np.asarray(boxes, dtype=np.float64)
    corners = box_corners_numpy(boxes)
    out: list[shapely.Polygon | None] = []
    for k in range(boxes.shape[0]):
        box = shapely.Polygon(corners[k])
        if (valid is not None and not valid[k]) or box.area <= 0 or box.covers(shapely.Point(ego)):
            out.append(None)
            continue
        hull = shapely.MultiPoint(np.vstack([ego[None], corners[k]])).convex_hull
        ring = np.asarray(hull.exterior.coords)[:-1]
        i = int(np.argmin(np.linalg.norm(ring - ego, axis=1)))
        tangents = ring[(i - 1) % len(ring)], ring[(i + 1) % len(ring)]
        far = [t + reach * (t - ego) / np.linalg.norm(t - ego) for t in tangents]
        out.append(shapely.MultiPoint(np.vstack([corners[k], far])).convex_hull)
    return out


def shapely_hidden(ego: np.ndarray, boxes: np.ndarray, points: np.ndarray, valid: np.ndarray | None = None,
                   reach: float = 20.0) -> np.ndarray:
    """[P] bool: point inside (interior, not boundary) any shapely occlusion polygon."""
    points = np.asarray(points, dtype=np.float64)
    hidden = np.zeros(points.shape[0], dtype=bool)
    for polygon in shapely_polygons(ego, boxes, valid, reach):
        if polygon is not None:
            hidden |= shapely.contains_xy(polygon, points[:, 0], points[:, 1])
    return hidden
