"""Prediction from a context: the observed-state posterior against brute-force enumeration, the latent
posterior against the Kalman filter (one state), sampled futures against closed-form predictive
moments, padding, transition-kind properties, determinism and bad input.

Monte Carlo checks use 4 standard errors per moment: the mean's from the exact covariance, a
covariance entry's from the empirical fourth moments (the CLT standard error of a sample covariance);
the keys are fixed, so the outcome is deterministic."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from navsds.inference.forecast import ContextPosterior, context_posterior, predict, sample_futures
from navsds.inference.guides.laplace_em import SLDSGuide
from navsds.inference.lds import LinearGaussianChain, kalman_smoother
from navsds.models.slds import SLDS
from navsds.models.slds_params import SLDSParams
from navsds.models.slds_transitions import RecurrentOnlyTransitions, RecurrentTransitions, StationaryTransitions

N_SE = 4.0
#: The transitions parts by the form of their logits (this file's definitions branch on it).
PARTS = {
    "stationary": StationaryTransitions,
    "recurrent": RecurrentTransitions,
    "recurrent_only": RecurrentOnlyTransitions,
}


def _spd(rng, d, scale):
    m = rng.normal(size=(d, d))
    return scale * (m @ m.T / d + 0.5 * np.eye(d))


def make_params(rng, k, d, n=None, kind="recurrent", noise=0.3):
    """Random point parameters (numpy values in an SLDSParams) with overlapping states."""
    n = d if n is None else n
    if kind == "stationary":
        trans = np.log(rng.dirichlet(np.full(k, 2.0), size=k))
    elif kind == "recurrent":
        trans = rng.normal(size=(k, k))
    else:
        trans = np.zeros((k, k))
    rec = kind != "stationary"
    return SLDSParams(
        log_init=np.log(rng.dirichlet(np.full(k, 2.0))),
        trans_logits=trans,
        R=0.5 * rng.normal(size=(k, d)) if rec else np.zeros((k, d)),
        r=rng.normal(size=k) if rec else np.zeros(k),
        init_mean=0.5 * rng.normal(size=(k, d)),
        init_cov=np.stack([_spd(rng, d, 1.0) for _ in range(k)]),
        A=np.stack([0.9 * np.linalg.qr(rng.normal(size=(d, d)))[0] for _ in range(k)]),
        b=0.3 * rng.normal(size=(k, d)),
        Q=np.stack([_spd(rng, d, noise) for _ in range(k)]),
        C=rng.normal(size=(n, d)),
        d=rng.normal(size=n),
        obs_var=rng.uniform(0.05, 0.2, size=n),
    )


def as_jax(p):
    return jax.tree_util.tree_map(jnp.asarray, p)


def observed_params(rng, k, d, kind):
    p = make_params(rng, k, d, kind=kind)
    return p._replace(C=np.eye(d), d=np.zeros(d), obs_var=np.ones(d))


def np_logits(p, kind, z_prev, x_prev, u_now=None):
    """Transition logits of z_t | z_{t-1} = z_prev, x_{t-1} = x_prev (and the input u_t), written out
    independently."""
    logits = np.zeros(len(p.r))
    if kind != "recurrent_only":
        logits = logits + p.trans_logits[z_prev]
    if kind != "stationary":
        logits = logits + p.R @ x_prev + p.r
    if u_now is not None:
        logits = logits + p.W @ u_now
    return logits - logsumexp(logits)


def brute_force_last(p, kind, x, u=None):
    """p(z_{T-1} | x_{0..T-1}) of the observed-state model by enumerating every z path (inputs u [T, M])."""
    k, t_len = len(p.log_init), len(x)
    init = np.array([multivariate_normal(p.init_mean[j], p.init_cov[j]).logpdf(x[0]) for j in range(k)])
    dyn = np.array(
        [
            [multivariate_normal(p.A[j] @ x[t - 1] + p.b[j], p.Q[j]).logpdf(x[t]) for j in range(k)]
            for t in range(1, t_len)
        ]
    ).reshape(t_len - 1, k)
    scores = np.full(k, -np.inf)
    for path in itertools.product(range(k), repeat=t_len):
        s = p.log_init[path[0]] + init[path[0]]
        for t in range(1, t_len):
            s += np_logits(p, kind, path[t - 1], x[t - 1], None if u is None else u[t])[path[t]] + dyn[t - 1, path[t]]
        scores[path[-1]] = np.logaddexp(scores[path[-1]], s)
    return np.exp(scores - logsumexp(scores))


def _mixed(z_probs):
    """How many agents have a posterior that is neither (nearly) one-hot nor uniform."""
    z = np.asarray(z_probs)
    return int(np.sum((z.max(1) < 0.95) & (z.max(1) > 1.0 / z.shape[1] + 0.05)))


def assert_moments(samples, mean, cov, what):
    """Empirical mean / covariance of samples [S, N] within N_SE standard errors of the exact ones."""
    s = samples.shape[0]
    emp_mean = samples.mean(0)
    se_mean = np.sqrt(np.diag(cov) / s)
    assert np.all(np.abs(emp_mean - mean) < N_SE * se_mean), (what, emp_mean, mean, se_mean)
    c = samples - emp_mean
    prods = c[:, :, None] * c[:, None, :]
    emp_cov = prods.sum(0) / (s - 1)
    se_cov = prods.std(0) / np.sqrt(s)
    assert np.all(np.abs(emp_cov - cov) < N_SE * se_cov), (what, emp_cov, cov, se_cov)


def mixture_moments(weights, means, covs):
    mean = np.einsum("j,ji->i", weights, means)
    second = np.einsum("j,jab->ab", weights, covs + means[:, :, None] * means[:, None, :])
    return mean, second - np.outer(mean, mean)


# --- the posterior --------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["stationary", "recurrent", "recurrent_only"])
def test_observed_state_posterior_is_exact(kind):
    rng = np.random.default_rng(1)
    k, d, c = 3, 2, 4
    p = observed_params(rng, k, d, kind)
    guide = SLDSGuide(SLDS(k, d, emissions=None, transitions=PARTS[kind]()))
    x = rng.normal(size=(4, c, d))
    # agent 0 full, 1 trailing padding, 2 leading padding, 3 a single valid step (leading and trailing)
    mask = np.array([[1, 1, 1, 1], [1, 1, 1, 0], [0, 1, 1, 1], [0, 0, 1, 0]], bool)
    context = np.where(mask[..., None], x, np.nan)
    post = context_posterior(guide, as_jax(p), jnp.asarray(context), jnp.asarray(mask))
    assert post.z_probs.shape == (4, k) and post.x_mean.shape == (4, d) and post.x_cov.shape == (4, d, d)
    for a in range(4):
        run = x[a][mask[a]]
        exact = brute_force_last(p, kind, run)
        np.testing.assert_allclose(post.z_probs[a], exact, atol=1e-10, rtol=0)
        np.testing.assert_array_equal(post.x_mean[a], run[-1])
    np.testing.assert_array_equal(post.x_cov, 0.0)
    # informative enough that the comparison means something: mixed posteriors for most agents
    assert _mixed(post.z_probs) >= 2
    # C = 1: no transition; the model scores x_1 by the per-state initial distribution
    post1 = context_posterior(guide, as_jax(p), jnp.asarray(x[:, :1]))
    for a in range(4):
        w = p.log_init + np.array(
            [multivariate_normal(p.init_mean[j], p.init_cov[j]).logpdf(x[a, 0]) for j in range(k)]
        )
        np.testing.assert_allclose(post1.z_probs[a], np.exp(w - logsumexp(w)), atol=1e-10, rtol=0)


@pytest.mark.parametrize("kind", ["recurrent", "recurrent_only"])
def test_input_driven_posterior_is_exact_with_each_agents_inputs_shifted_with_its_context(kind):
    rng = np.random.default_rng(2)
    k, d, c = 3, 2, 4
    p = observed_params(rng, k, d, kind)._replace(W=2.0 * rng.normal(size=(k, 1)))
    guide = SLDSGuide(SLDS(k, d, emissions=None, transitions=PARTS[kind](input_dim=1)))
    x = rng.normal(size=(3, c, d))
    u = rng.choice([-1.5, 1.5], size=(3, c, 1))
    mask = np.array([[1, 1, 1, 1], [1, 1, 1, 0], [0, 1, 1, 1]], bool)
    context = np.where(mask[..., None], x, np.nan)
    inputs = np.where(mask[..., None], u, np.nan)  # padded steps' inputs are never read
    post = context_posterior(guide, as_jax(p), jnp.asarray(context), jnp.asarray(mask), inputs=jnp.asarray(inputs))
    effect = 0.0
    for a in range(3):
        exact = brute_force_last(p, kind, x[a][mask[a]], u[a][mask[a]])
        np.testing.assert_allclose(post.z_probs[a], exact, atol=1e-10, rtol=0)
        effect = max(effect, np.abs(exact - brute_force_last(p, kind, x[a][mask[a]], -u[a][mask[a]])).max())
    assert effect > 0.05  # the inputs matter here: flipping them moves some agent's posterior
    with pytest.raises(ValueError, match="take 1 inputs per step"):
        context_posterior(guide, as_jax(p), jnp.asarray(context), jnp.asarray(mask))


def test_input_driven_futures_switch_with_the_future_inputs_step_by_step():
    """Two 1-D states stepping +1 and -1 (noise sd 0.01), switched by W = (+5, -5) on u = +-2 with no
    other term: every sampled future step moves the way its own window step's input says, for agents
    whose context ends at the window's end and for one whose context ends two steps early (its futures
    are propagated through the gap with the gap steps' inputs)."""
    k, c, h = 2, 3, 6
    p = SLDSParams(
        log_init=jnp.log(jnp.array([0.5, 0.5])),
        trans_logits=jnp.zeros((k, k)),
        R=jnp.zeros((k, 1)),
        r=jnp.zeros(k),
        init_mean=jnp.zeros((k, 1)),
        init_cov=jnp.ones((k, 1, 1)),
        A=jnp.ones((k, 1, 1)),
        b=jnp.array([[1.0], [-1.0]]),
        Q=jnp.full((k, 1, 1), 1e-4),
        C=jnp.eye(1),
        d=jnp.zeros(1),
        obs_var=jnp.ones(1),
        W=jnp.array([[5.0], [-5.0]]),
    )
    guide = SLDSGuide(SLDS(k, 1, emissions=None, transitions=RecurrentTransitions(input_dim=1)))
    rng = np.random.default_rng(3)
    u = rng.choice([-2.0, 2.0], size=(3, c + h, 1))
    u[:, c:c + 2, 0] = [[2.0, -2.0], [-2.0, 2.0], [2.0, -2.0]]  # both signs early in every future
    context = np.cumsum(np.where(u[:, :c] > 0, 1.0, -1.0), axis=1)
    mask = np.array([[1, 1, 1], [1, 1, 1], [1, 0, 0]], bool)  # agent 2: a gap of 2 steps
    futures = np.asarray(
        predict(jax.random.PRNGKey(0), guide, p, context, h, num_samples=50, mask=mask, inputs=jnp.asarray(u))
    )[..., 0]  # [A, S, H]
    last = np.where(mask[:, -1], context[:, -1, 0], np.nan)
    steps = np.diff(np.concatenate([np.broadcast_to(last[:, None, None], (3, 50, 1)), futures], axis=2), axis=2)
    want = np.where(u[:, c:, 0] > 0, 1.0, -1.0)  # [A, H]
    np.testing.assert_allclose(steps[:2], np.broadcast_to(want[:2, None], (2, 50, h)), atol=0.1)
    np.testing.assert_allclose(steps[2, :, 1:], np.broadcast_to(want[2, None, 1:], (50, h - 1)), atol=0.1)
    # agent 2's first returned step sits 3 window steps after its last observed one: the gap's inputs
    moved = futures[2, :, 0] - context[2, 0, 0]
    np.testing.assert_allclose(moved, np.where(u[2, 1:c + 1, 0] > 0, 1.0, -1.0).sum(), atol=0.2)
    wrong_window = r"predict: inputs must be \[sequences, steps, inputs\] = \(3, 9, 1\), got \(3, 8, 1\)"
    with pytest.raises(ValueError, match=wrong_window):
        predict(jax.random.PRNGKey(0), guide, p, context, h, mask=mask, inputs=jnp.asarray(u[:, :-1]))
    with pytest.raises(ValueError, match="inputs were given but the transitions take none"):
        plain = SLDSGuide(SLDS(k, 1, emissions=None, transitions=RecurrentTransitions()))
        predict(jax.random.PRNGKey(0), plain, p._replace(W=None), context, h, inputs=jnp.asarray(u))


