"""The single-pedestrian model: numpyro's exact enumeration equals a brute-force sum over every
(existence, cell sequence), and samples respect o^I = I * visible."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro import handlers
from numpyro.infer import TraceEnum_ELBO

from navsds.datasets.synthetic import generate_scene
from navsds.models.pedestrian import PedestrianInputs, PositionGrid, SinglePedestrian, inputs_from_scene
from navsds.models.visibility import BoxOccluders


def tiny_case(flag, obs_at=(5.1, -4.9)):
    """Ego driving east past a parked car; a 3 x 2 grid just ahead of the car."""
    steps = len(flag)
    grid = PositionGrid(4.0, 6.0, -5.0, -4.0, spacing=1.0)
    model = SinglePedestrian(grid, walk_std=0.7, obs_std=0.4, p_detect=0.9, p_false=0.05, ego_std=0.5)
    ego = jnp.stack([jnp.linspace(-5.0, 10.0, steps), jnp.full(steps, -1.75)], -1)
    ego_init = jnp.array([-6.0, -1.75])
    actions = jnp.diff(jnp.concatenate([ego_init[None], ego]), axis=0) / model.dt
    boxes = jnp.broadcast_to(jnp.array([[2.0, -4.6, 0.0, 4.5, 1.9]]), (steps, 1, 5))
    flag = jnp.asarray(flag, float)
    obs = jnp.where(flag[:, None] > 0, jnp.asarray(obs_at), 0.0)
    inputs = PedestrianInputs(ego_init, actions, BoxOccluders(boxes, jnp.ones((steps, 1), bool)), ego, flag, obs)
    return model, inputs


def brute_force_log_joint(model, inputs, exists):
    """log p(o, I = exists) summed over every cell sequence (ego term excluded)."""
    visible = model.visible_cells(inputs.ego, inputs.occluders)
    lik = np.asarray(model.cell_log_likelihoods(visible, inputs.flag, inputs.obs))[:, exists]  # [T, G]
    log_k = np.asarray(model.log_transition_matrix())
    log_p0 = np.asarray(model.log_initial(visible[0]))
    steps = inputs.ego.shape[0]
    seqs = np.array(list(itertools.product(range(model.grid.size), repeat=steps)))  # [G^T, T]
    terms = log_p0[seqs[:, 0]] + lik[np.arange(steps), seqs].sum(1)
    terms = terms + sum(log_k[seqs[:, t - 1], seqs[:, t]] for t in range(1, steps))
    prior = model.prior_exists if exists else 1.0 - model.prior_exists
    return float(np.logaddexp.reduce(terms)) + np.log(prior)


def ego_log_density(model, inputs):
    prev = jnp.concatenate([inputs.ego_init[None], inputs.ego[:-1]])
    return float(jax.scipy.stats.norm.logpdf(inputs.ego, prev + inputs.ego_actions * model.dt, model.ego_std).sum())


def enumerated_log_joint(model, inputs, exists=None):
    elbo = TraceEnum_ELBO(max_plate_nesting=0)
    # jitted: eager, funsor's contraction compiles each of its many small operations on its own
    loss = jax.jit(lambda i: elbo.loss(jax.random.PRNGKey(0), {}, lambda j: model(j, exists=exists), lambda j: None, i))
    return -float(loss(inputs))


@pytest.mark.parametrize("flag", [[0, 0, 0], [0, 1, 1]])
def test_enumeration_is_the_brute_force_sum(flag):
    model, inputs = tiny_case(flag)
    visible = np.asarray(model.visible_cells(inputs.ego, inputs.occluders))
    assert not visible[0].all() and visible[1:].any()  # a hidden start that later opens up
    ego = ego_log_density(model, inputs)
    for exists in (0, 1):
        np.testing.assert_allclose(enumerated_log_joint(model, inputs, float(exists)) - ego,
                                   brute_force_log_joint(model, inputs, exists), rtol=1e-10)
    both = np.logaddexp(*(brute_force_log_joint(model, inputs, i) for i in (0, 1)))
    np.testing.assert_allclose(enumerated_log_joint(model, inputs) - ego, both, rtol=1e-10)


def test_sampled_flags_follow_existence_and_visibility():
    model, inputs = tiny_case([0, 0, 0])
    model = SinglePedestrian(model.grid, p_detect=0.999999, p_false=1e-6, walk_std=0.7)
    for seed in range(6):
        trace = handlers.trace(handlers.seed(model, seed)).get_trace(inputs, observed=False)
        exists = int(trace["pedestrian/exists"]["value"])
        steps = inputs.ego.shape[0]
        egos = jnp.stack([trace[f"pedestrian/ego_{t}"]["value"] for t in range(steps)])
        visible = model.visible_cells(egos, inputs.occluders)
        for t in range(steps):
            cell = int(trace[f"pedestrian/cell_{t}"]["value"])
            flag = int(trace[f"pedestrian/flag_{t}"]["value"])
            assert flag == (exists and bool(visible[t, cell]))
            if flag:
                np.testing.assert_allclose(trace[f"pedestrian/obs_{t}"]["value"], model.grid.points[cell], atol=0.3)
        assert not bool(visible[0, int(trace["pedestrian/cell_0"]["value"])])  # the prior is the hidden region


def test_grid_points_are_x_major():
    grid = PositionGrid(0.0, 1.0, 10.0, 10.5, spacing=0.5)
    assert grid.shape == (3, 2) and grid.size == 6
    np.testing.assert_allclose(grid.points[:3], [[0.0, 10.0], [0.0, 10.5], [0.5, 10.0]])


def test_inputs_from_a_synthetic_scene_reproduce_the_ego_track():
    scene = generate_scene(0, 0)
    inputs = inputs_from_scene(scene, 14)
    prev = jnp.concatenate([inputs.ego_init[None], inputs.ego[:-1]])
    np.testing.assert_allclose(prev + inputs.ego_actions * scene.tracks.dt, scene.tracks.positions[0], atol=1e-9)
    assert not bool(inputs.flag[0]) and bool(inputs.flag.any())
    with pytest.raises(ValueError, match="not a pedestrian"):
        inputs_from_scene(scene, 0)


def test_bad_parameters_fail_with_the_name():
    with pytest.raises(ValueError, match="prior_exists"):
        SinglePedestrian(PositionGrid(0, 1, 0, 1), prior_exists=1.0)
    with pytest.raises(ValueError, match="spacing"):
        PositionGrid(0, 1, 0, 1, spacing=0.0)
