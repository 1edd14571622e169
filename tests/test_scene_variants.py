"""Swapping the scene model's visibility, as a user does it: line of sight (the paper's eq. 2) in place of
the occlusion polygons is the whole change, through the sensor, the slot filter and ``navsds occlusion
run``; on a parked car the two rules give the answers geometry says; and a visibility written in this
file alone, one that answers a detection probability (the shape of a learned sensor), goes through the
model, the slots' CAVI and the filter with no library edit.
"""

import csv
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.contrib.funsor import enum, log_density

from navsds.cli import main
from navsds.datasets.synthetic import generate_scene
from navsds.datasets.types import Scene, make_tracks
from navsds.inference.guides.slots import initial_state, solve, step_terms
from navsds.inference.slot_filter import SlotFilter
from navsds.models.association import PDA, PedestrianSlots, SlotPrior
from navsds.models.scene import SceneModel, StepInputs, scene_inputs
from navsds.models.visibility import LineOfSight, OcclusionPolygons


def test_line_of_sight_in_place_of_the_polygons():
    # the swap: one argument
    model = SceneModel(PedestrianSlots(visibility=LineOfSight()), num_objects=8)
    scene = generate_scene(0, 0)
    inputs, truth = scene_inputs(scene, model)  # the sensor reports what eq. 2 leaves visible
    out = jax.tree_util.tree_map(np.asarray, jax.jit(SlotFilter(model).run)(inputs))
    assert np.isfinite(out.elbo).all() and out.p_exists.shape == (91, 16)
    # every report is of a pedestrian eq. 2 leaves visible from the ego at that step
    los = model.visibility
    for t, l_slot in zip(*np.nonzero(truth.slot_agent >= 0), strict=True):
        field_t = los.field(inputs.ego[t], los.occluders(*_all_vehicles(scene, t)))
        assert not bool(los.hidden(field_t, jnp.asarray(inputs.obs[t, l_slot][None]))[0])
    # the slots start in regions eq. 2 hides: each slot's prior mean is hidden at step 0
    prior = model.initial_prior(inputs.step(0))
    valid = np.asarray(out.slot_valid[0])
    assert valid.sum() >= 4  # two slots for each box the ego sees at step 0
    hidden = los.hidden(model.visibility_field(inputs.step(0)), prior.mean[valid, :2])
    assert np.asarray(hidden).all()


def _all_vehicles(scene: Scene, t: int):
    """(boxes [V, 5], valid [V]) of the scene's vehicles other than the ego at step ``t``."""
    from navsds.models.sensor import sensor_inputs

    full = sensor_inputs(scene)
    return full.boxes[:, t], full.box_valid[:, t]


def parked_car(exists_a: bool = True, steps: int = 91, dt: float = 0.1) -> Scene:
    """The ego drives east past one parked car. Pedestrian a stands just ahead of the car, in its shadow,
    and steps out at step 40; b stands in the open beside the road; c, there at step 0 only, stands far
    down the kerb, in the car's shadow from the ego's start but 50 m beyond the car. Without
    ``exists_a``, a is removed."""
    t = np.arange(steps) * dt
    ego = np.stack([-30 + 8 * t, np.full(steps, -1.75)], -1)
    car = np.broadcast_to([10.0, -4.6], (steps, 2))
    out = np.clip(np.arange(steps) - 40, 0, None)[:, None] * dt * np.array([0.0, 1.3])
    peds = [np.array([13.0, -4.5]) + out, np.broadcast_to([6.0, -1.0], (steps, 2)),
            np.broadcast_to([60.0, -7.5], (steps, 2))]
    positions = np.concatenate([ego[None], car[None], np.stack(peds)])
    valid = np.ones((5, steps), bool)
    valid[2] = exists_a
    valid[4, 1:] = False
    tracks = make_tracks(
        source="test", record=0, positions=np.where(valid[..., None], positions, 0.0), valid=valid,
        types=["vehicle", "vehicle", "pedestrian", "pedestrian", "pedestrian"], ids=["ego", "car", "a", "b", "c"],
        dt=dt, velocities=np.where(valid[..., None], np.gradient(positions, dt, axis=1), 0.0),
        headings=np.zeros((5, steps)), extents=np.array([[4.5, 1.9, 1.6]] * 2 + [[0.6, 0.6, 1.7]] * 3),
        ego_index=0,
    )
    return Scene(id="parked-car", tracks=tracks)


@pytest.mark.parametrize("visibility", [OcclusionPolygons(), LineOfSight()], ids=["polygons", "los"])
def test_a_parked_car_hides_what_each_rule_says_and_the_filter_follows(visibility):
    model = SceneModel(PedestrianSlots(visibility=visibility), num_objects=1)
    los = isinstance(visibility, LineOfSight)
    _, truth = scene_inputs(parked_car(), model)
    # at step 0: a, behind the car, is hidden under both; b, beside the road, is visible under both; c,
    # beyond the polygons' 20 m reach, only eq. 2 hides (its shadow has no end)
    np.testing.assert_array_equal(truth.new, [True, False, los])
    # a steps out into the road, which both see: one of the car's slots commits
    inputs, truth = scene_inputs(parked_car(), model)
    out = jax.tree_util.tree_map(np.asarray, jax.jit(SlotFilter(model).run)(inputs))
    assert truth.reveal_steps()[2] == 45
    assert out.p_exists[44].max() < 0.5 and out.p_exists[45:].max(1).min() > 0.99


