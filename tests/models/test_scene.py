"""The scene model: its per-step sites under the sub-models' scopes (two models in one program do not
collide), the episode as one program (Predictive samples whole episodes whose hidden pedestrians are
never reported), the observations :func:`scene_inputs` builds from a synthetic scene (only pedestrians
not seen at step 0 fill the slots), the regions' prior, clear input errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import shapely
from numpyro import handlers
from numpyro.contrib.funsor import enum, log_density
from numpyro.infer import Predictive

from navsds.datasets.synthetic import generate_scene
from navsds.models.association import PDA, ConstantVelocity, PedestrianSlots
from navsds.models.scene import EgoMotion, ObservedObjects, SceneInputs, SceneModel, coast_boxes, scene_inputs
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
        fixed = sum(trace[n]["fn"].log_prob(trace[n]["value"]) for n in ("scene/ego/position", "scene/objects/boxes"))
        return fixed, trace["scene/slots/pda/assoc"]["value"]

    fixed, assoc = traced(step, prior)
    # every sub-model's sites nest under its name, inside the scene model's
    assert {
        "scene/ego/position",
        "scene/objects/boxes",
        "scene/slots/exists_0",
        "scene/slots/component_15",
        "scene/slots/state_15",
        "scene/slots/pda/assoc",
        "scene/slots/pda/flag",
        "scene/slots/pda/obs",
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
    with pytest.raises(ValueError, match=r"EgoMotion\.dt"):
        EgoMotion(dt=0.0)
    with pytest.raises(ValueError, match=r"ObservedObjects\.std"):
        ObservedObjects(std=0.0)
    with pytest.raises(ValueError, match="num_objects"):
        SceneModel(num_objects=0)


# --------------------------------------------------------------------------------------------------
# Scopes: two scene models in one program


def _tiny(name, flag):
    """One step of a one-box scene model called ``name`` (spread = 1: every latent is discrete) and its
    inputs and t = 0 prior."""
    slots = PedestrianSlots(association=PDA(num_obs_slots=2), slots_per_region=2, points_per_axis=2, spread=1.0)
    model = SceneModel(slots, num_objects=1, name=name)
    scene = generate_scene(0, 0)
    inputs, _ = scene_inputs(scene, SceneModel(slots, num_objects=1))
    step = inputs.step(40)._replace(flag=jnp.asarray(flag, float), obs=jnp.array([[13.0, -4.5], [0.0, 0.0]]))
    return model, step, model.initial_prior(inputs.step(0))


def _enumerated(program, *args):
    return float(jax.jit(lambda *a: log_density(enum(program, first_available_dim=-2), a, {}, {})[0])(*args))


def test_two_scene_models_in_one_program_do_not_collide():
    (a, step_a, prior_a), (b, step_b, prior_b) = _tiny("a", [1, 0]), _tiny("b", [0, 0])

    def both(step_a, prior_a, step_b, prior_b):
        a(step_a, prior_a)
        b(step_b, prior_b)

    trace = handlers.trace(handlers.seed(both, 0)).get_trace(step_a, prior_a, step_b, prior_b)
    sites = [name for name, site in trace.items() if site["type"] == "sample"]
    assert {n.split("/")[0] for n in sites} == {"a", "b"} and len(sites) == len(set(sites)) == 2 * 9
    # the discrete latents of both are summed out; independent models: the joint is the sum
    joint = _enumerated(both, step_a, prior_a, step_b, prior_b)
    np.testing.assert_allclose(joint, _enumerated(a, step_a, prior_a) + _enumerated(b, step_b, prior_b), rtol=1e-12)


# --------------------------------------------------------------------------------------------------
# The episode as one program


def _window(inputs: SceneInputs, start: int, steps: int) -> SceneInputs:
    """Steps ``start .. start + steps - 1`` of ``inputs`` as an episode of their own."""
    ego_init = inputs.ego[start - 1] if start else inputs.ego_init
    return SceneInputs(ego_init, *(a[start:start + steps] for a in inputs[1:]))


def _episode_model():
    # three objects, a slot each, reports only of existing visible slots (false alarms ~ never)
    slots = PedestrianSlots(association=PDA(p_false=1e-9), slots_per_region=1, prior_exists=0.7)
    return SceneModel(slots, num_objects=3)


def test_predictive_samples_whole_episodes_whose_hidden_pedestrians_are_never_reported():
    model = _episode_model()
    # steps 30-37 of synthetic scene 0, as an episode of its own: the ego passes parked cars
    inputs = _window(scene_inputs(generate_scene(0, 0), model)[0], 30, 8)
    t_count, m, s = 8, model.num_slots, 4
    # jitted: unrolled eagerly, every primitive of every step would be dispatched on its own
    draws = jax.jit(lambda key: Predictive(model.episode, num_samples=s)(key, inputs, False))(jax.random.PRNGKey(0))
    assert draws["scene/slots/exists_0"].shape == (s,)
    assert draws["scene/t0/slots/state_0"].shape == (s, 2)  # spread < 1: the first state's site
    assert draws["scene/t7/slots/state_2"].shape == (s, 2)  # the dynamics' transition after it
    assert draws["scene/t7/ego/position"].shape == (s, 2)
    assert draws["scene/t7/objects/boxes"].shape == (s, 3, 5)
    assert draws["scene/t7/slots/pda/flag"].shape == draws["scene/t7/slots/pda/assoc"].shape == (s, m)
    assert draws["scene/t7/slots/pda/obs"].shape == (s, m, 2)
    # every step of every episode: which slots the sampled ego cannot see (vmapped, one compile)
    ego = jnp.stack([draws[f"scene/t{t}/ego/position"] for t in range(t_count)], 1)  # [S, T, 2]
    positions = jnp.stack([jnp.stack([draws[f"scene/t{t}/slots/state_{j}"] for j in range(m)], 1)
                           for t in range(t_count)], 1)  # [S, T, M, 2]
    vis = model.visibility

    def hidden_at(e, boxes, observed, p):
        return vis.hidden(vis.field(e, vis.occluders(boxes, observed)), p)

    over_steps = jax.vmap(hidden_at, in_axes=(0, 0, 0, 0))
    hidden = np.asarray(jax.jit(jax.vmap(over_steps, in_axes=(0, None, None, 0)))(
        ego, inputs.boxes, inputs.box_observed, positions))  # [S, T, M]
    exists = np.stack([np.asarray(draws[f"scene/slots/exists_{j}"]) > 0 for j in range(m)], 1)  # [S, M]
    flag = np.stack([np.asarray(draws[f"scene/t{t}/slots/pda/flag"]) > 0 for t in range(t_count)], 1)  # [S, T, L]
    assoc = np.stack([np.asarray(draws[f"scene/t{t}/slots/pda/assoc"]) for t in range(t_count)], 1)
    obs = np.stack([np.asarray(draws[f"scene/t{t}/slots/pda/obs"]) for t in range(t_count)], 1)
    i, t, l_slot = np.nonzero(flag)
    j = assoc[i, t, l_slot]
    assert exists[i, j].all() and not hidden[i, t, j].any()  # a report is an existing, visible pedestrian
    np.testing.assert_allclose(obs[i, t, l_slot], np.asarray(positions)[i, t, j], atol=0.5)
    reported, hidden_existing = len(i), int((exists[:, None, :] & hidden).sum())
    assert reported > 5 and hidden_existing > 5  # both happen: the check is not vacuous
    # the ego follows its actions
    step = np.diff(np.concatenate([np.broadcast_to(inputs.ego_init, (s, 1, 2)), ego], 1), axis=1)
    np.testing.assert_allclose(step.mean(0), np.asarray(inputs.ego_actions) * model.ego.dt, atol=4 * 0.05)


def test_the_episode_is_one_program_whose_sites_nest_by_step():
    model = _episode_model()
    inputs = _window(scene_inputs(generate_scene(0, 0), model)[0], 0, 3)
    trace = handlers.trace(handlers.seed(model.episode, 0)).get_trace(inputs)
    sample = {name for name, site in trace.items() if site["type"] == "sample"}
    existence = {f"scene/slots/exists_{j}" for j in range(3)}
    first = {f"scene/t0/slots/{site}_{j}" for site in ("component", "state") for j in range(3)}
    later = {f"scene/t{t}/slots/state_{j}" for t in (1, 2) for j in range(3)}
    per_step = {f"scene/t{t}/{site}" for t in range(3) for site in
                ("ego/position", "objects/boxes", "slots/pda/assoc", "slots/pda/flag", "slots/pda/obs")}
    assert sample == existence | first | later | per_step
    # conditioned on the data: the observations are observed, existence once per episode
    assert all(trace[n]["is_observed"] for n in per_step if not n.endswith("assoc"))
