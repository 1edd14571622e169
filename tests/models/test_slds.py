"""SLDS models: exact forward likelihood of the observed-state ARHMM against brute-force enumeration
and against numpyro's own enumeration of the model, padding, the transitions parts' terms against
their definition, the deprecated spellings, bad input."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro import handlers
from numpyro.contrib.funsor import config_enumerate, enum, log_density
from numpyro.infer import Predictive

from navsds.inference.collapsed import observed_log_likelihood
from navsds.inference.guides.laplace_em import SLDSGuide
from navsds.models.slds import SLDS
from navsds.models.slds_emissions import (
    GaussianEmissions,
    GeneralEmissions,
    IdentityEmissions,
    OrthogonalEmissions,
)
from navsds.models.slds_linear_dynamics import dynamics_log_lik
from navsds.models.slds_params import spd_inverse
from navsds.models.slds_transitions import (
    RecurrentOnlyTransitions,
    RecurrentTransitions,
    StationaryTransitions,
    Transitions,
)

#: The transitions parts by the form of their logits (the test's definitions below branch on it).
PARTS = {
    "stationary": StationaryTransitions,
    "recurrent": RecurrentTransitions,
    "recurrent_only": RecurrentOnlyTransitions,
}


def _params_fn(model):
    def params():
        with handlers.scope(prefix=model.name, divider="/"):
            return model.sample_params()

    return params


def prior_draw(model, seed, num_sequences, num_steps, inputs=None):
    """Parameter sites, assembled parameters and the sampled x [B, T, D] of one prior draw."""
    s = Predictive(model, num_samples=1)(
        jax.random.PRNGKey(seed), num_sequences=num_sequences, num_steps=num_steps, inputs=inputs
    )
    sites = {k: v[0] for k, v in s.items() if k not in (f"{model.name}/x", f"{model.name}/z", f"{model.name}/y")}
    p = handlers.substitute(handlers.seed(_params_fn(model), 0), data=sites)()
    return sites, p, s[f"{model.name}/x"][0].swapaxes(0, 1)


def prior_params(model, seed):
    """Assembled parameters of one prior draw, without simulating a path (the tests that only need
    parameters skip a whole Predictive run). Eager: jitting the prior's samplers compiles slower."""
    return handlers.seed(_params_fn(model), seed)()


@pytest.mark.parametrize("kind", ["stationary", "recurrent", "recurrent_only"])
def test_observed_state_likelihood_is_exact(kind):
    model = SLDS(2, 2, emissions=None, transitions=PARTS[kind]())
    sites, p, x = prior_draw(model, 0, 3, 5)
    exact = observed_log_likelihood(model, p, x)
    paths = np.array(list(itertools.product(range(2), repeat=5)))
    for b in range(3):
        dyn = dynamics_log_lik(p, x[b])
        trans = _reference_log_probs(p, kind, x[b])
        scores = p.log_init[paths[:, 0]] + dyn[np.arange(5), paths].sum(1)
        scores = scores + trans[np.arange(4), paths[:, :-1], paths[:, 1:]].sum(1)
        np.testing.assert_allclose(exact[b], jax.scipy.special.logsumexp(scores), rtol=1e-12)
    # the NumPyro model itself, z enumerated by numpyro's funsor machinery: log p(x | params)
    fixed = handlers.block(handlers.substitute(model, data=sites), hide=list(sites))
    ld, _ = log_density(enum(config_enumerate(fixed), -2), (x,), {}, {})
    np.testing.assert_allclose(ld, jnp.sum(exact), rtol=1e-10)
    np.testing.assert_allclose(
        model.log_prior(p),
        sum(
            jnp.sum(site["fn"].log_prob(site["value"]))
            for site in handlers.trace(handlers.seed(handlers.substitute(model, data=sites), 0)).get_trace(x).values()
            if site["name"] in sites
        ),
        rtol=1e-12,
    )


