"""Visibility: the JAX occlusion polygons agree with the shapely construction on random boxes and
points; LineOfSight is the paper's eq. 2 without its division."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely

from navsds.models.visibility import (
    BOUNDARY_TOLERANCE,
    BoxOccluders,
    CornerOccluders,
    LineOfSight,
    OcclusionPolygons,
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
    got = np.asarray(OcclusionPolygons(20.0).hidden(jnp.array(ego), BoxOccluders(jnp.asarray(box), jnp.ones(1, bool)),
                                                    jnp.asarray(points)))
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
    got = np.asarray(jax.jit(model.hidden_over_time)(jnp.asarray(ego), occluders, jnp.asarray(points)))
    for s in range(t):
        want = shapely_hidden(ego[s], boxes[s], points[s], valid[s], reach=15.0)
        assert want.any()
        np.testing.assert_array_equal(got[s], want)


def test_a_box_ahead_hides_the_points_behind_it_up_to_the_reach():
    model = OcclusionPolygons(reach=20.0)
    occ = BoxOccluders(jnp.array([[10.0, 0.0, 0.3, 2.0, 2.0]]), jnp.array([True]))
    points = jnp.array([[15.0, 0.0], [25.0, 0.0], [40.0, 0.0], [15.0, 6.0], [5.0, 0.0], [10.0, 0.0]])
    hidden = model.hidden(jnp.zeros(2), occ, points)
    np.testing.assert_array_equal(hidden, [True, True, False, False, False, True])
    # its own box does not hide a point that belongs to it
    assert not model.hidden(jnp.zeros(2), occ, points[-1:], owner=jnp.array([0]))[0]
    # an ego inside the box, a masked box and a box without extent hide nothing
    assert not model.hidden(jnp.array([10.2, 0.1]), occ, points).any()
    assert not model.hidden(jnp.zeros(2), occ._replace(valid=jnp.array([False])), points).any()
    flat = BoxOccluders(jnp.array([[10.0, 0.0, 0.0, 0.0, 2.0]]), jnp.array([True]))
    assert not model.hidden(jnp.zeros(2), flat, points).any()


def test_reach_must_be_positive():
    with pytest.raises(ValueError, match="reach"):
        OcclusionPolygons(reach=0.0)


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
    los = LineOfSight()
    for _ in range(50):
        ego = np.array([rng.uniform(-30, 0), 0.0])
        corner = np.array([rng.uniform(2, 30), sign * rng.uniform(2, 4)])
        ray = (corner - ego) / np.linalg.norm(corner - ego)
        # the car lies on the far side of the sight line from the road (the side eq. 2 calls hidden)
        centre = corner + 0.5 * ray + sign * np.array([-ray[1], ray[0]]) * np.sign(ray[0])
        points = rng.uniform(-40, 40, (200, 2))
        hidden = los.hidden(jnp.asarray(ego), CornerOccluders(jnp.asarray(corner[None]), jnp.asarray(centre[None]),
                                                              jnp.array([True])), jnp.asarray(points))
        np.testing.assert_array_equal(~np.asarray(hidden), _eq2_slope_form(ego, corner, points, side))


def test_line_of_sight_has_no_division_when_ego_and_corner_share_x():
    los = LineOfSight()
    occ = CornerOccluders(jnp.array([[5.0, -3.0]]), jnp.array([[7.0, -4.0]]), jnp.array([True]))
    points = jnp.array([[8.0, -10.0], [2.0, -10.0], [5.0, -10.0]])
    hidden = jax.jit(los.hidden)(jnp.array([5.0, 0.0]), occ, points)  # vertical sight line x = 5
    np.testing.assert_array_equal(hidden, [True, False, False])