def test_an_empty_shadow_is_found_empty_under_both_rules_and_line_of_sight_doubts_longer():
    # without a, the ego drives past an empty shadow: both rules bring it into view and the car's two slots'
    # existence falls to ~0. While the ego approaches (the car more than 10 m ahead), line of sight, whose
    # shadow has no far end, hides every point the polygons hide, so it sees less of the region step by
    # step and its beliefs stay above the polygons'
    scene = parked_car(exists_a=False)
    approach = scene.tracks.positions[0, :, 0] < 0.0
    beliefs = {}
    for name, visibility in (("polygons", OcclusionPolygons()), ("los", LineOfSight())):
        model = SceneModel(PedestrianSlots(visibility=visibility), num_objects=1)
        inputs, _ = scene_inputs(scene, model)
        beliefs[name] = np.asarray(jax.jit(SlotFilter(model).run)(inputs).p_exists)
    for p in beliefs.values():
        assert p[0].min() > 0.45 and p[-1].max() < 0.01
    gap = beliefs["los"][approach] - beliefs["polygons"][approach]
    assert gap.min() > 0 and gap.max() > 0.01


def test_navsds_occlusion_run_with_line_of_sight(tmp_path, capsys):
    assert main(["occlusion", "run", "--scenes", "1", "--visibility", "los", "--out", str(tmp_path)]) == 0
    assert str(tmp_path / "occlusion.csv") in capsys.readouterr().out.splitlines()[-1]
    with open(tmp_path / "occlusion.csv", newline="") as f:
        rows = {(r["scene"], r["method"], r["metric"]): float(r["value"]) for r in csv.DictReader(f)}
    assert rows[("all", "all", "scenes_scored")] == 1
    # eq. 2 hides more than the polygons at step 0 (a half-plane per car): more targets than the
    # polygons' two (tests/evaluation/test_occlusion_benchmark.py), and still a belief for each method
    assert rows[("synthetic-0-0000", "slots", "targets")] > 2
    assert {m for (_, m, _) in rows} == {"slots", "unaware", "fixed_prior", "all"}


# --------------------------------------------------------------------------------------------------
# A visibility that answers a probability


@dataclass(frozen=True)
class SoftShadows:
    """The polygons' geometry, but a point in a shadow is detected with probability ``leak`` and one in
    the open with ``sight``: a visibility that answers a detection probability, as a learned sensor
    will (``hidden`` stays the geometric one: the sensor's exact reports and the initialisation read it)."""

    polygons: OcclusionPolygons = field(default_factory=OcclusionPolygons)
    sight: float = 0.9
    leak: float = 0.1

    def occluders(self, boxes, valid):
        return self.polygons.occluders(boxes, valid)

    def field(self, ego, occluders):
        return self.polygons.field(ego, occluders)

    def hidden(self, field, points, owner=None):
        return self.polygons.hidden(field, points, owner)

    def detection_probability(self, field, points, owner=None):
        return jnp.where(self.polygons.hidden(field, points, owner), self.leak, self.sight)

    def regions(self, ego, occluders):
        return self.polygons.regions(ego, occluders)


def test_a_probability_of_0_or_1_is_the_indicator_it_stands_for():
    # the float path (a visible fraction per component, A2') with probabilities 0 and 1 is the bool one
    scene = generate_scene(0, 0)
    outs = []
    for visibility in (OcclusionPolygons(), SoftShadows(sight=1.0, leak=0.0)):
        model = SceneModel(PedestrianSlots(visibility=visibility), num_objects=8)
        inputs, _ = scene_inputs(scene, model)
        outs.append(jax.tree_util.tree_map(np.asarray, jax.jit(SlotFilter(model).run)(inputs)))
    for name in ("p_exists", "mean", "cov", "elbo", "assoc"):
        np.testing.assert_allclose(getattr(outs[1], name), getattr(outs[0], name), rtol=1e-9, atol=1e-12)


def test_with_a_detection_probability_the_slots_cavi_is_the_models_exact_posterior():
    # one slot, point masses (spread = 1), nothing reported: each node's detectability is a Bernoulli site
    # of the model, and the CAVI's missed-detection factor log(1 - f + f e^beta) sums it out exactly, so its
    # ELBO is the step's log evidence, whatever the probabilities
    slots = PedestrianSlots(visibility=SoftShadows(sight=0.8, leak=0.15), association=PDA(num_obs_slots=2),
                            slots_per_region=1, points_per_axis=3, spread=1.0, prior_exists=0.4)
    model = SceneModel(slots, num_objects=1)
    ego = jnp.array([2.0, -1.75])
    inputs = StepInputs(ego - jnp.array([0.8, 0.0]), jnp.array([8.0, 0.0]), ego,
                        jnp.array([[10.0, -4.6, 0.0, 4.5, 1.9]]), jnp.array([True]), jnp.zeros(2), jnp.zeros((2, 2)))
    # a prior straddling the shadow's edge: some nodes hidden, some in the open
    prior = SlotPrior(jnp.array([0.3]), jnp.array([[14.0, -4.0]]), jnp.array([[[4.0, 0.0], [0.0, 1.5]]]))
    terms = jax.jit(step_terms, static_argnums=0)(model, inputs, prior)
    f = np.asarray(terms.node_visible)
    assert np.isclose(f, 0.8).any() and np.isclose(f, 0.15).any()
    elbo = float(jax.jit(lambda t: solve(t, initial_state(t), 200, 1e-13).elbo)(terms))
    exact = jax.jit(lambda i, p: log_density(enum(model, first_available_dim=-2), (i, p), {}, {})[0])(inputs, prior)
    np.testing.assert_allclose(elbo, float(exact), rtol=1e-10)
