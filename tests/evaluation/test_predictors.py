"""most_likely: a trajectory mixture's single future is its heaviest component's path; per-step
summaries give each step's density mode. SLDSPredictor: a thin user of the library's rSLDS fit."""

import jax.numpy as jnp
import numpy as np

from navsds.evaluation.predictors import Prediction, most_likely
from navsds.models.trajectory_mixture import TrajectoryMixture, mixture_mode


def _two_component_mixture():
    # step 0: a heavy broad component and a light narrow one (the density peaks on the narrow one);
    # step 1: the same components moved by 1 m
    weights = jnp.array([[[0.7, 0.3], [0.7, 0.3]]])
    means = jnp.array([[[[0.0, 0.0], [3.0, 1.0]], [[1.0, 0.0], [4.0, 1.0]]]])
    covs = jnp.array([[[jnp.eye(2) * 4.0, jnp.eye(2) * 0.05]] * 2])
    return TrajectoryMixture(weights, means, covs)


def test_a_trajectory_mixtures_single_future_is_its_heaviest_path():
    mix = _two_component_mixture()
    np.testing.assert_allclose(most_likely(Prediction(mix, 8)), [[[0.0, 0.0], [1.0, 0.0]]])


def test_per_step_summaries_give_each_steps_mode():
    mix = _two_component_mixture()
    got = np.asarray(most_likely(Prediction(mix, 8, step_mixtures=True)))
    np.testing.assert_allclose(got, mixture_mode(mix))
    assert np.linalg.norm(got[0, 0] - [3.0, 1.0]) < 0.1 and np.linalg.norm(got[0, 1] - [4.0, 1.0]) < 0.1


def test_the_rslds_predictor_is_the_library_fit_and_takes_the_old_kind_strings():
    """SLDSPredictor fits through navsds.inference.slds_fit (the same parameters as calling it), and
    the kind strings of before the parts were classes still work, with a DeprecationWarning."""
    import jax
    import pytest

    from navsds.datasets.selection import egocentric_selection, select_trajectories
    from navsds.datasets.synthetic import generate_scenes
    from navsds.evaluation.predictors import SLDSPredictor, TrajectorySet
    from navsds.inference.slds_fit import fit_kinematic_slds
    from navsds.models.slds_transitions import RecurrentOnlyTransitions

    tracks, _ = egocentric_selection(select_trajectories(generate_scenes(2, 0), "pedestrian", steps=30))
    train = TrajectorySet(tracks.positions, tracks.velocities)
    settings = {"num_states": 2, "iters": 2, "init_restarts": 1, "init_arhmm_iters": 2}
    key = jax.random.PRNGKey(0)
    fitted = SLDSPredictor(transitions=RecurrentOnlyTransitions(), **settings).fit(train, key)
    direct = fit_kinematic_slds(
        key, train, num_states=2, transitions=RecurrentOnlyTransitions(), num_sweeps=2, init_restarts=1,
        init_arhmm_iters=2, progress_bar=False,
    )  # fmt: skip
    np.testing.assert_array_equal(fitted.params.A, direct.params.A)
    np.testing.assert_array_equal(fitted.scale, direct.scale)
    with pytest.warns(DeprecationWarning, match="Transitions"):
        old = SLDSPredictor(transitions="recurrent_only", **settings).fit(train, key)
    np.testing.assert_array_equal(old.params.A, fitted.params.A)