@pytest.mark.parametrize("kind", ["recurrent", "recurrent_only"])
def test_input_driven_likelihood_is_exact_and_is_the_models(kind):
    """With inputs, the forward algorithm equals brute-force enumeration of z over the definition's
    logits (W u_t in the switch into z_t), and numpyro's own enumeration of the model scores the same;
    padded steps, whatever their inputs hold (NaN here), change nothing."""
    model = SLDS(2, 2, emissions=None, transitions=PARTS[kind](input_dim=1))
    u = jnp.asarray(np.random.default_rng(0).choice([-2.0, 2.0], size=(3, 5, 1)))
    sites, p, x = prior_draw(model, 0, 3, 5, inputs=u)
    exact = observed_log_likelihood(model, p, x, inputs=u)
    paths = np.array(list(itertools.product(range(2), repeat=5)))
    for b in range(3):
        trans = _reference_log_probs(p, kind, x[b], u[b])
        scores = p.log_init[paths[:, 0]] + dynamics_log_lik(p, x[b])[np.arange(5), paths].sum(1)
        scores = scores + trans[np.arange(4), paths[:, :-1], paths[:, 1:]].sum(1)
        np.testing.assert_allclose(exact[b], jax.scipy.special.logsumexp(scores), rtol=1e-12)
    fixed = handlers.block(handlers.substitute(model, data=sites), hide=list(sites))
    ld, _ = log_density(enum(config_enumerate(fixed), -2), (x,), {"inputs": u}, {})
    np.testing.assert_allclose(ld, jnp.sum(exact), rtol=1e-10)
    mask = jnp.broadcast_to(jnp.arange(8) < 5, (3, 8))
    x_pad = jnp.concatenate([x, jnp.full((3, 3, 2), 7.0)], axis=1)
    u_pad = jnp.concatenate([u, jnp.full((3, 3, 1), jnp.nan)], axis=1)
    np.testing.assert_allclose(observed_log_likelihood(model, p, x_pad, mask, u_pad), exact, rtol=1e-12)
    ld_pad, _ = log_density(enum(config_enumerate(fixed), -2), (x_pad, mask), {"inputs": u_pad}, {})
    np.testing.assert_allclose(ld_pad, jnp.sum(exact), rtol=1e-10)


@pytest.mark.parametrize("kind", ["recurrent", "recurrent_only"])
def test_inputs_drive_the_sampled_switches_at_their_own_step(kind):
    """W = (+5, -5) and u_t = +-2: the model's z_t follows u_t (not u_{t-1}) in every sampled step t >= 1
    (a wrong switch has probability ~1e-9), with no recurrence or stickiness to blur it."""
    model = SLDS(2, 1, emissions=None, transitions=PARTS[kind](input_dim=1))
    u = jnp.asarray(np.random.default_rng(1).choice([-2.0, 2.0], size=(4, 30, 1)))
    sites = {"slds/W": jnp.array([[5.0], [-5.0]]), "slds/R": jnp.zeros((2, 1)), "slds/r": jnp.zeros(2)}
    if kind == "recurrent":
        sites["slds/log_P"] = jnp.zeros((2, 2))
    driven = handlers.substitute(model, data=sites)
    z = Predictive(driven, num_samples=1)(jax.random.PRNGKey(0), num_sequences=4, num_steps=30, inputs=u)["slds/z"][0]
    np.testing.assert_array_equal(z[1:].T, (u[:, 1:, 0] < 0).astype(int))


def _reference_logits(p, kind, x, u=None):
    """[..., T-1, K, K] the transition logits straight from the definition (row i: z_{t-1} = i); with
    inputs u [..., T, M], the input u_t of step t drives the switch into z_t."""
    k = p.log_init.shape[0]
    rec = x[..., :-1, :] @ p.R.T + p.r
    if u is not None:
        rec = rec + u[..., 1:, :] @ p.W.T
    if kind == "stationary":
        return jnp.broadcast_to(p.trans_logits, (*rec.shape[:-1], k, k))
    if kind == "recurrent_only":
        return jnp.broadcast_to(rec[..., None, :], (*rec.shape[:-1], k, k))
    return p.trans_logits + rec[..., None, :]


def _reference_log_probs(p, kind, x, u=None):
    return jax.nn.log_softmax(_reference_logits(p, kind, x, u), axis=-1)