def test_latent_posterior_padding_matches_unpadded():
    rng = np.random.default_rng(2)
    k, d, n = 2, 2, 3
    p = as_jax(make_params(rng, k, d, n, kind="stationary"))
    guide = SLDSGuide(SLDS(k, d, n, transitions=StationaryTransitions()))
    y = rng.normal(size=(3, 6, n))
    mask = np.ones((3, 6), bool)
    mask[1, 4:] = False  # trailing padding
    mask[2, :2] = False  # leading padding
    padded = context_posterior(guide, p, jnp.asarray(np.where(mask[..., None], y, np.nan)), jnp.asarray(mask))
    unpadded = context_posterior(guide, p, jnp.asarray(np.stack([y[1, :4], y[2, 2:]])))
    for field in ContextPosterior._fields:
        np.testing.assert_allclose(getattr(padded, field)[1:], getattr(unpadded, field), atol=1e-9, rtol=0)
    assert _mixed(padded.z_probs) >= 2


def test_single_state_latent_is_the_kalman_filter_and_its_prediction():
    rng = np.random.default_rng(3)
    d, n, c, horizon, s = 2, 3, 6, 3, 40_000
    p = as_jax(make_params(rng, 1, d, n, kind="stationary"))
    # fixed_params=False: prediction must still run E-steps only (an M-step would move off the filter)
    guide = SLDSGuide(SLDS(1, d, n, transitions=StationaryTransitions()))
    y = rng.normal(size=(3, c, n))
    mask = np.ones((3, c), bool)
    mask[1, 4:] = False  # trailing padding: its futures start 2 steps after its last valid step
    mask[2, :1] = False  # leading padding: a track that starts late
    context = jnp.asarray(np.where(mask[..., None], y, np.nan))
    post = context_posterior(guide, p, context, jnp.asarray(mask))
    chain = LinearGaussianChain(p.init_mean[0], p.init_cov[0], p.A[0], p.b[0], p.Q[0], p.C, p.d, jnp.diag(p.obs_var))
    np.testing.assert_allclose(post.z_probs, 1.0, atol=1e-12)
    smoother = jax.jit(kalman_smoother)
    starts = []
    for a in range(3):
        # the filter on the agent's valid steps alone, moved to the front (one shape: one compile;
        # the steps after them are missing, which the smoother predicts through without an update)
        run = y[a][mask[a]]
        length = len(run)
        padded = np.zeros((c, n))
        padded[:length] = run
        ks = smoother(chain, jnp.asarray(padded), jnp.arange(c) < length)
        np.testing.assert_allclose(post.x_mean[a], ks.filtered_mean[length - 1], atol=1e-9)
        np.testing.assert_allclose(post.x_cov[a], ks.filtered_cov[length - 1], atol=1e-10)
        np.testing.assert_allclose(ks.mean[length - 1], ks.filtered_mean[length - 1], atol=1e-10)
        gap = c - 1 - np.flatnonzero(mask[a])[-1]
        starts.append((np.asarray(ks.filtered_mean[length - 1]), np.asarray(ks.filtered_cov[length - 1]), gap))
    A_, b_, Q_, C_, d_, s_ = (np.asarray(v) for v in (p.A[0], p.b[0], p.Q[0], p.C, p.d, p.obs_var))
    # predict: futures at window steps C..C+H-1 for every agent (agent 1 propagated through its 2 missing steps)
    futures = np.asarray(predict(jax.random.PRNGKey(0), guide, p, context, horizon, s, mask=jnp.asarray(mask)))
    assert futures.shape == (3, s, horizon, n)
    # sample_futures from the posterior itself, without observation noise: C x only
    clean = np.asarray(sample_futures(jax.random.PRNGKey(1), guide.model, p, post, horizon, s, observation_noise=False))
    for a, (m, cov, gap) in enumerate(starts):
        mp, cp = m, cov
        for h in range(horizon + gap):
            mp, cp = A_ @ mp + b_, A_ @ cp @ A_.T + Q_
            if h < horizon:
                assert_moments(clean[a, :, h], C_ @ mp + d_, C_ @ cp @ C_.T, f"clean agent {a} h {h}")
            if h >= gap:
                cov_y = C_ @ cp @ C_.T + np.diag(s_)
                assert_moments(futures[a, :, h - gap], C_ @ mp + d_, cov_y, f"agent {a} h {h - gap}")


