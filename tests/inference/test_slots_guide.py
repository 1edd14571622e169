"""The step CAVI Q(I) Q(z, s | I) Q(c) against brute-force enumeration of every (existence, component,
association) with the positions integrated analytically: exact with one slot or unambiguous
associations, a lower bound otherwise, never decreasing; its closed-form ELBO is numpyro's."""

import itertools
from functools import partial

import jax
import numpy as np
import pytest
from scipy.stats import multivariate_normal, norm

from navsds.inference.cavi import CAVI
from navsds.inference.guides.slots import (
    SlotsGuide,
    association_logits,
    elbo,
    initial_association,
    initial_state,
    solve,
    step_terms,
)
from navsds.models.association import IMPOSSIBLE, ConstantVelocity
from tests.models.test_association import enumerated_log_evidence, tiny_case


@partial(jax.jit, static_argnums=0)
def _terms(model, inputs, prior):
    return step_terms(model, inputs, prior)


@partial(jax.jit, static_argnums=(0, 3))
def _solve(model, inputs, prior, max_iters=200):
    terms = step_terms(model, inputs, prior)
    return solve(terms, initial_state(terms), max_iters=max_iters, tol=1e-13)


def brute_force(model, inputs, prior):
    """Exact log evidence of the model the CAVI solves (the module docstring's approximations A1 and
    A2 built in), by enumeration of (I, z, c) and a Gaussian integral over s per slot; and the
    posterior marginals P(I_m = 1) [M], P(z_m | I_m = 1) [M, K], P(c_l = m) [L, M]."""
    pda = model.pedestrians.association
    t = jax.tree_util.tree_map(np.asarray, _terms(model, inputs, prior))
    nodes, r = t.nodes[..., :2], t.comp_cov[:, :2, :2]
    m, k = t.log_w.shape
    flag, det, y = np.asarray(inputs.flag) > 0, t.detect > 0, np.asarray(inputs.obs)
    n_obs = len(flag)
    false = np.log(pda.p_false) + norm.logpdf(y, np.asarray(inputs.ego), pda.clutter_std).sum(-1)
    pad = norm.logpdf(y, pda.padding, pda.obs_std).sum(-1)
    configs, values = [], []
    for exists in itertools.product([0, 1], repeat=m):
        for z in itertools.product(range(k), repeat=m):
            base = sum(t.log_exists[j, exists[j]] + t.log_w[j, z[j]] for j in range(m)) - n_obs * np.log(m)
            for c in itertools.product(range(m), repeat=n_obs):
                lp = base
                for j in range(m):
                    hits = [i for i in range(n_obs) if c[i] == j and det[i] and exists[j]]
                    if hits:  # the reports slot j explains, jointly Gaussian through s_j
                        cov = np.kron(np.ones((len(hits), len(hits))), r[j]) + pda.obs_std**2 * np.eye(2 * len(hits))
                        lp += multivariate_normal.logpdf(y[hits].ravel(), np.tile(nodes[j, z[j]], len(hits)), cov)
                        lp += len(hits) * np.log(pda.p_detect)
                misses = np.zeros(m, int)  # unflagged slots explained by each existing pedestrian
                for i in range(n_obs):
                    j = c[i]
                    if flag[i] and not (det[i] and exists[j]):
                        lp += false[i]
                    elif not flag[i]:
                        lp += pad[i]
                        if exists[j]:
                            misses[j] += 1
                        else:
                            lp += np.log1p(-pda.p_false)
                for j in range(m):
                    # the pedestrian is seen with probability f (its component's visible share, A2 /
                    # A2'), the same for every report it leaves missed
                    f = float(t.node_visible[j, z[j]])
                    seen = np.log1p(-pda.p_detect) * misses[j] + (np.log(f) if f > 0 else -np.inf)
                    unseen = np.log1p(-pda.p_false) * misses[j] + (np.log1p(-f) if f < 1 else -np.inf)
                    lp += np.logaddexp(seen, unseen)
                configs.append((exists, z, c))
                values.append(lp)
    values = np.array(values)
    total = np.logaddexp.reduce(values)
    w = np.exp(values - total)
    p_exists = np.array([sum(wi for (e, _, _), wi in zip(configs, w, strict=True) if e[j]) for j in range(m)])
    p_comp = (
        np.array(
            [
                [sum(wi for (e, z, _), wi in zip(configs, w, strict=True) if e[j] and z[j] == kk) for kk in range(k)]
                for j in range(m)
            ]
        )
        / p_exists[:, None]
    )
    p_assoc = np.array(
        [
            [sum(wi for (_, _, c), wi in zip(configs, w, strict=True) if c[i] == j) for j in range(m)]
            for i in range(n_obs)
        ]
    )
    return total + float(t.constant), p_exists, p_comp, p_assoc