@pytest.mark.parametrize(
    ("kind", "num_inputs"),
    [("stationary", 0), ("recurrent", 0), ("recurrent_only", 0), ("recurrent", 2), ("recurrent_only", 2)],
)
def test_fast_transition_terms_equal_the_definition(kind, num_inputs):
    """transition_log_probs / transition_normaliser / transition_log_lik (row and column sums and one
    normaliser per row, with a hand-written gradient) equal log_softmax of the full logits, in value
    and gradient; transition_curvature is the negative block-diagonal Hessian in x. With inputs, the
    logits of z_t gain W u_t (u_t, not u_{t-1})."""
    tr = PARTS[kind](input_dim=num_inputs) if num_inputs else PARTS[kind]()
    model = SLDS(3, 2, emissions=None, transitions=tr)
    p = prior_params(model, 1)
    p = p._replace(trans_logits=3.0 * jax.random.normal(jax.random.PRNGKey(2), (3, 3)))
    if kind != "stationary":
        p = p._replace(R=3.0 * jax.random.normal(jax.random.PRNGKey(3), (3, 2)), r=jnp.array([0.5, -1.0, 2.0]))
    x = jax.random.normal(jax.random.PRNGKey(4), (2, 6, 2))
    w = jax.random.uniform(jax.random.PRNGKey(5), (2, 5, 3, 3))
    u = None
    if num_inputs:
        assert p.W.shape == (3, num_inputs)
        p = p._replace(W=2.0 * jax.random.normal(jax.random.PRNGKey(6), (3, num_inputs)))
        u = jax.random.normal(jax.random.PRNGKey(7), (2, 6, num_inputs))
        # the inputs matter, and at the step they belong to
        shifted = jnp.concatenate([u[:, 1:], u[:, :1]], axis=1)
        change = tr.log_probs(p, x, u) - tr.log_probs(p, x, shifted)
        assert float(jnp.max(jnp.abs(change))) > 0.1
    ref = _reference_log_probs(p, kind, x, u)
    np.testing.assert_allclose(tr.log_probs(p, x, u), ref, atol=1e-12)
    np.testing.assert_allclose(
        tr.normaliser(p, x, u),
        jax.scipy.special.logsumexp(_reference_logits(p, kind, x, u), -1),
        rtol=1e-12,
    )
    np.testing.assert_allclose(tr.log_lik(p, x, w, u), jnp.sum(w * ref, axis=(-3, -2, -1)), rtol=1e-12)

    def with_theta(theta):
        return p._replace(trans_logits=theta[0], R=theta[1], r=theta[2], W=theta[3])

    def fast(theta, xx):
        return jnp.sum(tr.log_lik(with_theta(theta), xx, w, u))

    def slow(theta, xx):
        return jnp.sum(w * _reference_log_probs(with_theta(theta), kind, xx, u))

    theta = (p.trans_logits, p.R, p.r, p.W)
    for got, want in zip(jax.grad(fast, (0, 1))(theta, x), jax.grad(slow, (0, 1))(theta, x), strict=True):
        for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
    u0 = None if u is None else u[0]
    one = lambda xx: jnp.sum(w[0] * _reference_log_probs(p, kind, xx, u0))  # noqa: E731
    hess = -jax.jacrev(jax.jacrev(one))(x[0])  # [6, 2, 6, 2]
    blocks = jnp.stack([hess[t, :, t, :] for t in range(5)])
    np.testing.assert_allclose(tr.curvature(p, x[0], w[0], u0), blocks, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize(
    ("kind", "num_inputs"), [("stationary", 0), ("recurrent", 0), ("recurrent_only", 0), ("recurrent", 1)]
)
def test_mean_transition_factors_are_the_average_over_draws(kind, num_inputs):
    tr = PARTS[kind](input_dim=num_inputs) if num_inputs else PARTS[kind]()
    model = SLDS(3, 2, emissions=None, transitions=tr)
    p = prior_params(model, 2)
    xs = jax.random.normal(jax.random.PRNGKey(0), (2, 5, 7, 2))  # [B, S, T, D]
    u = jax.random.normal(jax.random.PRNGKey(1), (2, 7, 1)) if num_inputs else None
    per_draw = tr.log_probs(p, xs, None if u is None else u[:, None])
    shared, col, row = tr.mean_factors(p, xs, u)
    dense = shared + col[..., None, :] + row[..., :, None]
    np.testing.assert_allclose(dense, per_draw.mean(axis=1), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("kind", ["recurrent", "recurrent_only"])
def test_the_leading_layout_normaliser_equals_the_definition(kind):
    """leading_normaliser (the M-step's layout: states first, every draw and step on the trailing
    axes) equals logsumexp of the full logits, in value and in its hand-written gradient with respect
    to log_P and the recurrence logits."""
    tr = PARTS[kind]()
    model = SLDS(3, 2, emissions=None, transitions=tr)
    p = prior_params(model, 1)
    p = p._replace(trans_logits=3.0 * jax.random.normal(jax.random.PRNGKey(2), (3, 3)))
    rec = 3.0 * jax.random.normal(jax.random.PRNGKey(3), (3, 4, 5))  # [K, ...]
    weights = jax.random.uniform(jax.random.PRNGKey(4), (3, 4, 5))

    def reference(log_p, rec):
        shared = log_p if kind == "recurrent" else jnp.zeros_like(log_p)
        logits = jnp.moveaxis(rec, 0, -1)[..., None, :] + shared  # [..., i, j]
        return jnp.moveaxis(jax.scipy.special.logsumexp(logits, axis=-1), -1, 0)

    def fast(log_p, rec):
        return tr.leading_normaliser(p._replace(trans_logits=log_p), rec)

    np.testing.assert_allclose(fast(p.trans_logits, rec), reference(p.trans_logits, rec), rtol=1e-12)
    got = jax.grad(lambda a, b: jnp.sum(weights * fast(a, b)), (0, 1))(p.trans_logits, rec)
    want = jax.grad(lambda a, b: jnp.sum(weights * reference(a, b)), (0, 1))(p.trans_logits, rec)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)


def test_recurrent_normaliser_is_exact_for_wide_logits():
    """Logits spread over hundreds of nats (far past where a naive exp(logits) over- or underflows):
    the shifted-exponential normaliser still equals logsumexp."""
    model = SLDS(4, 2, emissions=None, transitions=RecurrentTransitions())
    p = prior_params(model, 0)
    p = p._replace(
        trans_logits=jnp.array([[300.0, -200.0, 0.0, 5.0]] * 4) * jnp.array([[1.0], [-1.0], [0.5], [0.1]]),
        R=jnp.array([[150.0, 0.0], [0.0, -150.0], [60.0, 60.0], [0.0, 0.0]]),
    )
    x = 3.0 * jax.random.normal(jax.random.PRNGKey(0), (20, 2))
    want = _reference_log_probs(p, "recurrent", x)
    np.testing.assert_allclose(model.transitions.log_probs(p, x), want, atol=1e-9)


def test_log_prior_is_finite_at_a_float32_fit_whose_inverted_covariance_rounds_asymmetric():
    """A dynamics covariance from a float32 Laplace-EM fit of the shared K = 10 benchmark (seed 2),
    whose triangular-solve inverse differed between its triangles by 5e-7: numpyro's
    ``positive_definite`` check (``isclose``) then refused the precision site and the fit's final ELBO
    was -inf. The inverse is exactly symmetric, and the log prior at that covariance is finite and
    equals its value at the float64 covariance to float32 precision."""
    q = np.array(
        [
            [0.01865513, 0.00027405, 0.00166016, -0.00082837],
            [0.00027405, 0.02230151, 0.0067659, 0.00113398],
            [0.00166016, 0.0067659, 0.03712791, 0.00180384],
            [-0.00082837, 0.00113398, 0.00180384, 0.02353593],
        ]
    )
    inv = spd_inverse(jnp.asarray(q, jnp.float32))
    np.testing.assert_array_equal(inv, inv.T)
    model = SLDS(1, 4)
    p64 = prior_params(model, 0)._replace(Q=jnp.asarray(q)[None])
    p32 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), p64)
    lp32 = model.log_prior(p32)
    assert np.isfinite(lp32)
    np.testing.assert_allclose(lp32, model.log_prior(p64), rtol=1e-5)


