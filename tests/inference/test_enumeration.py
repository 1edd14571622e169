"""Summing enumerated sites out (navsds.inference.enumeration): the log joint equals brute-force
enumeration of every assignment on a tiny scoped model and the GMM guide's exact log joint; the
collapsed model's Trace_ELBO at a point is that log joint; unscoped plates keep the site names."""

import itertools
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest
from numpyro import handlers
from numpyro.infer import Trace_ELBO
from scipy.stats import norm

from navsds.inference.cavi import CAVI
from navsds.inference.enumeration import collapsed_model, enumerated_log_joint, unscoped_plates
from navsds.inference.guides.gmm import GMMGuide
from navsds.inference.svi import auto_guide
from navsds.models.mixtures import GMM, empirical_prior

WEIGHTS = np.array([0.3, 0.7])


def scoped_mixture(x):
    with handlers.scope(prefix="mix", divider="/"):
        loc = numpyro.sample("loc", dist.Normal(0.0, 3.0).expand([2]).to_event(1))
        with numpyro.plate("items", x.shape[0]):
            z = numpyro.sample("z", dist.Categorical(jnp.asarray(WEIGHTS)), infer={"enumerate": "parallel"})
            numpyro.sample("obs", dist.Normal(loc[z], 1.0), obs=x)


def test_the_log_joint_is_the_sum_over_every_assignment():
    x = np.array([-1.0, 0.4, 2.5])
    loc = np.array([-0.8, 1.9])
    brute = np.log(sum(
        np.prod([WEIGHTS[k] * norm.pdf(x[n], loc[k], 1.0) for n, k in enumerate(z)])
        for z in itertools.product(range(2), repeat=3)
    )) + norm.logpdf(loc, 0.0, 3.0).sum()
    got = enumerated_log_joint(scoped_mixture)({"mix/loc": jnp.asarray(loc)}, (jnp.asarray(x),))
    assert float(got) == pytest.approx(brute, rel=1e-12)


def test_unscoped_plates_restore_the_plate_names_and_keep_the_site_names():
    trace = handlers.trace(handlers.seed(unscoped_plates(scoped_mixture), 0)).get_trace(jnp.zeros(3))
    assert "mix/z" in trace and "mix/loc" in trace
    assert [f.name for f in trace["mix/z"]["cond_indep_stack"]] == ["items"]

    def slash_plate():  # a plate named with a "/" and no scope (the scene model's "pda/slots")
        with numpyro.plate("pda/slots", 2):
            numpyro.sample("e", dist.Bernoulli(0.5))

    trace = handlers.trace(handlers.seed(unscoped_plates(slash_plate), 0)).get_trace()
    assert [f.name for f in trace["e"]["cond_indep_stack"]] == ["pda/slots"]


def gaussian(n, seed):
    return jnp.asarray(np.random.default_rng(seed).normal([1.0, -2.0], [0.7, 1.3], (n, 2)))


def two_clusters(n, seed):
    rng = np.random.default_rng(seed)
    z = rng.integers(0, 2, n)
    return jnp.asarray(np.array([[-3.0, 0.0], [3.0, 1.0]])[z] + rng.normal(0.0, 0.6, (n, 2)))


def test_enumerated_log_joint_and_the_collapsed_model_match_map_em():
    # the funsor path (plates unscoped) against the guide's exact log joint, with K = 1 (a size-1
    # plate, numpyro #1448) and K = 2
    for k, x in ((1, gaussian(50, 4)), (2, two_clusters(50, 5))):
        model = GMM(empirical_prior(x, k, "diag"), "diag")
        guide = GMMGuide(model, point_estimate=True)
        state = CAVI(model, guide).run(jax.random.PRNGKey(0), 10, x, progress_bar=False).state
        exact = float(jax.jit(guide.elbo)(state, x))
        values = guide.site_values(state)
        # jitted: funsor run eagerly compiles op by op
        assert float(jax.jit(enumerated_log_joint(model))(values, (x,))) == pytest.approx(exact, rel=1e-10)
        collapsed = collapsed_model(model, (x,), ["gmm/component"])
        delta = auto_guide(collapsed, "delta", [], values)
        params = {f"{name}_auto_loc": v for name, v in values.items()}
        handlers.seed(delta, 0)(x)  # the autoguide sets itself up on a first (eager) call, outside jit
        loss = jax.jit(partial(Trace_ELBO().loss, jax.random.PRNGKey(0)), static_argnums=(1, 2))(
            params, collapsed, delta, x
        )
        assert -float(loss) == pytest.approx(exact, rel=1e-10)
