"""SVI on the SLDS with z summed out: the collapsed model's log joint against brute-force enumeration
of z, its ELBO against the Laplace-EM guide's at the same q(x), and an SVI fit with the chain guide."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro import handlers
from numpyro.infer import Trace_ELBO
from numpyro.infer.util import log_density
from scipy.stats import multivariate_normal

from navsds.inference.cavi import CAVI
from navsds.inference.collapsed import CollapsedSLDS, MarginalARHMM, chain_guide, fit_collapsed_svi
from navsds.inference.guides.laplace_em import SLDSGuide
from navsds.models.slds import SLDS
from navsds.models.slds_transitions import RecurrentTransitions, StationaryTransitions


def _prior_params(model, seed):
    def params():
        with handlers.scope(prefix=model.name, divider="/"):
            return model.sample_params()

    return handlers.seed(params, seed)()


def _brute_force_log_joint(p, x, y, u=None):
    """log p(x, y | θ) of one sequence (x [T, D], y [T, N]) by enumerating every z path, each term
    written from the definition (recurrent transitions)."""
    k, t_len = len(p.log_init), len(x)
    total = -np.inf
    for path in itertools.product(range(k), repeat=t_len):
        s = p.log_init[path[0]] + multivariate_normal(p.init_mean[path[0]], p.init_cov[path[0]]).logpdf(x[0])
        for t in range(1, t_len):
            logits = p.trans_logits[path[t - 1]] + p.R @ x[t - 1] + p.r
            if u is not None:
                logits = logits + p.W @ u[t]
            s += logits[path[t]] - np.logaddexp.reduce(logits)
            s += multivariate_normal(p.A[path[t]] @ x[t - 1] + p.b[path[t]], p.Q[path[t]]).logpdf(x[t])
        total = np.logaddexp(total, s)
    emit = sum(multivariate_normal(p.C @ x[t] + p.d, np.diag(p.obs_var)).logpdf(y[t]) for t in range(t_len))
    return total + emit


@pytest.mark.parametrize("num_inputs", [0, 1])
def test_the_collapsed_log_joint_is_the_slds_with_z_enumerated(num_inputs):
    model = SLDS(2, 2, 3, transitions=RecurrentTransitions(logit_scale=1.0, weight_scale=1.0, input_dim=num_inputs))
    collapsed = CollapsedSLDS(model)
    p = jax.tree_util.tree_map(np.asarray, _prior_params(model, 0))
    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(2, 4, 2)), rng.normal(size=(2, 4, 3))
    u = rng.normal(size=(2, 4, num_inputs)) if num_inputs else None
    sites = {**model.site_values(p), collapsed.x_site: jnp.asarray(x)}
    got, _ = log_density(collapsed, (jnp.asarray(y),), {"inputs": None if u is None else jnp.asarray(u)}, sites)
    per_sequence = [_brute_force_log_joint(p, x[b], y[b], None if u is None else u[b]) for b in range(2)]
    want = model.log_prior(p) + sum(per_sequence)
    np.testing.assert_allclose(got, want, rtol=1e-10)
    # trailing padding: the padded steps' x carry an N(0, I) ghost and their y nothing
    mask = np.array([[1, 1, 1, 1], [1, 1, 0, 0]], bool)
    y_pad = np.where(mask[..., None], y, 99.0)
    got_pad, _ = log_density(
        collapsed, (jnp.asarray(y_pad), jnp.asarray(mask)), {"inputs": None if u is None else jnp.asarray(u)}, sites
    )
    ghost = multivariate_normal(np.zeros(2), np.eye(2)).logpdf(x[1, 2:]).sum()
    want_pad = (
        model.log_prior(p)
        + _brute_force_log_joint(p, x[0], y[0], None if u is None else u[0])
        + _brute_force_log_joint(p, x[1, :2], y[1, :2], None if u is None else u[1, :2])
        + ghost
    )
    np.testing.assert_allclose(got_pad, want_pad, rtol=1e-10)


def _rotating_data(seed, num_sequences=12, num_steps=30):
    """Two rotating 2-D regimes switching at random, seen through a random C [3, 2] with noise 0.1."""
    rng = np.random.default_rng(seed)

    def rot(a):
        return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])

    a = np.stack([0.97 * rot(0.3), 0.97 * rot(-0.3)])
    c = rng.normal(size=(3, 2))
    x = np.zeros((num_sequences, num_steps, 2))
    for i in range(num_sequences):
        z, x[i, 0] = 0, 2.0 * rng.normal(size=2)
        for t in range(1, num_steps):
            z = z if rng.random() < 0.9 else 1 - z
            x[i, t] = a[z] @ x[i, t - 1] + 0.1 * rng.normal(size=2)
    return jnp.asarray(x @ c.T + 0.1 * rng.normal(size=(num_sequences, num_steps, 3)))


def _collapsed_elbo(collapsed, state, y, mask, particles=4000):
    loss = Trace_ELBO(num_particles=particles, vectorize_particles=True).loss
    guide = chain_guide(collapsed, state, mask)
    # jitted: op-by-op, the 4000 vectorised particles' model and guide compile every primitive
    negative_loss = jax.jit(lambda key: -loss(key, {}, collapsed, guide, y, mask))
    draws = [negative_loss(jax.random.PRNGKey(i)) for i in range(2)]
    return float(np.mean(draws)), abs(float(draws[0] - draws[1]))


@pytest.mark.parametrize("num_states", [1, 2])
def test_at_the_same_q_x_the_collapsed_elbo_bounds_the_laplace_em_one_and_equals_it_with_one_state(num_states):
    """log sum_z p(z, x, y) >= E_q(z)[log p(z, x, y)] + H[q(z)] for every x: at Laplace-EM's own q(x) the
    collapsed ELBO is the larger, by the mean-field gap; with one state there is no z and they agree.
    Stationary transitions keep the Laplace-EM ELBO exact (no Monte Carlo normaliser)."""
    y = _rotating_data(0)
    mask = jnp.asarray(np.arange(30)[None, :] < np.array([30] * 8 + [22] * 4)[:, None])
    model = SLDS(num_states, 2, 3, transitions=StationaryTransitions())
    fit = CAVI(model, SLDSGuide(model)).run(jax.random.PRNGKey(0), 8, y, mask, progress_bar=False)
    laplace_em = -float(fit.losses[-1])
    collapsed, spread = _collapsed_elbo(CollapsedSLDS(model), fit.state, y, mask)
    tol = 3.0 * spread + 1e-6 * abs(laplace_em)
    # measured: one state 98.883 against 98.880 (MC spread 0.009); two states 404.80 against 402.13
    if num_states == 1:
        assert abs(collapsed - laplace_em) < tol, (collapsed, laplace_em, tol)
    else:
        assert collapsed > laplace_em - tol, (collapsed, laplace_em, tol)


def test_svi_with_the_chain_guide_fits_an_rslds_as_well_as_laplace_em():
    """From Laplace-EM's initialisation, SVI on the collapsed recurrent SLDS climbs to the ELBO of 20
    Laplace-EM sweeps from the same start (the two bound the same log p(y, θ); the collapsed family
    is the tighter, Laplace-EM's closed-form steps the faster: 20 sweeps against 3000 SVI steps)."""
    y = _rotating_data(1)
    model = SLDS(2, 2, 3, transitions=RecurrentTransitions())
    guide = SLDSGuide(model)
    start = jax.jit(guide.init)(jax.random.PRNGKey(0), y)
    laplace_em = CAVI(model, guide).run(jax.random.PRNGKey(0), 20, y, progress_bar=False, init_state=start)
    collapsed = CollapsedSLDS(model)
    result, _ = fit_collapsed_svi(jax.random.PRNGKey(1), collapsed, start, y, progress_bar=False)
    steps = y.shape[0] * y.shape[1]
    first, last = (-float(np.mean(result.losses[i])) / steps for i in (slice(0, 20), slice(-100, None)))
    # measured: 0.405 over the first steps, 0.678 over the last 100; Laplace-EM 0.485 after one sweep, 0.673 after 20
    assert last > first + 0.2
    assert last > -float(laplace_em.losses[-1]) / steps - 0.02


def test_the_marginal_arhmm_is_the_observed_state_slds_with_z_enumerated():
    """MarginalARHMM (z summed out by the forward algorithm in one factor) scores the observed-state
    SLDS's own log joint, which numpyro's funsor enumeration of the scanned model computes."""
    from numpyro.contrib.funsor import config_enumerate, enum
    from numpyro.contrib.funsor import log_density as enumerated_log_density

    model = SLDS(2, 2, transitions=RecurrentTransitions(), emissions=None)
    x = jnp.asarray(np.cumsum(np.random.default_rng(0).normal(size=(3, 6, 2)), axis=1))
    params = _prior_params(model, 1)
    sites = model.site_values(params)
    marginal, _ = log_density(MarginalARHMM(model), (x,), {}, sites)
    # funsor sums z out of the model at fixed parameters (their sites hidden: log p(x | θ))
    fixed = handlers.block(handlers.substitute(model, data=sites), hide=list(sites))
    enumerated, _ = enumerated_log_density(enum(config_enumerate(fixed), -2), (x,), {}, {})
    np.testing.assert_allclose(marginal, enumerated + model.log_prior(params), rtol=1e-10)
    with pytest.raises(ValueError, match="observed-state SLDS"):
        MarginalARHMM(SLDS(2, 2))
