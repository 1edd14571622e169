"""PDA slots: numpyro's enumeration of one step equals a brute-force sum over every (existence,
component, association); samples only flag existing visible slots; the polygon priors, Gaussian sums,
dynamics and half-plane tests do what they say."""

import itertools
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely
from numpyro import handlers
from numpyro.infer import TraceEnum_ELBO
from scipy.stats import norm

from navsds.models.association import (
    PDA,
    ConstantPosition,
    ConstantVelocity,
    PedestrianSlots,
    SlotPrior,
    box_halfplanes,
    gaussian_sum,
    points_in_boxes,
    polygon_slot_gaussians,
)
from navsds.models.scene import EgoMotion, ObservedObjects, SceneModel, StepInputs
from navsds.models.visibility import (
    BOUNDARY_TOLERANCE,
    box_corners_numpy,
    occlusion_polygons,
    points_hidden,
    points_inside_halfplanes,
    polygon_halfplanes,
    shapely_polygons,
)

EGO = (-5.0, -1.75)
BOX = (2.0, -4.6, 0.0, 4.5, 1.9)  # a parked car; its shadow runs east-south-east of it
# slot priors: in the shadow (part of it visible), on the open north side, further into the shadow
SLOT_MEANS = ((6.0, -4.5), (0.0, 3.0), (12.0, -7.5))
SLOT_COVS = (((2.0, 0.3), (0.3, 1.0)), ((1.0, 0.0), (0.0, 0.5)), ((1.5, -0.2), (-0.2, 0.8)))


def tiny_case(num_slots, flag, obs, spread=1.0, points_per_axis=2, dynamics=None, obs_std=0.4, p_false=0.05,
              visibility_points=1):
    """One step, one occluding box, ``num_slots`` slots with the priors above (the prior is given, not
    fitted, so each case controls where the slots are), observation slots ``flag`` / ``obs``."""
    pda = PDA(num_obs_slots=len(flag), obs_std=obs_std, p_detect=0.9, p_false=p_false, clutter_std=10.0)
    slots = PedestrianSlots(
        dynamics=dynamics or ConstantPosition(),
        association=pda,
        slots_per_region=num_slots,
        points_per_axis=points_per_axis,
        spread=spread,
        prior_exists=0.4,
        visibility_points=visibility_points,
    )
    model = SceneModel(slots, num_objects=1, ego=EgoMotion(std=0.5), objects=ObservedObjects(std=0.2))
    ego = jnp.asarray(EGO)
    inputs = StepInputs(
        ego - jnp.array([0.8, 0.0]),
        jnp.array([8.0, 0.0]),
        ego,
        jnp.asarray([BOX]),
        jnp.array([True]),
        jnp.asarray(flag, float),
        jnp.asarray(obs, float),
    )
    logit = jnp.log(0.4) - jnp.log(0.6) + jnp.array([0.0, 0.3, -0.2])[:num_slots]
    prior = SlotPrior(logit, jnp.asarray(SLOT_MEANS[:num_slots]), jnp.asarray(SLOT_COVS[:num_slots]))
    if dynamics is not None:
        mean, cov = dynamics.initial(prior.mean, prior.cov)
        prior = prior._replace(mean=mean, cov=cov)
    return model, inputs, prior


@partial(jax.jit, static_argnums=0)
def _geometry(model, inputs, prior):
    """(node positions [M, K, 2], log weights [M, K], node visible [M, K], ego + object log density),
    jitted: one compile beats eager dispatch of every op."""
    comps = model.pedestrians.components(prior, inputs.boxes, inputs.box_observed)
    pos = comps.nodes[..., :2]
    visible = ~points_hidden(model.visibility_field(inputs), pos.reshape(-1, 2)).reshape(pos.shape[:2])
    return pos, comps.log_w, visible, model.constant_log_density(inputs)


