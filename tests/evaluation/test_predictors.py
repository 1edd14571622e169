"""most_likely: a trajectory mixture's single future is its heaviest component's path; per-step
summaries give each step's density mode."""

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
