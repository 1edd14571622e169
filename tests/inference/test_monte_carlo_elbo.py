"""numpyro's Monte Carlo -ELBO (navsds.inference.monte_carlo_elbo): it estimates a CAVI guide's
closed-form ELBO within its standard error, and the guide's draws carry the log q numpyro scores."""

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest

from navsds.inference.guides.gmm import GMMGuide
from navsds.inference.monte_carlo_elbo import guide_draws, monte_carlo_neg_elbo
from navsds.models.mixtures import GMM, empirical_prior


def two_clusters(n, seed):
    rng = np.random.default_rng(seed)
    z = rng.integers(0, 2, n)
    return jnp.asarray(np.array([[-3.0, 0.0], [3.0, 1.0]])[z] + rng.normal(0.0, 0.6, (n, 2)))


def test_cavi_closed_form_elbo_equals_numpyro_monte_carlo_on_a_fixed_state():
    # a state away from the optimum (random responsibilities), where the Monte Carlo has variance
    x = two_clusters(60, 2)
    model = GMM(empirical_prior(x, 2, "diag"), "diag")
    guide = GMMGuide(model, kmeans_iters=0)
    state = jax.jit(guide.init)(jax.random.PRNGKey(0), x)
    state = state._replace(log_resp=jax.nn.log_softmax(jax.random.normal(jax.random.PRNGKey(1), (60, 2)), axis=1))
    mc, se = monte_carlo_neg_elbo(model, guide.bind(state), (x,), jax.random.PRNGKey(2), num_particles=3000)
    closed = -float(jax.jit(guide.elbo)(state, x))
    assert se > 0.01  # the check has teeth
    assert abs(mc - closed) < 4 * se, (mc, closed, se)


def test_the_draws_log_q_is_the_guides_log_density():
    def guide():
        numpyro.sample("a", dist.Normal(1.0, 2.0))
        numpyro.sample("b", dist.Gamma(3.0, 2.0))

    draws, log_q = guide_draws(guide, (), jax.random.PRNGKey(0), 50, ["a", "b"])
    assert draws["a"].shape == draws["b"].shape == log_q.shape == (50,)
    expected = dist.Normal(1.0, 2.0).log_prob(draws["a"]) + dist.Gamma(3.0, 2.0).log_prob(draws["b"])
    np.testing.assert_allclose(log_q, expected, rtol=1e-12)


def test_a_guide_equal_to_the_posterior_gives_minus_the_log_evidence_with_no_spread():
    # x ~ N(mu, 1), mu ~ N(0, 1): posterior N(x / 2, 1 / 2), evidence N(x | 0, 2)
    x = 1.3

    def model():
        mu = numpyro.sample("mu", dist.Normal(0.0, 1.0))
        numpyro.sample("x", dist.Normal(mu, 1.0), obs=x)

    def guide():
        numpyro.sample("mu", dist.Normal(x / 2, np.sqrt(0.5)))

    mean, se = monte_carlo_neg_elbo(model, guide, (), jax.random.PRNGKey(0), num_particles=200)
    assert mean == pytest.approx(-float(dist.Normal(0.0, np.sqrt(2.0)).log_prob(x)), abs=1e-10)
    assert se < 1e-10
    with pytest.raises(ValueError, match="num_particles"):
        monte_carlo_neg_elbo(model, guide, (), jax.random.PRNGKey(0), num_particles=0)