def test_observed_state_padding_is_exact():
    model = SLDS(3, 2, emissions=None, transitions=RecurrentTransitions())
    _, p, x = prior_draw(model, 1, 2, 6)
    padded = jnp.concatenate([x, 100.0 * jnp.ones((2, 4, 2))], axis=1)
    mask = jnp.arange(10) < 6
    # jitted: op-by-op dispatch of the scans costs more than compiling them
    loglik = jax.jit(observed_log_likelihood, static_argnums=0)
    a = loglik(model, p, x, None)
    b = loglik(model, p, padded, jnp.broadcast_to(mask, (2, 10)))
    np.testing.assert_allclose(a, b, rtol=1e-13)


def test_latent_state_padding_gives_the_same_elbo():
    # stationary transitions: no Monte Carlo, so padded and unpadded must agree to rounding
    model = SLDS(2, 2, 3, transitions=StationaryTransitions())
    p = prior_params(model, 2)
    y = jnp.asarray(np.random.default_rng(0).normal(size=(2, 7, 3)))
    y_pad = jnp.concatenate([y, jnp.full((2, 5, 3), 50.0)], axis=1)
    mask = jnp.broadcast_to(jnp.arange(12) < 7, (2, 12))
    guide = SLDSGuide(model, fixed_params=True)
    key = jax.random.PRNGKey(0)
    # jitted: eager dispatch of the Newton / forward-backward scans costs more than compiling them
    init, update, seq_elbo = jax.jit(guide.init_from_params), jax.jit(guide.update), jax.jit(guide.sequence_elbo)
    s1 = init(key, p, y)
    s2 = init(key, p, y_pad, mask)
    for _ in range(3):
        s1, s2 = update(s1, y), update(s2, y_pad, mask)
    np.testing.assert_allclose(seq_elbo(s1, y), seq_elbo(s2, y_pad, mask), rtol=1e-10)
    np.testing.assert_allclose(s1.x_mean, s2.x_mean[:, :7], atol=1e-10)


