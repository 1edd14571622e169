"""Visibility: the JAX occlusion polygons agree with the shapely construction on random boxes and
points; LineOfSight is the paper's eq. 2 without its division, its sight line through the farther
tangent corner of each box; both answer the one protocol (field, hidden, detection probability,
regions), and what the polygons hide line of sight hides too."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely

from navsds.models.visibility import (
    BOUNDARY_TOLERANCE,
    BoxOccluders,
    LineOfSight,
    OcclusionPolygons,
    box_corners_numpy,
    hidden_over_time,
    line_of_sight_hidden,
    occlusion_polygons,
    points_in_polygons,
    shapely_hidden,
    shapely_polygons,
)


def _random_boxes(rng, n):
    return np.column_stack([rng.uniform(-30, 30, (n, 2)), rng.uniform(-np.pi, np.pi, n),
                            rng.uniform(0.5, 12.0, n), rng.uniform(0.4, 3.0, n)])


def test_jax_polygons_agree_with_shapely_on_20000_random_points_and_2000_boxes():
    rng = np.random.default_rng(0)
    n_box, n_pts, reach = 2000, 10, 20.0
    ego = rng.uniform(-5, 5, (n_box, 2))
    boxes = _random_boxes(rng, n_box)
    # Half the points around the box and its shadow, half anywhere: both classes well represented.
    direction = boxes[:, :2] - ego
    stretch = (1 + reach / np.linalg.norm(direction, axis=1))[:, None, None]
    along = rng.uniform(0.0, 2.0, (n_box, n_pts // 2, 1)) * stretch
    near = ego[:, None] + along * direction[:, None] + rng.normal(0, 3.0, (n_box, n_pts // 2, 2))
    far = rng.uniform(-60, 60, (n_box, n_pts - n_pts // 2, 2))
    points = np.concatenate([near, far], axis=1)
    inside = jax.jit(jax.vmap(lambda e, b, p: points_in_polygons(occlusion_polygons(e, b[None], reach=reach), p)[:, 0]))
    got = np.asarray(inside(jnp.asarray(ego), jnp.asarray(boxes), jnp.asarray(points)))
    want = np.zeros_like(got)
    on_edge = np.zeros_like(got)
    used = 0
    for k in range(n_box):
        polygon = shapely_polygons(ego[k], boxes[k:k + 1], reach=reach)[0]
        if polygon is None:  # the ego is inside the box: no shadow, and the JAX side must agree
            assert not got[k].any()
            on_edge[k] = True
            continue
        assert polygon.is_valid
        used += 1
        want[k] = shapely.contains_xy(polygon, points[k, :, 0], points[k, :, 1])
        on_edge[k] = shapely.distance(polygon.exterior, shapely.points(points[k])) < BOUNDARY_TOLERANCE
    away = ~on_edge
    assert used >= 1950 and away.sum() >= 19_500
    assert want[away].sum() > 1500 and (~want[away]).sum() > 1500  # both answers common: no trivial pass
    np.testing.assert_array_equal(got[away], want[away])


@pytest.mark.parametrize("ego", [(0.0, 1.0), (0.0, -1.0), (10.0, 6.0), (12.0, 6.0), (8.0, -5.0), (20.0, -1.0),
                                 (20.0, 0.0), (3.0, 3.0)])
@pytest.mark.parametrize("length_width", [(4.0, 2.0), (2.0, 4.0)])
def test_an_ego_on_a_face_line_gets_shapelys_polygon(ego, length_width):
    # A sight line through two corners at once (the ego on the extension of a face): the tie that random
    # boxes never produce, and where "the tangent corner" could be either (the farther one is meant: the
    # shadow then reaches `reach` beyond the whole box). Axis-aligned so that the tie is exact in floats.
    box = np.array([[10.0, 0.0, 0.0, *length_width]])
    xs, ys = np.meshgrid(np.linspace(-10, 40, 101) + 0.013, np.linspace(-20, 20, 81) + 0.007)
    points = np.column_stack([xs.ravel(), ys.ravel()])
    polygon = shapely_polygons(np.array(ego), box, reach=20.0)[0]
    away = shapely.distance(polygon.exterior, shapely.points(points)) > 1e-3
    model = OcclusionPolygons(20.0)
    field = model.field(jnp.array(ego), BoxOccluders(jnp.asarray(box), jnp.ones(1, bool)))
    got = np.asarray(model.hidden(field, jnp.asarray(points)))
    want = shapely_hidden(np.array(ego), box, points, reach=20.0)
    assert want[away].sum() > 50
    np.testing.assert_array_equal(got[away], want[away])


def test_hidden_over_time_matches_shapely_with_many_boxes_per_step():
    rng = np.random.default_rng(1)
    t, k, p = 6, 8, 300
    ego = rng.uniform(-3, 3, (t, 2))
    boxes = np.stack([_random_boxes(rng, k) for _ in range(t)])
    valid = rng.random((t, k)) < 0.8
    points = rng.uniform(-50, 50, (t, p, 2))
    model = OcclusionPolygons(reach=15.0)
    occluders = BoxOccluders(jnp.asarray(boxes), jnp.asarray(valid))
    got = np.asarray(jax.jit(lambda *a: hidden_over_time(model, *a))(jnp.asarray(ego), occluders, jnp.asarray(points)))
    for s in range(t):
        want = shapely_hidden(ego[s], boxes[s], points[s], valid[s], reach=15.0)
        assert want.any()
        np.testing.assert_array_equal(got[s], want)


def _hidden(model, ego, occ, points, owner=None):
    return model.hidden(model.field(jnp.asarray(ego), occ), points, owner)


@pytest.mark.parametrize("model", [OcclusionPolygons(reach=20.0), LineOfSight()])
def test_a_box_ahead_hides_the_points_behind_it(model):
    occ = BoxOccluders(jnp.array([[10.0, 0.0, 0.3, 2.0, 2.0]]), jnp.array([True]))
    points = jnp.array([[15.0, 0.0], [25.0, 0.0], [40.0, 0.0], [15.0, 6.0], [5.0, 0.0], [10.0, 0.0]])
    hidden = _hidden(model, jnp.zeros(2), occ, points)
    # the polygons stop at the reach, line of sight's shadow does not; both start at the box
    los = isinstance(model, LineOfSight)
    np.testing.assert_array_equal(hidden, [True, True, los, False, False, True])
    # its own box does not hide a point that belongs to it
    assert not _hidden(model, jnp.zeros(2), occ, points[-1:], owner=jnp.array([0]))[0]
    # an ego inside the box, a masked box and a box without extent hide nothing
    assert not _hidden(model, jnp.array([10.2, 0.1]), occ, points).any()
    assert not _hidden(model, jnp.zeros(2), occ._replace(valid=jnp.array([False])), points).any()
    flat = BoxOccluders(jnp.array([[10.0, 0.0, 0.0, 0.0, 2.0]]), jnp.array([True]))
    assert not _hidden(model, jnp.zeros(2), flat, points).any()
    # a deterministic rule: the detection probability is the indicator of what is not hidden
    field = model.field(jnp.zeros(2), occ)
    detected = model.detection_probability(field, points)
    assert detected.dtype == jnp.bool_
    np.testing.assert_array_equal(detected, ~hidden)


def test_reach_must_be_positive():
    with pytest.raises(ValueError, match="reach"):
        OcclusionPolygons(reach=0.0)
    with pytest.raises(ValueError, match="region_reach"):
        LineOfSight(region_reach=-1.0)


def _eq2_slope_form(ego, corner, point, occluder_side):
    """Eq. 2 as the paper writes it (ego driving east): visible iff above the sight line for an
    occluder on the right (south), below it for one on the left (north)."""
    slope = (corner[1] - ego[1]) / (corner[0] - ego[0])
    line = ego[1] + slope * (point[:, 0] - ego[0])
    return point[:, 1] > line if occluder_side == "south" else point[:, 1] < line


@pytest.mark.parametrize("side", ["south", "north"])
def test_line_of_sight_is_eq2_for_an_occluder_on_either_side(side):
    rng = np.random.default_rng(2)
    sign = -1.0 if side == "south" else 1.0
    for _ in range(50):
        ego = np.array([rng.uniform(-30, 0), 0.0])
        corner = np.array([rng.uniform(2, 30), sign * rng.uniform(2, 4)])
        ray = (corner - ego) / np.linalg.norm(corner - ego)
        # the car lies on the far side of the sight line from the road (the side eq. 2 calls hidden)
        centre = corner + 0.5 * ray + sign * np.array([-ray[1], ray[0]]) * np.sign(ray[0])
        points = rng.uniform(-40, 40, (200, 2))
        hidden = line_of_sight_hidden(jnp.asarray(ego), jnp.asarray(corner[None]), jnp.asarray(centre[None]),
                                      jnp.array([True]), jnp.asarray(points))
        np.testing.assert_array_equal(~np.asarray(hidden), _eq2_slope_form(ego, corner, points, side))


def test_line_of_sight_has_no_division_when_ego_and_corner_share_x():
    points = jnp.array([[8.0, -10.0], [2.0, -10.0], [5.0, -10.0]])
    hidden = jax.jit(line_of_sight_hidden)(jnp.array([5.0, 0.0]), jnp.array([[5.0, -3.0]]), jnp.array([[7.0, -4.0]]),
                                           jnp.array([True]), points)  # vertical sight line x = 5
    np.testing.assert_array_equal(hidden, [True, False, False])
    # the same through the protocol: a box below the ego whose farther tangent corner is straight below it
    los = LineOfSight()
    occ = BoxOccluders(jnp.array([[6.0, -5.0, 0.0, 2.0, 4.0]]), jnp.array([True]))  # corners x 5..7, y -7..-3
    field = jax.jit(los.field)(jnp.array([5.0, 0.0]), occ)
    np.testing.assert_allclose(field.corners, [[5.0, -7.0]])  # (5, -3) is the nearer tangent corner
    np.testing.assert_array_equal(los.hidden(field, points), [True, False, False])


def test_line_of_sight_grazes_the_farther_tangent_corner():
    # the paper's setting: the ego approaches a car parked beside its lane; the farther tangent corner is
    # the car's front corner by the road, and the road ahead stays in view
    los = LineOfSight()
    occ = BoxOccluders(jnp.array([[10.0, -4.6, 0.0, 4.5, 1.9]]), jnp.array([True]))
    ego = jnp.array([-30.0, -1.75])
    field = los.field(ego, occ)
    np.testing.assert_allclose(field.corners, [[12.25, -3.65]], atol=1e-12)
    ahead, road_ahead, behind_the_car, far_kerb, behind_the_ego = (
        [13.0, -4.5], [50.0, -1.75], [9.0, -6.0], [80.0, -8.0], [-40.0, -3.0])
    hidden = los.hidden(field, jnp.array([ahead, road_ahead, behind_the_car, far_kerb, behind_the_ego]))
    # beyond the car along the sight line its whole side is hidden, past any reach; behind the ego, where
    # eq. 2's half-plane also reaches, no line of sight crosses the car
    np.testing.assert_array_equal(hidden, [True, False, True, True, False])
    whole_half_plane = line_of_sight_hidden(ego, field.corners, field.inside, field.valid, jnp.array([behind_the_ego]))
    assert bool(whole_half_plane[0])
    # the other tangent corner's line would hide the road ahead
    other = line_of_sight_hidden(ego, jnp.array([[7.75, -5.55]]), jnp.array([[10.0, -4.6]]), jnp.array([True]),
                                 jnp.array([road_ahead]))
    assert bool(other[0])


def test_where_a_box_spans_less_than_a_right_angle_its_polygon_lies_in_line_of_sights_shadow():
    # the polygon is the convex hull of the box and the two far points: every vertex is on the sight line's
    # shadow side (the line grazes one of its tangent corners) and, when the two tangent rays make less than
    # a right angle, no nearer along the sight line than the box itself. So there the polygons' hidden set
    # is inside line of sight's (up to rounding on the line), and so are its regions, the polygons; a box
    # close beside the ego, spanning more, is where one straight line cannot follow the shadow
    rng = np.random.default_rng(3)
    n_box = 300
    ego = rng.uniform(-5, 5, (n_box, 2))
    boxes = _random_boxes(rng, n_box)
    # half the points around the box and its shadow, half anywhere
    direction = (boxes[:, :2] - ego)[:, None]
    near = ego[:, None] + rng.uniform(0.5, 3.0, (n_box, 20, 1)) * direction + rng.normal(0, 3.0, (n_box, 20, 2))
    points = np.concatenate([near, rng.uniform(-60, 60, (n_box, 20, 2))], axis=1)
    polygons, los = OcclusionPolygons(20.0), LineOfSight(region_reach=20.0)

    @jax.jit
    def answers(e, b, p):
        occ = BoxOccluders(b[None], jnp.ones(1, bool))
        field = los.field(e, occ)
        regions = los.regions(e, occ)
        inside = points_in_polygons(regions, p)[:, 0]
        return polygons.hidden(polygons.field(e, occ), p), los.hidden(field, p), inside, field.corners[0]

    poly, sight, in_region, corner = (np.asarray(a) for a in jax.vmap(answers)(ego, boxes, points))
    # the tangent corners, found independently: the ego's neighbours on the convex hull of ego and box
    corners = box_corners_numpy(boxes)
    narrow = np.zeros(n_box, bool)
    for k in range(n_box):
        if shapely.Polygon(corners[k]).covers(shapely.Point(ego[k])):
            continue
        ring = np.asarray(shapely.MultiPoint(np.vstack([ego[k], corners[k]])).convex_hull.exterior.coords)[:-1]
        i = int(np.argmin(np.linalg.norm(ring - ego[k], axis=1)))
        tangents = np.stack([ring[(i - 1) % len(ring)], ring[(i + 1) % len(ring)]])
        # line of sight's corner is the farther of the two
        farther = tangents[np.argmax(np.linalg.norm(tangents - ego[k], axis=1))]
        np.testing.assert_allclose(corner[k], farther, atol=1e-9)
        narrow[k] = np.dot(tangents[0] - ego[k], tangents[1] - ego[k]) > 0
    assert narrow.sum() > 250 and (~narrow).sum() > 0
    ray, rel = corner[:, None] - ego[:, None], points - ego[:, None]
    distance_to_line = np.abs(ray[..., 0] * rel[..., 1] - ray[..., 1] * rel[..., 0]) / np.linalg.norm(ray, axis=-1)
    on_line = distance_to_line < BOUNDARY_TOLERANCE
    poly, sight, on_line = poly[narrow], sight[narrow], on_line[narrow]
    assert poly.sum() > 500 and (sight & ~poly).sum() > 500  # both sets substantial, line of sight's larger
    assert not (poly & ~sight & ~on_line).any()
    # the regions the slots are placed in are the polygons
    np.testing.assert_array_equal(in_region[narrow], poly)


def test_hidden_over_time_of_either_rule_is_its_step_by_step_answer():
    rng = np.random.default_rng(4)
    t, k, p = 5, 6, 50
    ego = jnp.asarray(rng.uniform(-3, 3, (t, 2)))
    boxes = jnp.asarray(np.stack([_random_boxes(rng, k) for _ in range(t)]))
    valid = jnp.asarray(rng.random((t, k)) < 0.8)
    points = jnp.asarray(rng.uniform(-50, 50, (p, 2)))  # the same points at every step
    for model in (OcclusionPolygons(), LineOfSight()):
        occluders = model.occluders(boxes, valid)
        got = np.asarray(hidden_over_time(model, ego, occluders, points))
        for s in range(t):
            want = model.hidden(model.field(ego[s], model.occluders(boxes[s], valid[s])), points)
            np.testing.assert_array_equal(got[s], want)
        assert got.any() and not got.all()