def _check_exact(case, atol):
    model, inputs, prior = case
    sol = _solve(model, inputs, prior)
    log_ev, p_exists, p_comp, p_assoc = brute_force(model, inputs, prior)
    np.testing.assert_allclose(sol.elbo, log_ev, atol=atol, rtol=0)
    np.testing.assert_allclose(jax.nn.sigmoid(sol.state.logit_exists), p_exists, atol=atol)
    np.testing.assert_allclose(np.exp(sol.state.log_q_comp), p_comp, atol=atol)
    np.testing.assert_allclose(np.exp(sol.state.log_q_assoc), p_assoc, atol=atol)
    return sol, p_exists


@pytest.mark.parametrize(
    ("flag", "obs", "dynamics"),
    [([1, 0], [[6.3, -3.4], [0.0, 0.0]], ConstantVelocity()), ([0, 0], [[0.0, 0.0]] * 2, None)],
)
def test_one_slot_cavi_is_the_exact_posterior(flag, obs, dynamics):
    # no association ambiguity: the structured family holds the exact posterior of the CAVI's model;
    # with ConstantVelocity (D = 4) the reports touch the position and the velocity rides along
    sol, p_exists = _check_exact(tiny_case(1, flag, obs, spread=0.7, dynamics=dynamics), atol=1e-9)
    assert (p_exists[0] > 0.9) if flag[0] else (p_exists[0] < 0.4)  # the cases say something
    d = 2 if dynamics is None else 4
    assert sol.posterior.mean.shape == (1, d) and np.all(np.linalg.eigvalsh(np.asarray(sol.posterior.cov)) > 0)


@pytest.mark.parametrize("flag", [[0, 0], [1, 0]])
def test_a_component_straddling_a_shadow_edge_is_seen_by_its_share(flag):
    # visibility_points = 3: each component's visible share f is a 3 x 3 rule over the component, so
    # f is fractional where it straddles the shadow's edge; with one slot the structured family still
    # holds the exact posterior of that model (enumeration over v as well as I, z and c)
    model, inputs, prior = tiny_case(1, flag, [[6.3, -3.4], [0.0, 0.0]], spread=0.5, visibility_points=3)
    f = np.asarray(_terms(model, inputs, prior).node_visible)
    assert np.any((f > 0.01) & (f < 0.99))  # the case has straddling components
    _check_exact((model, inputs, prior), atol=1e-9)


def test_unambiguous_associations_reach_the_exact_posterior():
    # two reports, each close to one slot only, and false alarms rare: the exact posterior is the
    # CAVI fixed point (with p_false = 0.05 the "false alarm + other slot" reading keeps ~1e-4 of the
    # mass and the gap is ~3e-6 nats)
    case = tiny_case(2, [1, 1], [[6.3, -3.4], [0.3, 2.7]], spread=0.7, p_false=1e-5)
    sol, p_exists = _check_exact(case, atol=1e-8)
    assert p_exists.min() > 0.99
    np.testing.assert_allclose(np.exp(sol.state.log_q_assoc), np.eye(2), atol=1e-8)


@pytest.mark.parametrize("visibility_points", [1, 3])
def test_ambiguous_associations_give_a_lower_bound_that_never_decreases(visibility_points):
    # one report between two slots and an unflagged slot: mean field over c is not exact
    model, inputs, prior = tiny_case(2, [1, 0], [[3.0, -1.0], [0.0, 0.0]], spread=0.7,
                                     visibility_points=visibility_points)
    log_ev, _, _, p_assoc = brute_force(model, inputs, prior)
    assert 0.05 < p_assoc[0, 0] < 0.95
    guide = SlotsGuide(model)
    result = CAVI(model, guide).run(jax.random.PRNGKey(0), 25, inputs, prior, progress_bar=False)
    values = -np.asarray(result.losses)
    assert np.all(np.diff(values) >= -1e-10)
    assert values[-1] < log_ev - 1e-3
    assert values[-1] > log_ev - 1.0  # but not a loose one
    # the sweep's ELBO is the general ELBO of the state it returns
    np.testing.assert_allclose(elbo(_terms(model, inputs, prior), result.state), values[-1], rtol=1e-12)


