"""The mixture models as generative models, and their per-step predictive format."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer import Predictive

from navsds.models.mixtures import (
    GMM,
    MixtureParams,
    empirical_prior,
    flatten_future,
    mixture_log_likelihood,
    step_mixture,
)
from navsds.models.trajectory_mixture import mixture_log_prob


def test_flatten_future_drops_the_origin_step_and_interleaves_features():
    pos = jnp.arange(2 * 4 * 2, dtype=float).reshape(2, 4, 2)
    vel = -pos
    flat = flatten_future(pos, vel)
    assert flat.shape == (2, 3 * 4)
    np.testing.assert_array_equal(flat[0, :4], [pos[0, 1, 0], pos[0, 1, 1], vel[0, 1, 0], vel[0, 1, 1]])
    assert flatten_future(pos).shape == (2, 6)


@pytest.mark.parametrize("covariance", ["full", "diag"])
def test_prior_predictive_samples_have_the_model_shapes(covariance):
    data = jax.random.normal(jax.random.PRNGKey(0), (50, 6))
    model = GMM(empirical_prior(data, 4, covariance), covariance)
    draws = Predictive(model, num_samples=3)(jax.random.PRNGKey(1), num=20)
    assert draws["gmm/obs"].shape == (3, 20, 6)
    assert draws["gmm/component"].shape == (3, 20)
    assert draws["gmm/weights"].shape == (3, 4)
    assert np.isfinite(draws["gmm/obs"]).all()


def test_step_mixture_takes_each_steps_position_block_of_a_full_covariance():
    rng = np.random.default_rng(0)
    k, steps, f = 3, 4, 4  # positions and velocities per step
    a = rng.normal(size=(k, steps * f, steps * f))
    cov = jnp.asarray(a @ np.swapaxes(a, 1, 2) + np.eye(steps * f))
    means = jnp.asarray(rng.normal(size=(k, steps * f)))
    params = MixtureParams(jnp.log(jnp.array([0.2, 0.3, 0.5])), means, cov)
    mix = step_mixture(params, steps, step_dim=f)
    assert mix.weights.shape == (steps, k) and mix.means.shape == (steps, k, 2)
    assert mix.covariances.shape == (steps, k, 2, 2)
    for h in range(steps):
        i = h * f
        np.testing.assert_allclose(mix.means[h, 1], means[1, i:i + 2])
        np.testing.assert_allclose(mix.covariances[h, 2], cov[2, i:i + 2, i:i + 2])
        np.testing.assert_allclose(mix.weights[h], [0.2, 0.3, 0.5], rtol=1e-12)


def test_per_step_density_of_a_single_component_is_the_product_of_its_marginals():
    # one diagonal component: the joint density of the trajectory is the product over steps
    steps = 5
    means = jnp.linspace(0, 1, steps * 2)[None]
    var = jnp.linspace(0.5, 2.0, steps * 2)[None]
    params = MixtureParams(jnp.zeros(1), means, var)
    truth = jnp.linspace(0.1, 1.2, steps * 2)
    per_step = mixture_log_prob(step_mixture(params, steps), truth.reshape(steps, 2))
    joint = mixture_log_likelihood(params, truth[None])[0]
    np.testing.assert_allclose(jnp.sum(per_step), joint, rtol=1e-12)


def test_empirical_prior_refuses_nonsense_and_centres_on_the_data():
    data = jnp.asarray(np.random.default_rng(0).normal(3.0, 2.0, (400, 3)))
    prior = empirical_prior(data, 5, "diag", pseudo_counts=4.0, covariance_fraction=0.5)
    np.testing.assert_allclose(prior.mean, data.mean(0))
    # prior mean of a component variance = fraction x data variance
    np.testing.assert_allclose(prior.scale_inv / (prior.dof - 2.0), 0.5 * data.var(0), rtol=1e-4)
    with pytest.raises(ValueError, match="covariance"):
        empirical_prior(data, 5, "spherical")
    with pytest.raises(ValueError, match="positive"):
        empirical_prior(data, 5, "full", pseudo_counts=0.0)