# --- futures --------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", ["observed_recurrent", "latent_stationary"])
def test_one_step_predictive_matches_the_exact_mixture(case):
    rng = np.random.default_rng(4)
    k, d, s = 3, 2, 40_000
    if case == "observed_recurrent":
        kind, n = "recurrent", d
        p = observed_params(rng, k, d, kind)
        model = SLDS(k, d, emissions=None, transitions=PARTS[kind]())
        x_cov = np.zeros((2, d, d))
    else:
        kind, n = "stationary", 3
        p = make_params(rng, k, d, n, kind=kind)
        model = SLDS(k, d, n, transitions=PARTS[kind]())
        x_cov = np.stack([_spd(rng, d, 0.2) for _ in range(2)])
    z_probs = rng.dirichlet(np.ones(k), size=2)
    x_mean = rng.normal(size=(2, d))
    post = ContextPosterior(jnp.asarray(z_probs), jnp.asarray(x_mean), jnp.asarray(x_cov))
    futures = np.asarray(sample_futures(jax.random.PRNGKey(5), model, as_jax(p), post, 1, s))
    assert futures.shape == (2, s, 1, n)
    for a in range(2):
        trans = np.exp(np.stack([np_logits(p, kind, i, x_mean[a]) for i in range(k)]))  # [K, K]
        weights = z_probs[a] @ trans
        means = np.einsum("kij,j->ki", p.A, x_mean[a]) + p.b
        covs = np.einsum("kij,jl,kml->kim", p.A, x_cov[a], p.A) + p.Q
        if case != "observed_recurrent":
            means = means @ p.C.T + p.d
            covs = np.einsum("ni,kij,mj->knm", p.C, covs, p.C) + np.diag(p.obs_var)
        mean, cov = mixture_moments(weights, means, covs)
        assert_moments(futures[a, :, 0], mean, cov, f"{case} agent {a}")