def test_recurrent_only_ignores_previous_state_and_stationary_ignores_x():
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(6, 3)))
    model = SLDS(4, 3, emissions=None, transitions=RecurrentOnlyTransitions())
    p = prior_params(model, 3)
    lp = model.transitions.log_probs(p._replace(trans_logits=jnp.asarray(rng.normal(size=(4, 4)))), x)
    np.testing.assert_allclose(lp, jnp.broadcast_to(lp[:, :1], lp.shape), atol=0)  # every row i the same
    np.testing.assert_allclose(jnp.exp(lp).sum(-1), 1.0, rtol=1e-12)
    assert float(jnp.max(jnp.abs(lp[0] - lp[1]))) > 1e-3  # but it does depend on x
    stat = SLDS(4, 3, emissions=None, transitions=StationaryTransitions())
    ps = prior_params(stat, 4)
    a = stat.transitions.log_probs(ps._replace(R=jnp.ones((4, 3))), x)
    b = stat.transitions.log_probs(ps._replace(R=jnp.ones((4, 3))), 10 * x + 3)
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize(
    ("emissions", "n"), [(GeneralEmissions(), 4), (OrthogonalEmissions(), 4), (IdentityEmissions(), 2)]
)
def test_prior_and_posterior_predictive_sample_trajectories(emissions, n):
    # every emissions part runs inside the model (identity emissions' C was once [N, N, D] there)
    model = SLDS(3, 2, n, transitions=RecurrentTransitions(), emissions=emissions)
    s = Predictive(model, num_samples=5)(jax.random.PRNGKey(0), num_sequences=2, num_steps=8)
    assert s["slds/y"].shape == (5, 8, 2, n) and s["slds/x"].shape == (5, 8, 2, 2)
    assert s["slds/z"].shape == (5, 8, 2)
    assert bool(jnp.all(jnp.isfinite(s["slds/y"])))


