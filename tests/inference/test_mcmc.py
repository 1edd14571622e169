"""NUTS helpers (navsds.inference.mcmc): the draws of a conjugate model match its closed-form
posterior, thinning keeps every n-th draw, scoped site names survive the arviz conversion, and bad
settings name the argument."""

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest
from numpyro import handlers

from navsds.inference.mcmc import arviz_name, draws_to_arviz, flatten_chains, run_nuts


def normal_mean(x):
    with handlers.scope(prefix="m", divider="/"):
        mu = numpyro.sample("mu", dist.Normal(0.0, 1.0))
        with numpyro.plate("items", x.shape[0]):
            numpyro.sample("obs", dist.Normal(mu, 1.0), obs=x)


def test_nuts_draws_match_the_conjugate_posterior_and_thinning_keeps_every_second():
    x = jnp.asarray(np.random.default_rng(0).normal(1.5, 1.0, 20))
    post_mean, post_var = float(x.sum()) / 21, 1.0 / 21
    draws = run_nuts(normal_mean, (x,), jax.random.PRNGKey(0), num_warmup=200, num_samples=800, num_chains=2,
                     thinning=2)
    assert draws.samples["m/mu"].shape == (2, 400) and draws.diverging.shape == (2, 400)
    assert draws.num_chains == 2 and not draws.diverging.any()
    mu = np.asarray(flatten_chains(draws.samples)["m/mu"])
    assert mu.shape == (800,)
    # 800 nearly independent draws: the mean within 4 standard errors, the variance within 25 %
    assert abs(mu.mean() - post_mean) < 4 * np.sqrt(post_var / 800)
    assert mu.var() == pytest.approx(post_var, rel=0.25)

    dt = draws_to_arviz(draws.samples, {"obs": np.zeros((2, 400, 3))}, {"diverging": draws.diverging})
    assert arviz_name("m/mu") == "m.mu"
    assert dt["posterior"]["m.mu"].shape == (2, 400)
    assert set(dt.children) >= {"posterior", "log_likelihood", "sample_stats"}


@pytest.mark.parametrize(
    ("name", "value"), [("num_samples", 0), ("num_chains", 0), ("thinning", 0), ("num_warmup", -1)]
)
def test_bad_settings_name_the_argument(name, value):
    with pytest.raises(ValueError, match=name):
        run_nuts(normal_mean, (jnp.zeros(3),), jax.random.PRNGKey(0), **{name: value})