def test_transition_kinds_what_the_next_state_depends_on():
    rng = np.random.default_rng(6)
    k, d, horizon, s = 3, 2, 5, 50
    key = jax.random.PRNGKey(7)
    one_hot = lambda j: jnp.asarray(np.eye(k)[[j, j]])  # noqa: E731
    x_a, x_b = jnp.asarray(rng.normal(size=(2, d))), jnp.asarray(rng.normal(size=(2, d)))
    zero_cov = jnp.zeros((2, d, d))

    def run(kind, z_probs, x_mean, **replace):
        p = as_jax(observed_params(np.random.default_rng(8), k, d, kind)._replace(**replace))
        model = SLDS(k, d, emissions=None, transitions=PARTS[kind]())
        return np.asarray(sample_futures(key, model, p, ContextPosterior(z_probs, x_mean, zero_cov), horizon, s))

    # recurrent_only: z_{C+1} depends on x_C alone, so z_C changes nothing, sample for sample
    np.testing.assert_array_equal(run("recurrent_only", one_hot(0), x_a), run("recurrent_only", one_hot(2), x_a))
    # ... while the stationary z_{C+1} does depend on z_C (the same draws, different futures)
    assert not np.allclose(run("stationary", one_hot(0), x_a), run("stationary", one_hot(2), x_a))
    # stationary: the z path ignores x; with A = 0 nothing else reads x_C either
    zero_a = np.zeros((k, d, d))
    z_mix = jnp.asarray(rng.dirichlet(np.ones(k), size=2))
    np.testing.assert_array_equal(run("stationary", z_mix, x_a, A=zero_a), run("stationary", z_mix, x_b, A=zero_a))
    # ... while recurrent-only transitions read x_C even then
    assert not np.allclose(run("recurrent_only", z_mix, x_a, A=zero_a), run("recurrent_only", z_mix, x_b, A=zero_a))