def brute_force_log_evidence(model, inputs, prior):
    """log p(o) of one step of the exact model (spread = 1: positions on the nodes), summed in numpy
    over every (I, z, c), and the posterior weights of each configuration."""
    pda = model.pedestrians.association
    nodes, log_w, visible, constant = (np.asarray(a) for a in _geometry(model, inputs, prior))
    m, k = log_w.shape
    flag, y, ego = np.asarray(inputs.flag) > 0, np.asarray(inputs.obs), np.asarray(inputs.ego)
    p = 1 / (1 + np.exp(-np.asarray(prior.logit_exists)))
    n_obs = len(flag)
    # term[l, j, detectable, z]: log g(o_l | slot j at node z), the model docstring's formula
    hit = np.log(pda.p_detect) + norm.logpdf(y[:, None, None, :], nodes[None], pda.obs_std).sum(-1)  # [L, M, K]
    false = np.log(pda.p_false) + norm.logpdf(y, ego, pda.clutter_std).sum(-1)  # [L]
    pad = norm.logpdf(y, pda.padding, pda.obs_std).sum(-1)
    term = np.empty((n_obs, m, 2, k))
    term[:, :, 1] = np.where(flag[:, None, None], hit, np.log(1 - pda.p_detect) + pad[:, None, None])
    term[:, :, 0] = np.where(flag, false, np.log(1 - pda.p_false) + pad)[:, None, None]
    configs, values = [], []
    for exists in itertools.product([0, 1], repeat=m):
        for z in itertools.product(range(k), repeat=m):
            base = sum(np.log(p[j] if exists[j] else 1 - p[j]) + log_w[j, z[j]] for j in range(m))
            detectable = [int(exists[j] and visible[j, z[j]]) for j in range(m)]
            per_slot = np.array([[term[l_slot, j, detectable[j], z[j]] for j in range(m)] for l_slot in range(n_obs)])
            for c in itertools.product(range(m), repeat=n_obs):
                configs.append((exists, z, c))
                values.append(base - n_obs * np.log(m) + per_slot[np.arange(n_obs), list(c)].sum())
    values = np.array(values)
    total = np.logaddexp.reduce(values)
    return total + float(constant), configs, np.exp(values - total)


def enumerated_log_evidence(model, inputs, prior):
    elbo = TraceEnum_ELBO(max_plate_nesting=1)
    # jitted: one compile is cheaper than numpyro's and funsor's op-by-op dispatch of the enumeration
    loss = jax.jit(lambda i, p: elbo.loss(jax.random.PRNGKey(0), {}, model, lambda *a, **k: None, i, p))
    return -float(loss(inputs, prior))


CASES = [
    (1, [1, 0], [[6.3, -3.4], [0.0, 0.0]]),  # one slot, one report near its visible part
    (2, [1, 0, 1], [[6.3, -3.4], [0.0, 0.0], [0.4, 2.6]]),  # two reports, one per slot, an unflagged slot
    (3, [0, 0], [[0.0, 0.0], [0.0, 0.0]]),  # nothing seen: negative evidence only
]


@pytest.mark.parametrize(("num_slots", "flag", "obs"), CASES)
def test_enumeration_is_the_brute_force_sum(num_slots, flag, obs):
    model, inputs, prior = tiny_case(num_slots, flag, obs)
    visible = ~np.asarray(points_hidden(model.visibility_field(inputs), jnp.asarray(SLOT_MEANS)))
    assert visible.tolist() == [False, True, False]  # the cases mix hidden and visible slots
    want, _, _ = brute_force_log_evidence(model, inputs, prior)
    np.testing.assert_allclose(enumerated_log_evidence(model, inputs, prior), want, rtol=1e-10)


def test_pair_term_is_the_docstring_formula():
    rng = np.random.default_rng(2)
    pda = PDA(obs_std=0.3, p_detect=0.8, p_false=0.1, clutter_std=5.0, padding=-1.0)
    flag, obs, ego = rng.random(5) < 0.5, rng.normal(0, 3, (5, 2)), np.array([1.0, -2.0])
    detectable, positions = rng.random(4) < 0.5, rng.normal(0, 3, (4, 2))
    got = np.asarray(
        pda.slot_log_likelihood(
            jnp.asarray(flag, float),
            jnp.asarray(obs),
            jnp.asarray(ego),
            jnp.asarray(detectable),
            jnp.asarray(positions),
        )
    )
    for l_slot, m in itertools.product(range(5), range(4)):
        n_pos = norm.pdf(obs[l_slot], positions[m], 0.3).prod()
        kappa = norm.pdf(obs[l_slot], ego, 5.0).prod()
        d = float(detectable[m])
        if flag[l_slot]:
            want = d * 0.8 * n_pos + (1 - d) * 0.1 * kappa
        else:
            want = (d * 0.2 + (1 - d) * 0.9) * norm.pdf(obs[l_slot], -1.0, 0.3).prod()
        np.testing.assert_allclose(got[l_slot, m], np.log(want), rtol=1e-10)


