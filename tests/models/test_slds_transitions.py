"""The transitions parts' own maths beyond their log densities (those are tested against the
definition in test_slds.py): the stationary rows and pi0 at their Dirichlet MAP, the recurrent
parts' L-BFGS M-step at the maximum of the expected log joint written densely from their
``log_probs``, the simplex starts, and the mode probabilities the slot dynamics use."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro import handlers

from navsds.models.slds import SLDS
from navsds.models.slds_params import log_density_at
from navsds.models.slds_transitions import (
    RecurrentOnlyTransitions,
    RecurrentTransitions,
    StationaryTransitions,
)

K, D = 3, 2


def prior_params(model, seed):
    def params():
        with handlers.scope(prefix=model.name, divider="/"):
            return model.sample_params()

    return handlers.seed(params, seed)()


def posteriors(seed, num_sequences=4, num_draws=3, num_steps=7, num_inputs=0):
    """Random q(z_{t-1}, z_t) [B, T-1, K, K] (each step's table sums to 1), draws of q(x)
    [B, S, T, D] and inputs [B, T, M] (or None)."""
    rng = np.random.default_rng(seed)
    pair = rng.gamma(1.0, size=(num_sequences, num_steps - 1, K, K))
    pair /= pair.sum(axis=(-2, -1), keepdims=True)
    xs = rng.normal(size=(num_sequences, num_draws, num_steps, D))
    u = rng.normal(size=(num_sequences, num_steps, num_inputs)) if num_inputs else None
    return jnp.asarray(pair), jnp.asarray(xs), None if u is None else jnp.asarray(u)


def test_the_stationary_m_step_is_the_dirichlet_map_of_the_rows():
    tr = StationaryTransitions(concentration=1.5, stickiness=3.0)
    p0 = prior_params(SLDS(K, D, transitions=tr), 0)
    pair, xs, _ = posteriors(0)
    new = tr.m_step(tr.statistics(pair, xs), p0)
    # the MAP of sum_ij n_ij log P_ij + log Dirichlet(P_i | a + s e_i), written out
    counts = np.asarray(pair).sum((0, 1)) + 0.5 + 3.0 * np.eye(K)
    np.testing.assert_allclose(np.exp(new.trans_logits), counts / counts.sum(1, keepdims=True), rtol=1e-12)

    def objective(log_p):
        p = p0._replace(trans_logits=log_p)
        site_prior = log_density_at(tr.sample, tr.site_values(p), K, D)[1]
        return float(jnp.sum(pair * tr.log_probs(p, xs[:, 0])) + site_prior)

    # and no other stochastic matrix scores higher
    best = objective(new.trans_logits)
    rng = np.random.default_rng(1)
    for _ in range(50):
        other = rng.dirichlet(np.ones(K), size=K)
        assert objective(jnp.log(jnp.asarray(other))) < best


def test_the_initial_state_m_step_is_the_dirichlet_map_of_pi0_and_stays_finite():
    tr = RecurrentTransitions(concentration=2.0)
    p0 = prior_params(SLDS(K, D, transitions=tr), 0)
    counts = jnp.array([3.0, 0.0, 7.0])
    got = np.exp(tr.initial_m_step(counts, p0).log_init)
    np.testing.assert_allclose(got, (counts + 1.0) / jnp.sum(counts + 1.0), rtol=1e-12)
    # concentration 1 and a state nobody starts in: its probability is tiny, its log finite (the
    # Dirichlet prior's 0 log 0 would be NaN), in float32 too
    flat = StationaryTransitions()
    for dtype in (jnp.float64, jnp.float32):
        log_init = flat.initial_m_step(jnp.asarray(counts, dtype), p0).log_init
        assert log_init.dtype == dtype and bool(jnp.all(jnp.isfinite(log_init)))
        np.testing.assert_allclose(np.exp(log_init), [0.3, 0.0, 0.7], atol=1e-6)


@pytest.mark.parametrize(
    "part",
    [
        RecurrentTransitions(logit_scale=2.0, weight_scale=1.5),
        RecurrentOnlyTransitions(logit_scale=2.0, weight_scale=1.5),
        RecurrentTransitions(logit_scale=2.0, weight_scale=1.5, input_dim=2),
    ],
    ids=["recurrent", "recurrent_only", "input_driven"],
)
def test_the_recurrent_m_step_maximises_the_expected_log_joint(part):
    """The L-BFGS M-step, from its statistics (the linear part's sums and the normaliser's rows laid out
    with the states leading), ends where the gradient of the objective written densely from the part's
    own log_probs and the log density of its sites vanishes: the MAP of the recurrence weights."""
    pair, xs, u = posteriors(2, num_inputs=part.input_dim)
    p0 = prior_params(SLDS(K, D, transitions=part), 3)
    new = jax.jit(lambda p: part.m_step(part.statistics(pair, xs, u), p, 200))(p0)

    def objective(theta):
        log_p, R, r, W = theta
        p = p0._replace(trans_logits=log_p, R=R, r=r, W=W)
        per_draw = part.log_probs(p, xs, None if u is None else u[:, None])  # [B, S, T-1, K, K]
        expected = jnp.sum(pair * jnp.mean(per_draw, axis=1))
        return expected + log_density_at(part.sample, part.site_values(p), K, D)[1]

    theta = (new.trans_logits, new.R, new.r, new.W)
    grads = jax.grad(objective)(theta)
    names = ("log_P", "R", "r", "W")
    for name, grad in zip(names, grads, strict=True):
        if grad is None or (name == "log_P" and isinstance(part, RecurrentOnlyTransitions)):
            continue  # recurrent-only transitions have no log_P (its zeros are not a parameter)
        assert float(jnp.max(jnp.abs(grad))) < 1e-6, name
    assert float(objective(theta)) > float(objective((p0.trans_logits, p0.R, p0.r, p0.W)))
    if isinstance(part, RecurrentOnlyTransitions):
        np.testing.assert_array_equal(new.trans_logits, 0.0)


def test_the_simplex_starts_are_the_dirichlet_posterior_means():
    initial, pairs = jnp.array([2.0, 0.0, 5.0]), jnp.arange(9.0).reshape(3, 3)
    sites = StationaryTransitions(concentration=2.0, stickiness=1.0).posterior_mean_sites(initial, pairs)
    np.testing.assert_allclose(sites["pi0"], (initial + 2.0) / jnp.sum(initial + 2.0))
    rows = pairs + 2.0 + jnp.eye(3)
    np.testing.assert_allclose(sites["P"], rows / rows.sum(1, keepdims=True))
    assert set(RecurrentTransitions().posterior_mean_sites(initial, pairs)) == {"pi0"}
    assert bool(jnp.all(RecurrentTransitions().posterior_mean_sites(initial, pairs)["pi0"] > 0))


@pytest.mark.parametrize("part", [StationaryTransitions(), RecurrentTransitions(), RecurrentOnlyTransitions()])
def test_the_mode_probabilities_are_the_stationary_distribution_of_the_chain_frozen_at_the_state(part):
    p = prior_params(SLDS(K, D, transitions=part), 4)
    u = jax.random.normal(jax.random.PRNGKey(0), (5, D))
    rho = part.mode_probabilities(p, u)  # [5, K]
    # the frozen chain's matrix at u, from the part's own log probabilities of a step from u
    trans = jnp.exp(part.log_probs(p, jnp.stack([u, u], axis=1))[:, 0])  # [5, K, K]
    np.testing.assert_allclose(rho.sum(-1), 1.0, rtol=1e-12)
    np.testing.assert_allclose(jnp.einsum("ai,aij->aj", rho, trans), rho, atol=1e-12)


def test_mode_logits_are_checked_for_what_the_part_can_weigh():
    stationary = StationaryTransitions()
    stationary.check_mode_logits(np.array([[np.log(0.5), np.log(0.5)], [0.0, -np.inf]]), "x")  # -inf: probability 0
    with pytest.raises(ValueError, match="x: the mode chain has no unique stationary distribution"):
        stationary.check_mode_logits(np.where(np.eye(2) > 0, 0.0, -np.inf), "x")
    with pytest.raises(ValueError, match="x has a non-finite value"):
        RecurrentTransitions().check_mode_logits(np.array([[0.0, -np.inf], [0.0, 0.0]]), "x")


def test_the_recurrence_prior_is_replaced_where_there_is_one():
    assert RecurrentTransitions().with_recurrence_prior(2.0) == RecurrentTransitions(logit_scale=2.0, weight_scale=2.0)
    assert RecurrentOnlyTransitions(input_dim=1).with_recurrence_prior(0.5) == RecurrentOnlyTransitions(
        logit_scale=0.5, weight_scale=0.5, input_dim=1
    )
    assert StationaryTransitions(stickiness=2.0).with_recurrence_prior(2.0) == StationaryTransitions(stickiness=2.0)