def test_predict_is_deterministic_per_key_and_shaped():
    rng = np.random.default_rng(9)
    k, d = 3, 2
    p = as_jax(observed_params(rng, k, d, "recurrent"))
    guide = SLDSGuide(SLDS(k, d, emissions=None))
    context = jnp.asarray(rng.normal(size=(3, 5, d)))
    first = predict(jax.random.PRNGKey(0), guide, p, context, 4, num_samples=7)
    assert first.shape == (3, 7, 4, d) and bool(jnp.all(jnp.isfinite(first)))
    np.testing.assert_array_equal(first, predict(jax.random.PRNGKey(0), guide, p, context, 4, num_samples=7))
    assert not np.allclose(first, predict(jax.random.PRNGKey(1), guide, p, context, 4, num_samples=7))


def test_bad_inputs_raise_naming_the_argument():
    rng = np.random.default_rng(10)
    k, d = 2, 2
    p = as_jax(observed_params(rng, k, d, "recurrent"))
    model = SLDS(k, d, emissions=None)
    guide = SLDSGuide(model)
    context = rng.normal(size=(3, 4, d))
    key = jax.random.PRNGKey(0)
    nan = context.copy()
    nan[1, 2, 0] = np.nan
    with pytest.raises(ValueError, match="agent 1 at step 2"):
        context_posterior(guide, p, nan)
    masked = np.ones((3, 4), bool)
    masked[1, 2:] = False  # the NaN is at a masked step: fine
    assert context_posterior(guide, p, nan, masked).z_probs.shape == (3, k)
    with pytest.raises(ValueError, match="C must be >= 1"):
        context_posterior(guide, p, context[:, :0])
    with pytest.raises(ValueError, match="obs_dim"):
        context_posterior(guide, p, context[..., :1])
    with pytest.raises(ValueError, match="context must be"):
        context_posterior(guide, p, context[0])
    no_valid = np.ones((3, 4), bool)
    no_valid[2] = False
    with pytest.raises(ValueError, match="agent 2 has no valid"):
        context_posterior(guide, p, context, no_valid)
    gap = np.ones((3, 4), bool)
    gap[0, 1] = False
    with pytest.raises(ValueError, match="agent 0 has a gap at step 1"):
        context_posterior(guide, p, context, gap)
    with pytest.raises(ValueError, match="mask must be"):
        context_posterior(guide, p, context, np.ones((3, 3), bool))
    with pytest.raises(ValueError, match="num_sweeps"):
        context_posterior(guide, p, context, num_sweeps=0)
    with pytest.raises(ValueError, match=r"params\.A"):
        context_posterior(guide, p._replace(A=p.A[:1]), context)
    with pytest.raises(ValueError, match="horizon"):
        predict(key, guide, p, context, 0)
    with pytest.raises(ValueError, match="num_samples"):
        predict(key, guide, p, context, 3, num_samples=0)
    post = ContextPosterior(jnp.full((3, k), 0.5), jnp.zeros((3, d)), jnp.zeros((3, d, d)))
    with pytest.raises(ValueError, match="horizon"):
        sample_futures(key, model, p, post, 1.5)
    with pytest.raises(ValueError, match=r"posterior\.x_mean"):
        sample_futures(key, model, p, post._replace(x_mean=jnp.zeros((2, d))), 3)
    with pytest.raises(ValueError, match=r"posterior\.z_probs"):
        sample_futures(key, model, p, post._replace(z_probs=jnp.full((3, k), jnp.nan)), 3)
    with pytest.raises(ValueError, match="gap"):
        sample_futures(key, model, p, post, 3, gap=np.array([0, -1, 0]))