def test_a_revealed_empty_slot_loses_existence_and_a_report_raises_it():
    # the exact posterior moves the way the model docstring says
    _, configs, w = brute_force_log_evidence(*tiny_case(2, [0, 0], [[0.0, 0.0], [0.0, 0.0]]))
    p_visible_slot = sum(wi for (exists, _, _), wi in zip(configs, w, strict=True) if exists[1])
    prior_visible = 1 / (1 + np.exp(-(np.log(0.4 / 0.6) + 0.3)))
    assert p_visible_slot < 0.8 * prior_visible
    _, configs, w = brute_force_log_evidence(*tiny_case(2, [1, 0], [[0.4, 2.6], [0.0, 0.0]]))
    assert sum(wi for (exists, _, _), wi in zip(configs, w, strict=True) if exists[1]) > 0.99


def test_sampled_reports_come_only_from_existing_visible_slots():
    model, inputs, prior = tiny_case(2, [0, 0, 0], np.zeros((3, 2)))
    pda = PDA(num_obs_slots=3, obs_std=0.05, p_detect=1 - 1e-9, p_false=1e-9)
    model = SceneModel(
        PedestrianSlots(association=pda, slots_per_region=2, points_per_axis=2, spread=0.8),
        num_objects=1,
        ego=EgoMotion(std=0.5),
        objects=ObservedObjects(std=0.2),
    )
    prior = prior._replace(logit_exists=jnp.zeros(2))

    @jax.jit
    def draw(key):
        trace = handlers.trace(handlers.seed(model, key)).get_trace(inputs, prior, observed=False)
        values = {name: site["value"] for name, site in trace.items() if site["type"] == "sample"}
        polygons = occlusion_polygons(values["scene/ego/position"], inputs.boxes, inputs.box_observed)
        states = jnp.stack([values[f"scene/slots/state_{j}"] for j in range(2)])
        return values, points_hidden(polygons, states)

    seen_flags = 0
    for seed in range(12):
        values, hidden = draw(jax.random.PRNGKey(seed))
        assoc, flag, obs = (np.asarray(values[f"scene/slots/pda/{n}"]) for n in ("assoc", "flag", "obs"))
        for l_slot in range(3):
            j = assoc[l_slot]
            detectable = bool(values[f"scene/slots/exists_{j}"]) and not bool(hidden[j])
            assert bool(flag[l_slot]) == detectable
            if detectable:
                assert np.linalg.norm(obs[l_slot] - np.asarray(values[f"scene/slots/state_{j}"])) < 0.5
            seen_flags += int(flag[l_slot])
    assert 0 < seen_flags < 36


