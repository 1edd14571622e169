"""The predictive format's mode: a single Gaussian's mode is its mean; a mixture's mode is its
highest-density point, found against a brute-force grid, also where the heaviest component is not
where the density peaks."""

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import multivariate_normal

from navsds.models.trajectory_mixture import TrajectoryMixture, mixture_log_prob, mixture_mode


def _mixture(weights, means, covs):
    return TrajectoryMixture(jnp.asarray(weights)[None, None], jnp.asarray(means)[None, None],
                             jnp.asarray(covs)[None, None])


def test_a_single_gaussians_mode_is_its_mean():
    rng = np.random.default_rng(0)
    means = rng.normal(0, 10, (4, 6, 1, 2))
    a = rng.normal(0, 1, (4, 6, 1, 2, 2))
    covs = a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(2)
    mix = TrajectoryMixture(jnp.ones((4, 6, 1)), jnp.asarray(means), jnp.asarray(covs))
    np.testing.assert_allclose(mixture_mode(mix), means[..., 0, :], atol=1e-9)


def test_the_mode_is_where_the_density_peaks_not_the_heaviest_mean():
    # a heavy broad component and a light narrow one: the density peaks on the narrow one
    mix = _mixture([0.7, 0.3], [[0.0, 0.0], [3.0, 1.0]], [np.eye(2) * 4.0, np.eye(2) * 0.05])
    mode = np.asarray(mixture_mode(mix))[0, 0]
    xs, ys = np.meshgrid(np.linspace(-4, 6, 1001), np.linspace(-4, 6, 1001))
    grid = np.column_stack([xs.ravel(), ys.ravel()])
    dens = np.logaddexp(np.log(0.7) + multivariate_normal.logpdf(grid, [0.0, 0.0], np.eye(2) * 4.0),
                        np.log(0.3) + multivariate_normal.logpdf(grid, [3.0, 1.0], np.eye(2) * 0.05))
    best = grid[np.argmax(dens)]
    assert np.linalg.norm(mode - [3.0, 1.0]) < 0.1  # near the narrow component, not at (0, 0)
    assert np.linalg.norm(mode - best) < 0.02  # the grid's peak, to its 1 cm spacing
    at_mode = float(mixture_log_prob(mix, jnp.asarray(mode)[None, None])[0, 0])
    assert at_mode >= dens.max() - 1e-9


def test_two_overlapping_equal_components_merge_into_one_mode_between_them():
    # |mu1 - mu2| = 1 < 2 sigma: unimodal, the mode at the midpoint
    mix = _mixture([0.5, 0.5], [[0.0, 0.0], [1.0, 0.0]], [np.eye(2), np.eye(2)])
    np.testing.assert_allclose(mixture_mode(mix)[0, 0], [0.5, 0.0], atol=1e-6)


def test_a_zero_weight_component_is_never_the_mode():
    mix = _mixture([1.0, 0.0], [[0.0, 0.0], [5.0, 5.0]], [np.eye(2), np.eye(2) * 0.01])
    np.testing.assert_allclose(jax.jit(mixture_mode)(mix)[0, 0], [0.0, 0.0], atol=1e-9)
