"""The sensor sub-model: slots hold exactly the visible pedestrians, hidden ones are not observed, under
whichever visibility model it is given."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro import handlers

from navsds.datasets.synthetic import generate_scene
from navsds.models.sensor import Sensor, sensor_inputs
from navsds.models.visibility import LineOfSight, line_of_sight_hidden, shapely_hidden


@pytest.fixture(scope="module")
def scene_and_obs():
    scene = generate_scene(0, 0)
    inputs = sensor_inputs(scene)
    return scene, inputs, jax.jit(Sensor(num_slots=4).observe)(inputs)


def test_visibility_is_the_shapely_answer_for_every_pedestrian(scene_and_obs):
    scene, inputs, obs = scene_and_obs
    for t in (0, 30, 60, 90):
        hidden = shapely_hidden(inputs.ego[t], np.asarray(inputs.boxes[:, t]), np.asarray(inputs.pedestrians[:, t]),
                                np.asarray(inputs.box_valid[:, t]))
        np.testing.assert_array_equal(obs.pedestrian_visible[:, t], np.asarray(inputs.pedestrian_valid[:, t]) & ~hidden)
    # the synthetic generator's hidden pedestrians start hidden behind their parked car
    hidden_ids = np.flatnonzero(scene.extras["occluder"] >= 0)
    rows = [list(inputs.pedestrian_index).index(h) for h in hidden_ids]
    assert not np.asarray(obs.pedestrian_visible[rows, 0]).any()


def test_slots_hold_the_first_visible_pedestrians_and_padding_elsewhere(scene_and_obs):
    _, inputs, obs = scene_and_obs
    visible = np.asarray(obs.pedestrian_visible)  # [M, T]
    count = visible.sum(0)
    np.testing.assert_array_equal(np.asarray(obs.ped_flag).sum(1), np.minimum(count, 4))
    np.testing.assert_array_equal(obs.dropped, np.maximum(count - 4, 0))
    assert (count > 4).any() and (count < 4).any()  # both regimes occur in this scene
    for t in range(visible.shape[1]):
        expected = np.flatnonzero(visible[:, t])[:4]
        who = np.asarray(obs.slot_pedestrian[t])
        np.testing.assert_array_equal(who[who >= 0], expected)
        np.testing.assert_allclose(obs.ped_obs[t, : len(expected)], inputs.pedestrians[expected, t])
        np.testing.assert_array_equal(obs.ped_obs[t, len(expected):], 0.0)


def test_a_pedestrian_that_does_not_exist_is_never_observed(scene_and_obs):
    _, inputs, obs = scene_and_obs
    none = Sensor(num_slots=4).observe(inputs, exists=jnp.zeros(inputs.pedestrians.shape[0], bool))
    assert not np.asarray(none.ped_flag).any() and np.asarray(obs.ped_flag).any()


def test_vehicles_hidden_behind_others_are_not_observed():
    scene = generate_scene(3, 0)
    inputs = sensor_inputs(scene)
    obs = Sensor().observe(inputs)
    observed = np.asarray(obs.object_observed)
    assert observed[np.asarray(inputs.box_valid)].mean() > 0.5
    assert (~observed & np.asarray(inputs.box_valid)).any()
    np.testing.assert_array_equal(np.asarray(obs.object_states)[~observed], 0.0)


def test_numpyro_sites_score_the_exact_observation(scene_and_obs):
    _, inputs, obs = scene_and_obs
    sensor = Sensor(num_slots=4)
    trace = handlers.trace(handlers.seed(sensor, 0)).get_trace(inputs, None, obs)
    assert set(trace) == {"sensor/object_obs", "sensor/ped_flag", "sensor/ped_obs"}
    assert trace["sensor/ped_obs"]["value"].shape == obs.ped_obs.shape
    lp = sum(float(jnp.sum(s["fn"].log_prob(s["value"]))) for s in trace.values())
    assert np.isfinite(lp)


def test_bad_sensor_parameters_fail_with_the_name():
    with pytest.raises(ValueError, match="num_slots"):
        Sensor(num_slots=0)
    with pytest.raises(ValueError, match="p_detect"):
        Sensor(p_detect=1.0)


def test_with_line_of_sight_the_sensor_hides_what_eq2_hides(scene_and_obs):
    _, inputs, polygon_obs = scene_and_obs
    los = LineOfSight()
    obs = jax.jit(Sensor(visibility=los, num_slots=4).observe)(inputs)
    for t in (0, 45, 90):
        field = los.field(inputs.ego[t], los.occluders(inputs.boxes[:, t], inputs.box_valid[:, t]))
        hidden = line_of_sight_hidden(field.ego, field.corners, field.inside, field.valid, inputs.pedestrians[:, t],
                                      near=field.near)
        np.testing.assert_array_equal(obs.pedestrian_visible[:, t], np.asarray(inputs.pedestrian_valid[:, t]) & ~hidden)
    # eq. 2's shadows have no end: on this street of parked cars it hides more than the polygons
    assert np.asarray(polygon_obs.pedestrian_visible).sum() > np.asarray(obs.pedestrian_visible).sum()