def test_polygon_pieces_share_out_the_polygon():
    ego = jnp.array([-5.0, -1.75])
    boxes = jnp.array([BOX, (20.0, 4.6, 0.3, 4.5, 1.9), (0.0, 0.0, 0.0, 0.0, 0.0)])
    polygons = jax.jit(occlusion_polygons)(ego, boxes, jnp.array([True, True, False]))
    means, covs, valid = jax.jit(polygon_slot_gaussians, static_argnums=1)(polygons, 2)
    assert np.asarray(valid).tolist() == [True, True, True, True, False, False]
    for k, shape in enumerate(shapely_polygons(np.asarray(ego), np.asarray(boxes[:2]))):
        pieces = np.asarray(means[2 * k : 2 * k + 2])
        # equal-area pieces (up to the lattice): their centres average to the centroid, both inside
        np.testing.assert_allclose(pieces.mean(0), np.asarray(shape.centroid.coords[0]), atol=0.05)
        assert all(shape.contains(shapely.Point(p)) for p in pieces)
        assert np.linalg.norm(pieces[0] - pieces[1]) > 5.0  # spread along the 20 m shadow
        assert np.all(np.linalg.eigvalsh(np.asarray(covs[2 * k : 2 * k + 2])) > 0.04)
    prior = jax.jit(PedestrianSlots(prior_exists=0.3).initial_prior)(polygons)
    np.testing.assert_allclose(prior.p_exists, [0.3, 0.3, 0.3, 0.3, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("dynamics", [ConstantPosition(0.2), ConstantVelocity(accel_std=0.5)])
@pytest.mark.parametrize("spread", [0.6, 1.0])
def test_gaussian_sum_keeps_mean_and_covariance(dynamics, spread):
    mean, cov = dynamics.initial(jnp.asarray(SLOT_MEANS), jnp.asarray(SLOT_COVS))
    mean, cov = dynamics.predict(mean, cov)
    nodes, log_w, comp_cov = gaussian_sum(mean, cov, 3, spread)
    w = np.exp(np.asarray(log_w))
    mix_mean = np.einsum("k,mkd->md", w, nodes)
    centred = np.asarray(nodes) - mix_mean[:, None]
    mix_cov = np.asarray(comp_cov) + np.einsum("k,mki,mkj->mij", w, centred, centred)
    np.testing.assert_allclose(mix_mean, mean, atol=1e-12)
    np.testing.assert_allclose(mix_cov, cov, atol=1e-12)
    if spread == 1.0:  # point masses in position: no positional spread left inside a component
        np.testing.assert_allclose(comp_cov[:, :2, :2], 0.0, atol=1e-12)


def test_dynamics_move_the_belief_as_stated():
    _, cov = ConstantPosition(0.1).predict(jnp.ones((2, 2)), jnp.eye(2)[None].repeat(2, 0))
    np.testing.assert_allclose(cov[0], 1.01 * np.eye(2))
    cv = ConstantVelocity(accel_std=1.0, velocity_std=2.0, dt=0.1)
    _, state_cov = cv.initial(jnp.zeros((1, 2)), jnp.eye(2)[None])
    np.testing.assert_allclose(state_cov[0].diagonal(), [1.0, 1.0, 4.0, 4.0])
    moved, moved_cov = cv.predict(jnp.array([[0.0, 0.0, 1.5, -1.0]]), state_cov)
    np.testing.assert_allclose(moved, [[0.15, -0.1, 1.5, -1.0]])
    assert moved_cov[0, 0, 0] > state_cov[0, 0, 0] + 0.01 * 4.0 - 1e-12  # velocity uncertainty spreads
    assert cv.transition(jnp.zeros(4)).event_shape == (4,)


def test_halfplane_tests_agree_with_the_polygon_and_box_tests():
    # the boxes' and the polygons' half-planes against independent references (shapely), away from the
    # edges where float rounding may decide either way
    rng = np.random.default_rng(1)
    boxes = np.column_stack(
        [rng.uniform(-20, 20, (12, 2)), rng.uniform(-np.pi, np.pi, 12), rng.uniform(2, 6, 12), rng.uniform(1, 2.5, 12)]
    )
    valid = rng.random(12) < 0.8
    points = jnp.asarray(rng.uniform(-40, 40, (3000, 2)))

    @jax.jit
    def both(boxes, valid, points):
        polygons = occlusion_polygons(jnp.zeros(2), boxes, valid)
        in_polygon = points_inside_halfplanes(points, polygon_halfplanes(polygons)).any(0)
        in_box = points_inside_halfplanes(points, box_halfplanes(boxes, valid)).any(0)
        return (in_polygon, in_box), (points_hidden(polygons, points), points_in_boxes(boxes, valid, points))

    (hidden, in_box), (want_hidden, want_in_box) = (
        tuple(np.asarray(a) for a in pair) for pair in both(jnp.asarray(boxes), jnp.asarray(valid), points)
    )
    pts = shapely.points(np.asarray(points))
    near = np.zeros(len(points), bool)
    for shape in shapely_polygons(np.zeros(2), boxes, valid):
        if shape is not None:
            near |= shapely.distance(shape.exterior, pts) < BOUNDARY_TOLERANCE
    shapely_in_box = np.zeros(len(points), bool)
    for corners in box_corners_numpy(boxes[valid]):
        shape = shapely.Polygon(corners)
        near |= shapely.distance(shape.exterior, pts) < BOUNDARY_TOLERANCE
        shapely_in_box |= shapely.contains_xy(shape, np.asarray(points)[:, 0], np.asarray(points)[:, 1])
    np.testing.assert_array_equal(hidden[~near], want_hidden[~near])
    np.testing.assert_array_equal(in_box, want_in_box)
    np.testing.assert_array_equal(in_box[~near], shapely_in_box[~near])
    assert hidden.sum() > 150 and in_box.sum() > 15


def test_bad_parameters_fail_with_the_name():
    with pytest.raises(ValueError, match="p_detect"):
        PDA(p_detect=1.0)
    with pytest.raises(ValueError, match="exceed"):
        PDA(p_detect=0.1, p_false=0.2)
    with pytest.raises(ValueError, match="spread"):
        PedestrianSlots(spread=0.0)
    with pytest.raises(ValueError, match="visibility_points"):
        PedestrianSlots(visibility_points=0)
    with pytest.raises(ValueError, match="std"):
        ConstantPosition(std=0.0)
    with pytest.raises(ValueError, match="num_obs_slots"):
        PDA(num_obs_slots=0)