def test_orthogonal_emissions_have_orthonormal_columns_under_the_prior_and_score_as_their_sites():
    model = SLDS(2, 2, 4, emissions=OrthogonalEmissions())
    for seed in range(3):
        p = prior_params(model, seed)
        np.testing.assert_allclose(p.C.T @ p.C, np.eye(2), atol=1e-12)
        # at point parameters the frame site is C itself (its own polar factor): the same parameters
        sites = model.site_values(p)
        again = handlers.substitute(handlers.seed(_params_fn(model), 1), data=sites)()
        np.testing.assert_allclose(again.C, p.C, atol=1e-12)
    with pytest.raises(ValueError, match="orthogonal emissions need obs_dim >= latent_dim"):
        SLDS(2, 3, 2, emissions=OrthogonalEmissions())


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="num_states"):
        SLDS(0, 2)
    with pytest.raises(ValueError, match="latent_dim"):
        SLDS(2, 0)
    with pytest.raises(ValueError, match=r"SLDS\.transitions must be one of the transitions parts"):
        SLDS(2, 2, transitions="recurrent")
    with pytest.raises(ValueError, match=r"SLDS\.emissions must be one of the emissions parts"):
        SLDS(2, 2, emissions="identity")
    with pytest.raises(ValueError, match="identity emissions need obs_dim == latent_dim"):
        SLDS(2, 2, 3, emissions=IdentityEmissions())
    with pytest.raises(ValueError, match=r"RecurrentTransitions\.weight_scale must be positive"):
        RecurrentTransitions(weight_scale=0.0)
    with pytest.raises(ValueError, match=r"GeneralEmissions\.noise_var must be positive"):
        GeneralEmissions(noise_var=-1.0)
    guide = SLDSGuide(SLDS(2, 2, 3))
    y = np.zeros((2, 5, 3))
    y[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite value in sequence 1 at step 2"):
        guide.check_input(y)
    mask = np.ones((2, 5), bool)
    mask[0, 1:] = False
    with pytest.raises(ValueError, match="sequence 0 has 1 valid steps"):
        guide.check_input(np.zeros((2, 5, 3)), mask)
    with pytest.raises(ValueError, match="features per step"):
        guide.check_input(np.zeros((2, 5, 4)))
    # inputs: only for the recurrent parts, of the data's shape, finite where the data are valid
    with pytest.raises(TypeError, match="input_dim"):
        StationaryTransitions(input_dim=1)
    with pytest.raises(ValueError, match="input_dim must be a whole number"):
        RecurrentTransitions(input_dim=-1)
    with pytest.raises(ValueError, match="inputs were given but the transitions take none"):
        guide.check_input(np.zeros((2, 5, 3)), inputs=np.zeros((2, 5, 1)))
    driven = SLDSGuide(SLDS(2, 2, 3, transitions=RecurrentTransitions(input_dim=2)))
    with pytest.raises(ValueError, match="take 2 inputs per step"):
        driven.check_input(np.zeros((2, 5, 3)))
    with pytest.raises(ValueError, match=r"inputs must be \[sequences, steps, inputs\] = \(2, 5, 2\), got \(2, 4, 2\)"):
        driven.check_input(np.zeros((2, 5, 3)), inputs=np.zeros((2, 4, 2)))
    u = np.zeros((2, 5, 2))
    u[1, 3, 1] = np.inf
    with pytest.raises(ValueError, match="inputs have a non-finite value in sequence 1 at step 3"):
        driven.check_input(np.zeros((2, 5, 3)), inputs=u)
    mask = np.ones((2, 5), bool)
    mask[1, 3:] = False
    driven.check_input(np.zeros((2, 5, 3)), mask, inputs=u)  # padding may hold anything
    p = prior_params(driven.model, 0)
    with pytest.raises(ValueError, match="input-driven transitions need inputs"):
        driven.model.transitions.log_probs(p, jnp.zeros((5, 2)))
    with pytest.raises(ValueError, match="inputs were given but the parameters have no input weights"):
        RecurrentTransitions().log_probs(prior_params(SLDS(2, 2, 3), 0), jnp.zeros((5, 2)), jnp.zeros((5, 2)))


def test_the_deprecated_spellings_build_the_parts_and_warn():
    """``Transitions(kind, ...)`` and ``GaussianEmissions(kind=...)`` keep working for one release:
    they return the part of that kind with the same options, with a DeprecationWarning."""
    cases = [
        (lambda: Transitions("stationary", stickiness=2.0), StationaryTransitions(stickiness=2.0)),
        (lambda: Transitions("recurrent", input_dim=2), RecurrentTransitions(input_dim=2)),
        (lambda: Transitions(), RecurrentTransitions()),
        # the old class took every field for every kind and ignored the ones the kind does not use
        (lambda: Transitions("recurrent_only", stickiness=5.0), RecurrentOnlyTransitions()),
        (lambda: GaussianEmissions(kind="identity", noise_var=0.02), IdentityEmissions(noise_var=0.02)),
        (lambda: GaussianEmissions(), GeneralEmissions()),
        (lambda: GaussianEmissions(kind="orthogonal"), OrthogonalEmissions()),
    ]
    for build, want in cases:
        with pytest.warns(DeprecationWarning, match="deprecated"):
            got = build()
        assert got == want and type(got) is type(want)
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="transitions kind"):
        Transitions("sticky")
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="inputs drive the recurrent transitions"):
        Transitions("stationary", input_dim=1)
    with pytest.warns(DeprecationWarning), pytest.raises(ValueError, match="emissions kind"):
        GaussianEmissions(kind="diagonal")
