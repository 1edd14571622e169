"""Visibility: what a sensor at the ego can see past the other vehicles' boxes.

Two sub-models with one interface, ``hidden(ego, occluders, points) -> [P] bool`` (and
``hidden_over_time`` vmapped over steps), so the pedestrian models take either as ``visibility=``:

- :class:`LineOfSight`: the paper's eq. 2. A pedestrian is visible when it lies on the far side of the
  line through the ego and the occluder's corner (the side away from the occluder). The paper writes
  the line as a slope, ``y_p > y_e + (y_c - y_e) / (x_c - x_e) (x_p - x_e)``, which divides by zero
  when the ego and the corner share an x coordinate and flips meaning for an occluder on the other
  side of the road. Here it is a segment-intersection test: the point is hidden iff the segment from
  the point to a reference point inside the occluder does *not* cross the sight line, i.e. both lie on
  the same side of it. Only orientation signs (2-D cross products) are used: no division.
- :class:`OcclusionPolygons`: for every occluding box, the convex polygon spanned by the box and the
  two points where the sight lines through its extreme (tangent) corners reach ``reach`` metres beyond
  those corners. A point is hidden iff it lies strictly inside some polygon, i.e. strictly left of every
  counter-clockwise edge. :func:`occlusion_polygons` / :func:`points_hidden` are the JAX
  implementation (pure, jit-able, vmapped over points, polygons and steps);
  :func:`shapely_polygons` / :func:`shapely_hidden` build the same polygons with shapely for
  validation and plotting, by an independent route (tangent corners from the convex hull of the ego
  and the box). Points within :data:`BOUNDARY_TOLERANCE` of a polygon edge may be classified
  differently by the two (float rounding on the edge); everywhere else they agree exactly.

Geometry conventions: a box is ``[cx, cy, heading, length, width]`` (metres, radians counter-clockwise
from +x; length along the heading). Corners are listed counter-clockwise. The visibility models are
deterministic geometry: they emit no sample sites.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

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


# --------------------------------------------------------------------------------------------------
# LineOfSight (eq. 2)


def line_of_sight_hidden(ego: jax.Array, corners: jax.Array, inside: jax.Array, valid: jax.Array,
                         points: jax.Array) -> jax.Array:
    """[P] bool: the paper's eq. 2 against K occluders, hidden iff hidden by any.

    A point is hidden by occluder k when it lies strictly on the occluder's side of the line through
    the ego and the corner: the orientation of (ego, corner, point) has the sign of (ego, corner,
    inside). Points exactly on the line count as visible, as in eq. 2's strict inequality.

    Args:
        ego: [2] sensor position (metres).
        corners: [K, 2] each occluder's corner the sight line grazes.
        inside: [K, 2] a point inside each occluder (its centre): it says which side is the shadow.
        valid: [K] bool, occluders to use.
        points: [P, 2] query points.
    """
    ray = corners - ego  # [K, 2]
    side_occluder = cross2(ray, inside - ego)  # [K]
    side_point = cross2(ray[None], points[:, None] - ego)  # [P, K]
    same = (side_point * side_occluder[None]) > 0
    return jnp.any(same & valid[None], axis=1)


class CornerOccluders(NamedTuple):
    """Occluders of :class:`LineOfSight`: ``corners`` [..., K, 2], ``inside`` [..., K, 2], ``valid`` [..., K]."""

    corners: jax.Array
    inside: jax.Array
    valid: jax.Array


@dataclass(frozen=True)
class LineOfSight:
    """The paper's eq. 2 line-of-sight test (see :func:`line_of_sight_hidden`); occluders are
    :class:`CornerOccluders`."""

    def hidden(self, ego: jax.Array, occluders: CornerOccluders, points: jax.Array) -> jax.Array:
        """[P] bool for ``ego`` [2] and ``points`` [P, 2]."""
        return line_of_sight_hidden(ego, occluders.corners, occluders.inside, occluders.valid, points)

    def hidden_over_time(self, ego: jax.Array, occluders: CornerOccluders, points: jax.Array) -> jax.Array:
        """[T, P] bool for ``ego`` [T, 2], occluders with a leading [T] and ``points`` [T, P, 2]."""
        return jax.vmap(self.hidden)(ego, occluders, points)


# --------------------------------------------------------------------------------------------------
# OcclusionPolygons: JAX


class Polygons(NamedTuple):
    """Convex occlusion polygons, counter-clockwise.

    Attributes:
        vertices: [..., K, 5, 2] metres. Edge i runs from vertex i to vertex i + 1 (mod 5); when the
            ego sees a single face of the box the second vertex is that face's midpoint (a straight
            angle), so that every polygon has five proper edges and no edge needs a mask.
        valid: [..., K] bool: the box is a real occluder (positive extent, ego outside it, caller's mask).
    """

    vertices: jax.Array
    valid: jax.Array


def _polygon(ego: jax.Array, box: jax.Array, reach: float) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The occlusion polygon of one box [5] seen from ``ego`` [2]; see :class:`Polygons`.

    Worked in the box's frame, where the faces the ego sees follow from which of the eight regions
    around the box it is in: beyond one end or side (``|e_x| > l/2`` or ``|e_y| > w/2``, not both) it sees
    that face, whose two corners are the tangent corners; beyond a corner (both) it sees the two faces
    that meet there, and the tangent corners are that corner's two neighbours. So the tangents come
    from the ego's signs in that frame, with no search over the corners: one cosine and sine, a handful
    of selects, and every quantity elementwise over a ``vmap`` of boxes. Measured against a search
    (six corner crosses, then a select chain per vertex): a 100-frame batch about 10 % faster, the same
    polygons. Vertices are computed relative to the ego and shifted back last."""
    c, s = jnp.cos(box[2]), jnp.sin(box[2])
    half_l, half_w = 0.5 * box[3], 0.5 * box[4]
    dx, dy = ego[0] - box[0], ego[1] - box[1]
    ex, ey = c * dx + s * dy, c * dy - s * dx  # the ego in the box frame, metres
    # The barriers keep what every vertex shares computed once: without them XLA's CPU backend fuses
    # each output coordinate on its own and re-derives the rotation and the tangents inside every
    # fusion (measured: 2.2 -> 1.0-1.2 us per 50-box frame, 6.4 -> 5.3 us per frame with the test).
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

    # x and y apart, not [2]-vectors: with vectors (and jnp.linalg.norm, a reduction) a batch of frames
    # measured about 25 % slower
    def world(u: jax.Array, v: jax.Array) -> tuple[jax.Array, jax.Array]:
        return c * u - s * v, s * u + c * v

    def far(u: jax.Array, v: jax.Array) -> tuple[jax.Array, jax.Array]:
        # the corner pushed `reach` metres further along its sight line from the ego
        scale = 1.0 + reach * jax.lax.rsqrt(u * u + v * v)
        return world(scale * u, scale * v)

    relative = jnp.stack([jnp.stack(v) for v in (world(lx, ly), world(mx, my), world(rx, ry), far(rx, ry),
                                                 far(lx, ly))])
    # The box must have an area and the ego must be outside it, or there is no shadow to speak of.
    ok = (box[3] > 0) & (box[4] > 0) & ((jnp.abs(ex) > half_l) | (jnp.abs(ey) > half_w))
    return relative + ego, ok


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

    Laid out regions x edges x points, points last, so that XLA vectorises over the points (2-4x faster
    on CPU than points first), and ``all`` over the edges' compares rather than ``min`` over their values:
    XLA's CPU float min-reduction is the slow path here (3-5x slower in float32, 7-13x in float64, for
    50 polygons x 200 points on the 2-core machine)."""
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
    if owner is not None:
        inside = inside & (owner[None, :] != jnp.arange(inside.shape[0])[:, None])
    return jnp.any(inside, axis=0)


class BoxOccluders(NamedTuple):
    """Occluders of :class:`OcclusionPolygons`: ``boxes`` [..., K, 5], ``valid`` [..., K] bool."""

    boxes: jax.Array
    valid: jax.Array


@dataclass(frozen=True)
class OcclusionPolygons:
    """Occlusion polygons of oriented boxes (module docstring).

    Attributes:
        reach: metres the shadow extends beyond the tangent corners (default 20).
    """

    reach: float = 20.0

    def __post_init__(self) -> None:
        if not self.reach > 0:
            raise ValueError(f"OcclusionPolygons.reach must be positive, got {self.reach}")

    def polygons(self, ego: jax.Array, occluders: BoxOccluders) -> Polygons:
        return occlusion_polygons(ego, occluders.boxes, occluders.valid, self.reach)

    def hidden(self, ego: jax.Array, occluders: BoxOccluders, points: jax.Array,
               owner: jax.Array | None = None) -> jax.Array:
        """[P] bool for ``ego`` [2], occluders [K, ...], ``points`` [P, 2] (``owner``: :func:`points_hidden`)."""
        return points_hidden(self.polygons(ego, occluders), points, owner)

    def hidden_over_time(self, ego: jax.Array, occluders: BoxOccluders, points: jax.Array,
                         owner: jax.Array | None = None) -> jax.Array:
        """[T, P] bool for ``ego`` [T, 2], occluders with a leading [T], ``points`` [T, P, 2] or [P, 2]."""
        points_axis = 0 if points.ndim == 3 else None
        if owner is None:
            return jax.vmap(self.hidden, in_axes=(0, 0, points_axis))(ego, occluders, points)
        return jax.vmap(self.hidden, in_axes=(0, 0, points_axis, None))(ego, occluders, points, owner)


# --------------------------------------------------------------------------------------------------
# OcclusionPolygons: shapely (construction, validation, plotting)


def shapely_polygons(ego: np.ndarray, boxes: np.ndarray, valid: np.ndarray | None = None,
                     reach: float = 20.0) -> list[shapely.Polygon | None]:
    """The occlusion polygon of every box [K, 5] from ``ego`` [2], built with shapely; None where the
    box is masked, has no area, or contains the ego. The tangent corners are the ego's neighbours on
    the convex hull of the ego and the box corners."""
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
