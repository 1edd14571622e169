"""A model's continuous latent sites (navsds.inference.latent_sites): names, supports and shapes in
model order without the discrete or observed ones, and prior medians inside each support."""

import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro.distributions import constraints

from navsds.inference.latent_sites import latent_site_shapes, prior_medians


def model(x):
    w = numpyro.sample("w", dist.Dirichlet(jnp.ones(3)))
    with numpyro.plate("components", 3):
        prec = numpyro.sample("prec", dist.Gamma(2.0, 1.0))
        loc = numpyro.sample("loc", dist.Normal(0.0, 1.0))
    with numpyro.plate("items", x.shape[0]):
        z = numpyro.sample("z", dist.Categorical(w), infer={"enumerate": "parallel"})
        numpyro.sample("obs", dist.Normal(loc[z], 1.0 / jnp.sqrt(prec[z])), obs=x)


def test_site_shapes_in_model_order_without_discrete_or_observed_sites():
    x = jnp.zeros(4)
    sites = latent_site_shapes(model, (x,), discrete=["z"])
    assert list(sites) == ["w", "prec", "loc"]
    assert sites["w"] == (constraints.simplex, (3,))
    assert sites["prec"][0] is constraints.positive and sites["prec"][1] == (3,)
    assert sites["loc"] == (constraints.real, (3,))
    assert "z" in latent_site_shapes(model, (x,))  # discrete sites are latent too unless named


def test_prior_medians_lie_in_each_support_with_the_sites_shapes():
    x = jnp.zeros(4)
    medians = prior_medians(model, (x,), discrete=["z"])
    assert set(medians) == {"w", "prec", "loc"}
    assert all(medians[name].shape == shape for name, (_, shape) in latent_site_shapes(model, (x,), ["z"]).items())
    np.testing.assert_allclose(float(jnp.sum(medians["w"])), 1.0, rtol=1e-12)
    assert bool(jnp.all(medians["w"] > 0)) and bool(jnp.all(medians["prec"] > 0))
    # a median, not a draw: near the Gamma(2, 1) median 1.68 and the Normal's 0
    assert bool(jnp.all(jnp.abs(medians["prec"] - 1.68) < 1.0)) and bool(jnp.all(jnp.abs(medians["loc"]) < 1.0))
