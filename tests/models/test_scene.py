"""The scene model: its per-step sites, the observations :func:`scene_inputs` builds from a synthetic
scene (only pedestrians not seen at step 0 fill the slots), the polygon prior, clear input errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely
from numpyro import handlers

from navsds.datasets.synthetic import generate_scene
from navsds.models.association import PDA, ConstantVelocity, PedestrianSlots
from navsds.models.scene import SceneModel, coast_boxes, scene_inputs
from navsds.models.visibility import shapely_polygons


@pytest.fixture(scope="module")
def scene0():
    scene = generate_scene(0, 0)
    model = SceneModel(PedestrianSlots(), num_objects=8)
    inputs, truth = scene_inputs(scene, model)
    return scene, model, inputs, truth


def test_observation_slots_carry_only_pedestrians_not_seen_at_step_0(scene0):
    scene, model, inputs, truth = scene0
    t_count = scene.tracks.num_steps
    assert inputs.flag.shape == (t_count, model.num_obs_slots) == (t_count, 16)
    assert inputs.boxes.shape == (t_count, 8, 5)
    reported = set(np.unique(truth.slot_agent[truth.slot_agent >= 0]).tolist())
    new_agents = set(truth.pedestrian_index[truth.new].tolist())
    assert reported <= new_agents and reported
    # the hidden pedestrian 14 behind its parked car appears once it steps out, then crosses the road
    # (where passing cars hide it now and then)
    steps = np.flatnonzero((truth.slot_agent == 14).any(1))
    assert steps[0] == 43 and np.all(np.diff(steps[:20]) == 1) and len(steps) < 91 - 43
    row = np.argmax(truth.slot_agent[50] == 14)
    np.testing.assert_allclose(inputs.obs[50, row], scene.tracks.positions[14, 50])
    np.testing.assert_array_equal(np.asarray(inputs.flag) > 0, truth.slot_agent >= 0)


def test_objects_are_the_closest_observed_boxes_and_the_actions_replay_the_ego(scene0):
    scene, _, inputs, truth = scene0
    observed = np.asarray(inputs.box_observed)
    dist = np.linalg.norm(np.asarray(inputs.boxes[..., :2]) - np.asarray(inputs.ego)[:, None], axis=-1)
    dist = np.where(observed, dist, 1e9)
    assert np.all(np.diff(dist, axis=1) >= 0)  # nearest first, padding last
    rows = truth.object_index
    t, n = np.nonzero((rows >= 0) & ~truth.object_coasted)
    np.testing.assert_allclose(np.asarray(inputs.boxes)[t, n, :2], scene.tracks.positions[rows[t, n], t])
    replay = np.asarray(inputs.ego_init) + np.cumsum(np.asarray(inputs.ego_actions) * scene.tracks.dt, axis=0)
    np.testing.assert_allclose(replay, scene.tracks.positions[0], atol=1e-9)


def test_a_hidden_vehicle_is_coasted_from_its_last_observed_box_for_at_most_coast_seconds():
    # one vehicle observed at steps 0-1 at 2 m/s along x, then hidden; dt = 0.5 s, 1 s of memory
    boxes = np.zeros((1, 6, 5))
    boxes[0, :, 0] = 10.0 + np.arange(6)  # what it really did while hidden: never read
    boxes[0, :, 3:] = (4.5, 1.9)
    observed = np.array([[True, True, False, False, False, True]])
    velocities = np.zeros((1, 6, 2))
    velocities[0, :2, 0] = 2.0
    velocities[0, 2:] = np.nan  # non-finite velocities at hidden steps are never read
    held, known = coast_boxes(boxes, observed, velocities, 0.5, 1.0)
    np.testing.assert_array_equal(known, [[True, True, True, True, False, True]])
    # last seen at step 1 at x = 11: 1 m (0.5 s) and 2 m (1 s) further on, then dropped
    np.testing.assert_allclose(held[0, :4, 0], [10.0, 11.0, 12.0, 13.0])
    np.testing.assert_allclose(held[0, 2:4, 3:], [[4.5, 1.9], [4.5, 1.9]])
    _, no_memory = coast_boxes(boxes, observed, velocities, 0.5, 0.0)
    np.testing.assert_array_equal(no_memory, observed)
    with pytest.raises(ValueError, match="coast_seconds"):
        coast_boxes(boxes, observed, velocities, 0.5, -1.0)


def test_a_parked_occluder_hidden_behind_a_passing_car_keeps_its_shadow():
    # synthetic scene 5: the car parked at (16.9, -4.6), which hides pedestrian 4 until step 73, is
    # itself hidden by the ego lane's car ahead from step 37; the tracker keeps its box
    scene = generate_scene(5, 0)
    model = SceneModel(PedestrianSlots(), num_objects=8)
    with_memory, truth = scene_inputs(scene, model)
    without, _ = scene_inputs(scene, model, coast_seconds=0.0)

    def parked_row(inputs, t):
        boxes = np.asarray(inputs.boxes[t])[np.asarray(inputs.box_observed[t])]
        return np.flatnonzero(np.linalg.norm(boxes[:, :2] - [16.9, -4.6], axis=1) < 0.2)

    assert len(parked_row(without, 36)) == 1 and len(parked_row(without, 37)) == 0
    assert len(parked_row(with_memory, 37)) == 1
    assert truth.object_coasted[37].any() and not truth.object_coasted[0].any()


def test_the_ego_and_object_sites_give_the_constant_term(scene0):
    _, model, inputs, _ = scene0
    step = inputs.step(20)
    prior = jax.jit(model.initial_prior)(step)
    names = []

    @jax.jit
    def traced(step, prior):  # jitted: tracing 16 slots op by op is slow
        trace = handlers.trace(handlers.seed(model, 0)).get_trace(step, prior)
        names.extend(trace)
        fixed = sum(trace[n]["fn"].log_prob(trace[n]["value"]) for n in ("scene/ego", "scene/objects"))
        return fixed, trace["pda/assoc"]["value"]

    fixed, assoc = traced(step, prior)
    assert {
        "scene/ego",
        "scene/objects",
        "slots/exists_0",
        "slots/component_15",
        "slots/state_15",
        "pda/assoc",
        "pda/flag",
        "pda/obs",
    } <= set(names)
    assert assoc.shape == (16,)
    np.testing.assert_allclose(fixed, model.constant_log_density(step), rtol=1e-12)


def test_initial_prior_puts_slots_in_the_step_0_shadows(scene0):
    _, model, inputs, _ = scene0
    step = inputs.step(0)
    prior = jax.jit(model.initial_prior)(step)
    p = np.asarray(prior.p_exists)
    observed = np.asarray(step.box_observed)
    np.testing.assert_allclose(p, np.repeat(np.where(observed, 0.5, 0.0), 2), atol=1e-12)
    shapes = shapely_polygons(np.asarray(step.ego), np.asarray(step.boxes), observed)
    for j in np.flatnonzero(p > 0):
        assert shapes[j // 2].contains(shapely.Point(np.asarray(prior.mean[j])))
    lifted = jax.jit(SceneModel(PedestrianSlots(dynamics=ConstantVelocity()), num_objects=8).initial_prior)(step)
    assert lifted.mean.shape == (16, 4) and lifted.cov.shape == (16, 4, 4)


def test_bad_inputs_fail_before_compiling(scene0):
    _, model, inputs, _ = scene0
    with pytest.raises(ValueError, match="num_objects"):
        SceneModel(PedestrianSlots(), num_objects=5).check_inputs(inputs)
    with pytest.raises(ValueError, match="observation slots"):
        SceneModel(PedestrianSlots(association=PDA(num_obs_slots=3)), num_objects=8).check_inputs(inputs)
    with pytest.raises(ValueError, match="obs"):
        model.check_inputs(inputs._replace(obs=inputs.obs.at[3, 0, 0].set(jnp.nan)))
    with pytest.raises(ValueError, match="dt"):
        SceneModel(dt=0.0)