def test_the_first_association_is_each_report_on_its_own():
    # from the broad start, mean field would hand a report to "nothing" (here a padding slot that
    # never exists: E log N charges a broad Q(s) ~ tr Cov / 2 sigma^2 = 300 nats); the PDA gate gives
    # it to the slot that could have made it
    model, inputs, prior = tiny_case(3, [1, 0], [[0.3, 2.7], [0.0, 0.0]], spread=0.7, obs_std=0.05)
    prior = prior._replace(logit_exists=prior.logit_exists.at[2].set(IMPOSSIBLE))
    terms = _terms(model, inputs, prior)
    start = initial_state(terms)
    assert np.exp(association_logits(terms, start))[0, 1] < 0.5  # what mean field would do
    assert np.exp(initial_association(terms, start))[0, 1] > 0.99


def test_cavi_elbo_equals_numpyro_enumeration_where_its_approximations_are_exact():
    # spread = 1 (point masses: A2 exact), a report on a visible node of each slot, 10 sigma from any
    # hidden node (A1 exact), false alarms rare: no ambiguity left, so the ELBO is log p(o)
    model, inputs, prior = tiny_case(2, [1, 1], [[0.0, 0.0]] * 2, spread=1.0, obs_std=0.1, p_false=1e-5)
    terms = _terms(model, inputs, prior)
    nodes, visible = np.asarray(terms.nodes), np.asarray(terms.node_visible) > 0
    reports = np.stack([nodes[j, np.flatnonzero(visible[j])[0]] for j in range(2)]) + 0.05
    hidden = nodes[~visible]
    assert np.min(np.linalg.norm(reports[:, None] - hidden[None], axis=-1)) > 1.0 and len(hidden) > 0
    inputs = inputs._replace(obs=reports)
    np.testing.assert_allclose(
        _solve(model, inputs, prior).elbo, enumerated_log_evidence(model, inputs, prior), atol=1e-8
    )


def test_closed_form_elbo_matches_numpyro_monte_carlo():
    # one slot, spread = 1, nothing seen: the CAVI's model is numpyro's (A1, A2 exact)
    model, inputs, prior = tiny_case(1, [0, 0], [[0.0, 0.0]] * 2, spread=1.0)
    guide = SlotsGuide(model)
    cavi = CAVI(model, guide)
    terms = _terms(model, inputs, prior)
    # jitted: numpyro's vectorised particles traced op by op cost more than one compile
    estimate = jax.jit(partial(cavi.monte_carlo_loss, num_particles=4000))
    start = initial_state(terms)  # the paper's start, not the optimum: the estimate has variance
    closed = -float(elbo(terms, start))
    assert abs(closed - float(estimate(jax.random.PRNGKey(1), start, inputs, prior))) < 0.01 * abs(closed)
    # the optimum is the exact posterior: log p - log q is constant, so the estimate is exact
    state = _solve(model, inputs, prior).state
    assert -float(elbo(terms, state)) < closed
    np.testing.assert_allclose(estimate(jax.random.PRNGKey(2), state, inputs, prior), -elbo(terms, state), rtol=1e-8)


def test_bad_input_is_refused_before_fitting():
    model, inputs, prior = tiny_case(2, [1, 0], [[0.3, 2.7], [0.0, 0.0]])
    guide = SlotsGuide(model)
    with pytest.raises(ValueError, match="observation slots"):
        guide.check_input(inputs._replace(flag=inputs.flag[:1], obs=inputs.obs[:1]), prior)
    with pytest.raises(ValueError, match="SlotPrior"):
        guide.check_input(inputs, prior._replace(mean=prior.mean[:1]))


def test_a_report_far_from_every_slot_is_nothing_and_leaves_the_slots_be():
    # a pedestrian appearing outside every region (synthetic scene 2, step 1): the PDA gate's
    # (1 - rho) share put it on every slot, the slot blocks then charged each d^2 / (2 sigma^2) nats
    # as if it existed, and every slot's existence collapsed to 0; the padding slot ("nothing")
    # must take it and the slots keep (about) their prior
    model, inputs, prior = tiny_case(3, [1, 0], [[40.0, -30.0], [0.0, 0.0]], spread=0.7, obs_std=0.05)
    prior = prior._replace(logit_exists=prior.logit_exists.at[2].set(IMPOSSIBLE))
    terms = _terms(model, inputs, prior)
    assert np.exp(initial_association(terms, initial_state(terms)))[0, 2] > 0.99
    sol = _solve(model, inputs, prior)
    p = np.asarray(jax.nn.sigmoid(sol.state.logit_exists))[:2]
    assert np.all(p > 0.3)  # from 0.4 / 0.47 (slot 1, in the open, falls a little: nothing seen there)
    assert np.exp(np.asarray(sol.state.log_q_assoc))[0, 2] > 0.99
