"""Laplace-EM guide: exact in the linear-Gaussian case (Kalman smoother), parameter recovery and a
rising ELBO on a known rSLDS (the shared K = 4 benchmark data, subset), and the K = 10 rSLDS's
dynamics and recurrence recovered from its true states (the observed-state variant: exact EM)."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro import handlers
from numpyro.infer.util import log_density

from navsds.inference.cavi import CAVI
from navsds.inference.guides.laplace_em import SLDSGuide
from navsds.inference.lds import (
    LinearGaussianChain,
    block_cholesky,
    block_covariances,
    block_sample,
    kalman_smoother,
)
from navsds.models.slds import SLDS, sample_step
from navsds.models.slds_emissions import IdentityEmissions, OrthogonalEmissions, noise_from_residual_lag
from navsds.models.slds_linear_dynamics import dynamics_log_lik, expected_dynamics_log_lik
from navsds.models.slds_params import SLDSParams
from navsds.models.slds_transitions import RecurrentTransitions, StationaryTransitions

BENCH = Path("/work/shared/bench/rslds_small_recurrent.npz")
BENCH_K10 = Path("/work/shared/bench/rslds_full_recurrent.npz")


def _single_state_case():
    """A one-state SLDS (a linear-Gaussian chain) with point parameters, data y [2, 9, 3], and the
    guide's state after one Laplace step at those parameters (exact: q(x) is the posterior)."""
    rng = np.random.default_rng(0)
    d, n, t = 2, 3, 9
    a = 0.9 * np.linalg.qr(rng.normal(size=(d, d)))[0]
    p = SLDSParams(
        log_init=jnp.zeros(1),
        trans_logits=jnp.zeros((1, 1)),
        R=jnp.zeros((1, d)),
        r=jnp.zeros(1),
        init_mean=jnp.asarray(rng.normal(size=(1, d))),
        init_cov=jnp.eye(d)[None] * 0.7,
        A=jnp.asarray(a)[None],
        b=jnp.asarray(rng.normal(size=(1, d))) * 0.1,
        Q=jnp.eye(d)[None] * 0.05,
        C=jnp.asarray(rng.normal(size=(n, d))),
        d=jnp.asarray(rng.normal(size=n)),
        obs_var=jnp.array([0.1, 0.2, 0.3]),
    )
    y = jnp.asarray(rng.normal(size=(2, t, n)))
    guide = SLDSGuide(SLDS(1, d, n, transitions=StationaryTransitions()), fixed_params=True)
    # jitted: eager dispatch of the Newton / smoother scans costs more than compiling them
    state = jax.jit(lambda k: guide.update(guide.init_from_params(k, p, y), y))(jax.random.PRNGKey(0))
    return p, y, guide, state


def test_single_state_laplace_step_is_the_kalman_smoother():
    p, y, guide, state = _single_state_case()
    chain = LinearGaussianChain(p.init_mean[0], p.init_cov[0], p.A[0], p.b[0], p.Q[0], p.C, p.d, jnp.diag(p.obs_var))
    seq_elbo = jax.jit(guide.sequence_elbo)(state, y)
    smoother = jax.jit(kalman_smoother)
    for b in range(2):
        ks = smoother(chain, y[b])
        np.testing.assert_allclose(state.x_mean[b], ks.mean, atol=1e-9)
        np.testing.assert_allclose(state.x_cov[b], ks.cov, atol=1e-10)
        np.testing.assert_allclose(state.x_cross[b], ks.cross, atol=1e-10)
        # q(x) is the exact posterior, so the ELBO is the exact marginal likelihood
        np.testing.assert_allclose(seq_elbo[b], ks.log_likelihood, rtol=1e-10)


def test_bound_guide_scores_the_guides_elbo_in_numpyro():
    """bind(state) as a numpyro guide (Deltas at the parameters, the Gaussian chain q(x)) against the
    model's own log density: with one state q(x) is the exact posterior, so every single draw of
    log p(y, x, θ) - log q(x, θ) is log p(y, θ), the guide's ELBO, exactly (any error in the chain's
    sampling, log density or time-first layout would make the draws differ)."""
    _, y, guide, state = _single_state_case()
    elbo = jax.jit(guide.elbo)(state, y)
    bound = guide.bind(state)
    name = guide.model.name

    @jax.jit  # one compile for the three draws; eager, every operation of both programs compiles alone
    def log_p_minus_log_q(key):
        trace = handlers.trace(handlers.seed(bound, key)).get_trace(y)
        values = {site: v["value"] for site, v in trace.items() if v["type"] == "sample"}
        log_q = sum(jnp.sum(v["fn"].log_prob(v["value"])) for v in trace.values() if v["type"] == "sample")
        values[f"{name}/z"] = jnp.zeros((y.shape[1], y.shape[0]), int)  # the only state: log p(z) = 0
        log_p, _ = log_density(handlers.substitute(guide.model, data=values), (y,), {}, {})
        return log_p - log_q

    for seed in range(3):
        np.testing.assert_allclose(log_p_minus_log_q(jax.random.PRNGKey(seed)), elbo, rtol=1e-10)


def fit_k4(dtype) -> tuple[dict, object, np.ndarray]:
    """The K = 4 fit of the two tests below, in ``dtype`` (the float32 test imports it in a fresh
    interpreter): (data, the CAVI result, ELBO per step after each sweep)."""
    data = np.load(BENCH)
    y = jnp.asarray(data["y_train"][:25], dtype)
    model = SLDS(4, 4, 4, transitions=RecurrentTransitions())
    # four seeded segmentation restarts inside init: a single k-means start merges two true states
    # for some seeds (accuracy ~0.76), and the best ARHMM objective picks a start that does not
    guide = SLDSGuide(model, num_samples=4, init_arhmm_iters=10, init_restarts=4)
    # one compiled init and one compiled lax.scan of the 12 sweeps (the engine's path)
    fit = CAVI(model, guide).run(jax.random.PRNGKey(0), 12, y, progress_bar=False)
    return data, fit, -np.asarray(fit.losses) / y.size * 4


@pytest.fixture(scope="module")
def k4_fit():
    return fit_k4(jnp.float64)


@pytest.mark.slow
@pytest.mark.skipif(not BENCH.exists(), reason="shared benchmark data absent")
def test_recovers_a_known_rslds(k4_fit):
    data, fit, elbos = k4_fit
    state = fit.state
    # MC noise of the softmax normaliser: < 2e-3 nats per step with 4 draws at this size
    assert np.all(np.diff(elbos) > -2e-3), elbos
    assert elbos[-1] > elbos[0]
    z_true = data["z_train"][:25].ravel()
    z_est = np.asarray(jnp.argmax(state.marginals, -1)).ravel()
    conf = np.zeros((4, 4))
    np.add.at(conf, (z_true, z_est), 1)
    from scipy.optimize import linear_sum_assignment

    rows, cols = linear_sum_assignment(-conf)
    assert conf[rows, cols].sum() / conf.sum() > 0.85


@pytest.mark.slow
@pytest.mark.skipif(not BENCH.exists(), reason="shared benchmark data absent")
def test_a_float32_fit_is_finite_and_as_good_as_the_float64_one(k4_fit):
    """The same fit with x64 off (a fresh interpreter: this process runs in float64): the state stays
    float32, every sweep's ELBO is finite and rises up to the MC noise, and the last is within 0.01
    nats per step of the float64 fit's (measured 0.002; the draws differ with the dtype). Written
    after a float32 fit gave a NaN ELBO: the initial-state M-step's 1e-300 floor is 0 in float32, so
    an unvisited state had pi0 = 0 and the Dirichlet prior's 0 log 0 was NaN."""
    code = (
        "import json, jax.numpy as jnp\n"
        "from tests.inference.test_laplace_em import fit_k4\n"
        "_, fit, elbos = fit_k4(jnp.float32)\n"
        "print(json.dumps({'dtype': str(fit.state.x_mean.dtype), 'elbos': elbos.tolist()}))\n"
    )
    env = {**os.environ, "JAX_ENABLE_X64": "0"}
    repo = Path(__file__).parents[2]
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, env=env, cwd=repo)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    elbos32 = np.asarray(result["elbos"])
    assert result["dtype"] == "float32"
    assert np.all(np.isfinite(elbos32)), elbos32
    assert np.all(np.diff(elbos32) > -2e-3), elbos32
    assert abs(elbos32[-1] - k4_fit[2][-1]) < 0.01, (elbos32[-1], k4_fit[2][-1])


@pytest.mark.slow
@pytest.mark.usefixtures("fully_optimised")
def test_recovers_the_k10_rslds_dynamics_and_recurrence_from_its_states():
    # The shared K = 10 data set (300 sequences x 91 steps, D = 4) with its true continuous states:
    # the observed-state rSLDS, fitted by exact EM. Measured: state accuracy 0.991, largest error of
    # an entry of A_k 0.028 and of b_k 0.105, next-state argmax agreement 0.934. With 2 segmentation
    # restarts instead of 6 two true states share one fitted state (accuracy 0.88, A error 0.10): the
    # restarts are what finds the right optimum.
    from scipy.optimize import linear_sum_assignment

    data = np.load(BENCH_K10)
    x = jnp.asarray(data["x_train"])
    model = SLDS(10, 4, 4, transitions=RecurrentTransitions(), emissions=None)
    guide = SLDSGuide(model, lbfgs_steps=3, init_arhmm_iters=10, init_restarts=6)
    fit = CAVI(model, guide).run(jax.random.PRNGKey(0), 25, x, progress_bar=False)
    p = jax.tree_util.tree_map(np.asarray, fit.state.params)
    z_true = data["z_train"].ravel()
    conf = np.zeros((10, 10))
    np.add.at(conf, (z_true, np.asarray(jnp.argmax(fit.state.marginals, -1)).ravel()), 1)
    _, perm = linear_sum_assignment(-conf)  # true state k is fitted state perm[k]
    assert conf[np.arange(10), perm].sum() / conf.sum() > 0.97
    assert np.abs(p.A[perm] - data["As"]).max() < 0.05
    assert np.abs(p.b[perm] - data["bs"]).max() < 0.15
    # the recurrence boundaries: the most likely next state from every training (z, x) pair
    xs, z_prev = np.asarray(x)[:, :-1].reshape(-1, 4), data["z_train"][:, :-1].ravel()
    true_logits = data["log_Ps"][z_prev] + xs @ data["Rs"].T + data["r"]
    fit_logits = p.trans_logits[perm][:, perm][z_prev] + xs @ p.R[perm].T + p.r[perm]
    assert np.mean(true_logits.argmax(1) == fit_logits.argmax(1)) > 0.9


def _orthogonal_case(rng, b_count=30, t_count=60, n=5):
    """A two-state rotating SLDS (D = 2) seen through an orthonormal C [n, 2] plus an offset and
    noise of std 0.1: (y [B, T, n], C)."""
    def rot(a):
        return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])

    a = np.stack([0.98 * rot(0.15), 0.98 * rot(-0.3)])
    b = np.array([[0.1, 0.0], [0.0, -0.1]])
    c = np.linalg.qr(rng.normal(size=(n, 2)))[0]
    x = np.zeros((b_count, t_count, 2))
    for i in range(b_count):
        z = 0
        x[i, 0] = 2.0 * rng.normal(size=2)
        for t in range(1, t_count):
            z = z if rng.random() < 0.95 else 1 - z
            x[i, t] = a[z] @ x[i, t - 1] + b[z] + 0.1 * rng.normal(size=2)
    return x @ c.T + rng.normal(size=n) + 0.1 * rng.normal(size=(b_count, t_count, n)), c


def test_orthogonal_emissions_recover_the_subspace_and_the_noise():
    # measured: C^T C = I to 2e-16, largest error of C C^T 0.0034, noise variances 0.0097-0.0102
    y, c = _orthogonal_case(np.random.default_rng(0))
    model = SLDS(2, 2, 5, transitions=StationaryTransitions(),
                 emissions=OrthogonalEmissions(noise_var=0.01))
    fit = CAVI(model, SLDSGuide(model, init_restarts=2)).run(jax.random.PRNGKey(0), 15, jnp.asarray(y),
                                                              progress_bar=False)
    c_fit = np.asarray(fit.state.params.C)
    np.testing.assert_allclose(c_fit.T @ c_fit, np.eye(2), atol=1e-10)
    # identifiable up to a rotation of the latent space: the column space, not C itself
    assert np.abs(c_fit @ c_fit.T - c @ c.T).max() < 0.02
    np.testing.assert_allclose(np.asarray(fit.state.params.obs_var), 0.01, rtol=0.1)
    elbos = -np.asarray(fit.losses)
    assert np.all(np.diff(elbos) > -1e-8 * np.abs(elbos[1:])), np.diff(elbos)


def test_the_orthogonal_c_step_beats_every_random_orthonormal_c():
    # q(x) moments held fixed; the M-step's (C, d, noise) against 500 random orthonormal C, each with
    # its own optimal d and noise (closed forms written out here, not the guide's)
    rng = np.random.default_rng(1)
    n, d, b_count, t_count = 4, 2, 3, 20
    mean = rng.normal(size=(b_count, t_count, d))
    spread = rng.normal(size=(b_count, t_count, d, d)) * 0.3
    cov = np.einsum("btik,btjk->btij", spread, spread)
    exx = np.einsum("bti,btj->btij", mean, mean) + cov
    y = mean @ rng.normal(size=(d, n)) + rng.normal(size=(b_count, t_count, n))
    w = np.ones((b_count, t_count))
    em = OrthogonalEmissions(noise_var=0.5)
    start = SLDSParams(*[jnp.zeros(1)] * 9, C=jnp.eye(n, d), d=jnp.zeros(n), obs_var=jnp.ones(n))
    fit = em.m_step(em.statistics(mean, cov, y, w), start, 400)
    c_ours, d_ours, var_ours = fit.C, fit.d, fit.obs_var

    def objective(c, var):
        # the expected log joint in (C, d, noise) at the optimal d, with the Gamma and Normal priors
        off = np.einsum("btn->n", y - mean @ c.T) / (w.sum() + em.weight_precision)
        resid2 = (np.einsum("btn->n", (y - off) ** 2) - 2 * np.einsum("btn,bti,ni->n", y - off, mean, c)
                  + np.einsum("ni,btij,nj->n", c, exx, c))
        prec = 1.0 / var
        a0, b0 = em.noise_shape, em.noise_shape * em.noise_var
        lik = 0.5 * w.sum() * np.log(prec) - 0.5 * prec * resid2
        prior = 0.5 * np.log(prec) - 0.5 * prec * em.weight_precision * off**2 + (a0 - 1) * np.log(prec) - b0 * prec
        return float(np.sum(lik + prior)), off, resid2

    def best_noise(c):
        _, off, resid2 = objective(c, np.ones(n))
        a0, b0 = em.noise_shape, em.noise_shape * em.noise_var
        return (b0 + 0.5 * (resid2 + em.weight_precision * off**2)) / (a0 - 1 + 0.5 * (1 + w.sum()))

    ours = objective(np.asarray(c_ours), np.asarray(var_ours))[0]
    np.testing.assert_allclose(np.asarray(c_ours).T @ np.asarray(c_ours), np.eye(d), atol=1e-12)
    np.testing.assert_allclose(np.asarray(d_ours), objective(np.asarray(c_ours), np.ones(n))[1], atol=1e-10)
    others = []
    for _ in range(500):
        c = np.linalg.qr(rng.normal(size=(n, d)))[0]
        others.append(objective(c, best_noise(c))[0])
    assert ours >= max(others) - 1e-9, (ours, max(others))


def test_expected_dynamics_terms_equal_their_monte_carlo_average():
    """E_q[log N(x_t | A_k x_{t-1} + b_k, Q_k)] in closed form (log density at the mean minus the trace
    terms) against the average over 20,000 draws of a correlated Gaussian chain q(x), per state."""
    rng = np.random.default_rng(3)
    k, d, t = 3, 2, 6
    g = rng.normal(size=(k, d, d))
    p = SLDSParams(
        log_init=jnp.zeros(k),
        trans_logits=jnp.zeros((k, k)),
        R=jnp.zeros((k, d)),
        r=jnp.zeros(k),
        init_mean=jnp.asarray(rng.normal(size=(k, d))),
        init_cov=jnp.asarray(g @ np.swapaxes(g, 1, 2) + np.eye(d)),
        A=jnp.asarray(rng.normal(size=(k, d, d))),
        b=jnp.asarray(rng.normal(size=(k, d))),
        Q=jnp.asarray(0.5 * g @ np.swapaxes(g, 1, 2) + 0.3 * np.eye(d)),
        C=jnp.eye(d),
        d=jnp.zeros(d),
        obs_var=jnp.ones(d),
    )
    diag = np.broadcast_to(3.0 * np.eye(d), (t, d, d)).copy()
    lower = np.broadcast_to(np.array([[-1.0, 0.4], [0.2, -0.8]]), (t - 1, d, d)).copy()
    chol = block_cholesky(jnp.asarray(diag), jnp.asarray(lower))
    mean = jnp.asarray(rng.normal(size=(t, d)))
    cov, cross = block_covariances(chol)

    @jax.jit
    def both(key):
        draws = block_sample(key, chol, mean, 20_000)  # [S, T, D]
        terms = jax.vmap(lambda x: dynamics_log_lik(p, x))(draws)  # [S, T, K]
        return expected_dynamics_log_lik(p, mean, cov, cross), terms.mean(0), terms.std(0) / np.sqrt(20_000)

    exact, mc, se = both(jax.random.PRNGKey(0))
    assert np.all(np.abs(np.asarray(exact - mc)) < 4 * np.asarray(se) + 1e-9)


@pytest.mark.skipif(not BENCH.exists(), reason="shared benchmark data absent")
def test_the_dynamics_m_step_is_the_map_of_the_expected_log_joint(k4_fit):
    """The closed-form dynamics M-step (A, b, Q and the initial state's mean and covariance, from one
    reduction of the second moments) is a stationary point of E_q[log p(x, z | θ)] + log p(θ): the
    gradients vanish, in the prior's own parameterisation (precisions), at a fitted q(z), q(x)."""
    state = k4_fit[1].state
    model = SLDS(4, 4, 4, transitions=RecurrentTransitions())
    stats = model.dynamics.statistics(state.marginals, state.x_mean, state.x_cov, state.x_cross)
    new = model.dynamics.m_step(stats, state.params)

    def objective(A, b, prec, init_mean, init_prec):
        p = new._replace(A=A, b=b, Q=jnp.linalg.inv(prec), init_mean=init_mean, init_cov=jnp.linalg.inv(init_prec))
        moments = (state.x_mean, state.x_cov, state.x_cross)
        terms = jax.vmap(lambda m, c, x: expected_dynamics_log_lik(p, m, c, x))(*moments)
        return jnp.sum(state.marginals * terms) + model.log_prior(p)

    at = (new.A, new.b, jnp.linalg.inv(new.Q), new.init_mean, jnp.linalg.inv(new.init_cov))
    grads = jax.jit(jax.grad(objective, argnums=(0, 1, 2, 3, 4)))(*at)
    # 25 sequences x 91 steps: 0.01 off in A gives a gradient > 1 (below); rounding leaves ~1e-10
    for name, grad in zip(("A", "b", "precision", "initial mean", "initial precision"), grads, strict=True):
        assert float(jnp.max(jnp.abs(grad))) < 1e-6, name
    # the check has teeth: 0.01 off in A, the gradient is far from zero
    off = jax.jit(jax.grad(objective))(new.A + 0.01, *at[1:])
    assert float(jnp.max(jnp.abs(off))) > 1.0


def test_the_lag_one_residual_correlation_reads_the_observation_noise():
    # Noisy states x0 = x + e of a known linear system: the one-step residuals of the true dynamics
    # are correlated at lag one by -A S, whatever the dynamics noise; the estimate recovers S's
    # diagonal (in the observation frame C) to sampling error.
    rng = np.random.default_rng(3)
    b_count, t_count, d = 200, 80, 3
    angle = 0.1
    a = 0.97 * np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    bias = np.array([0.05, -0.02, 0.01])
    noise = np.array([0.05, 0.1, 0.02])
    x = np.zeros((b_count, t_count, d))
    x[:, 0] = rng.normal(0, 1, (b_count, d))
    for t in range(1, t_count):
        x[:, t] = x[:, t - 1] @ a.T + bias + rng.normal(0, 0.1, (b_count, d))
    x0 = x + rng.normal(0, np.sqrt(noise), x.shape)
    q, _ = np.linalg.qr(rng.normal(size=(d, d)))  # an orthonormal observation frame
    params = SLDSParams(
        log_init=jnp.zeros(1), trans_logits=jnp.zeros((1, 1)), R=jnp.zeros((1, d)), r=jnp.zeros(1),
        init_mean=jnp.zeros((1, d)), init_cov=jnp.eye(d)[None], A=jnp.asarray(a)[None], b=jnp.asarray(bias)[None],
        Q=0.01 * jnp.eye(d)[None], C=jnp.asarray(q), d=jnp.zeros(d), obs_var=jnp.ones(d),
    )
    got = noise_from_residual_lag(params, jnp.ones((b_count, t_count, 1)), jnp.asarray(x0),
                                   jnp.ones((b_count, t_count), bool), jnp.asarray(q))
    want = np.einsum("nd,d,nd->n", q, noise, q)
    np.testing.assert_allclose(got, want, rtol=0.12)


@pytest.mark.skipif(not BENCH_K10.exists(), reason="shared benchmark data absent")
@pytest.mark.usefixtures("fully_optimised")
def test_initialisation_finds_the_observation_noise_when_pca_keeps_every_direction():
    # N = D = 4: PCA leaves no residual. The true emission variance is 0.05 in every coordinate;
    # the PCA floor alone started at 0.004, which Laplace-EM took ~40 sweeps to climb out of
    # (ELBO -1.01 per step after 25 sweeps; with this start -0.76, ssm -0.86). The estimate is biased
    # low, because the ARHMM's A is fitted to the noisy states (an errors-in-variables shrinkage;
    # measured 0.0247-0.0360, 49-72 % of the truth): the start is within a factor 2.5, where EM takes
    # over, instead of 13x too small.
    data = np.load(BENCH_K10)
    model = SLDS(10, 4, 4, transitions=RecurrentTransitions())
    state = jax.jit(SLDSGuide(model).init)(jax.random.PRNGKey(0), jnp.asarray(data["y_train"]))
    true_var = data["emission_var"][0]
    assert np.all(state.params.obs_var > 0.4 * true_var) and np.all(state.params.obs_var < 1.5 * true_var)


def _input_driven_case(seed=0, num_sequences=40, num_steps=60):
    """A two-state rotating rSLDS (D = 2) whose switch follows a +-1 input: W = (+1, -1), a contrast of
    2 nats against a stickiness of 1 nat, no recurrence on x. Returns (true params, x [B, T, 2],
    u [B, T, 1], z [B, T]). (A contrast of 6 makes switches against the input so rare, ~20 in the
    2400 steps, that its estimate is off by 40 % from sampling alone.)"""
    def rot(a):
        return np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])

    p = SLDSParams(
        log_init=jnp.log(jnp.array([0.5, 0.5])),
        trans_logits=jnp.array([[1.0, 0.0], [0.0, 1.0]]),
        R=jnp.zeros((2, 2)),
        r=jnp.zeros(2),
        init_mean=jnp.zeros((2, 2)),
        init_cov=jnp.broadcast_to(jnp.eye(2), (2, 2, 2)),
        A=jnp.asarray(np.stack([0.97 * rot(0.25), 0.97 * rot(-0.4)])),
        b=jnp.array([[0.1, 0.0], [0.0, -0.1]]),
        Q=jnp.broadcast_to(0.01 * jnp.eye(2), (2, 2, 2)),
        C=jnp.eye(2),
        d=jnp.zeros(2),
        obs_var=jnp.ones(2),
        W=jnp.array([[1.0], [-1.0]]),
    )
    rng = np.random.default_rng(seed)
    flips = rng.random((num_sequences, num_steps)) < 0.1
    u = np.where(np.cumsum(flips, axis=1) % 2 == 0, 1.0, -1.0)[..., None]
    u = jnp.asarray(u * rng.choice([-1.0, 1.0], (num_sequences, 1, 1)))
    key0, key_steps = jax.random.split(jax.random.PRNGKey(seed))
    z0 = jax.random.bernoulli(key0, 0.5, (num_sequences,)).astype(int)
    x0 = 2.0 * jax.random.normal(jax.random.fold_in(key0, 1), (num_sequences, 2))

    def step(carry, inp):
        key, u_t = inp
        z, x = sample_step(key, p, RecurrentTransitions(), *carry, u_t)
        return (z, x), (z, x)

    steps = (jax.random.split(key_steps, num_steps - 1), jnp.swapaxes(u[:, 1:], 0, 1))
    _, (zs, xs) = jax.lax.scan(step, (z0, x0), steps)
    x = jnp.concatenate([x0[:, None], jnp.swapaxes(xs, 0, 1)], axis=1)
    z = jnp.concatenate([z0[:, None], jnp.swapaxes(zs, 0, 1)], axis=1)
    return p, x, u, np.asarray(z)


@pytest.mark.parametrize("observed", [True, False])
def test_recovers_the_input_weights_of_an_input_driven_rslds(observed):
    """Input-driven transitions fitted by exact EM (observed state) and by Laplace-EM (the state seen
    through identity emissions with noise std 0.1): the states, the dynamics and the input weights'
    contrast W_0 - W_1 (softmax logits are identified only up to a shift shared by the states)
    come back, and a fit told nothing of the inputs explains the data worse."""
    truth, x, u, z = _input_driven_case()
    emissions = None if observed else IdentityEmissions(noise_var=0.01)
    y = x if observed else x + 0.1 * jax.random.normal(jax.random.PRNGKey(5), x.shape)
    # the fit told nothing of the inputs sees them all zero: W u_t = 0, so it is the input-free rSLDS
    # (up to the constant normaliser of W's prior, 2 nats), and it reuses the first fit's compiled program
    model = SLDS(2, 2, transitions=RecurrentTransitions(input_dim=1), emissions=emissions)
    cavi = CAVI(model, SLDSGuide(model, init_restarts=2))
    fits = {m: cavi.run(jax.random.PRNGKey(1), 20, y, progress_bar=False, inputs=u * m) for m in (1, 0)}
    fit = fits[1]
    p = jax.tree_util.tree_map(np.asarray, fit.state.params)
    z_hat = np.asarray(jnp.argmax(fit.state.marginals, -1))
    perm = [0, 1] if np.mean(z_hat == z) > 0.5 else [1, 0]  # true state k is fitted state perm[k]
    assert np.mean(z_hat == np.asarray(perm)[z]) > 0.95
    assert np.abs(p.A[perm] - np.asarray(truth.A)).max() < 0.05
    contrast = p.W[perm[0], 0] - p.W[perm[1], 0]
    # measured: 2.04 observed, 2.15 latent (true 2); the stickiness contrast 1.09 / 1.13 (true 1)
    assert 1.6 < contrast < 2.5, contrast
    assert np.abs(p.R).max() < 0.1  # no recurrence on x, and none found
    log_p = p.trans_logits[perm][:, perm]
    assert 0.7 < log_p[0, 0] - log_p[0, 1] < 1.4
    # the inputs carry information the recurrence on x cannot: the input-free fit scores lower
    # (measured: by 443 nats observed, 431 latent, over the 2400 steps)
    assert fits[1].losses[-1] < fits[0].losses[-1] - 0.05 * z.size


def test_init_ends_with_a_proper_belief_that_the_first_sweep_improves():
    # init leaves the Laplace step to update (q(x) first): its q(x) is centred on the PCA states
    # with each valid step's emission precision C^T S^-1 C, a proper Gaussian, so its ELBO is a
    # finite bound; one sweep's Laplace step (at fixed parameters) must raise it well above
    rng = np.random.default_rng(5)
    y = jnp.asarray(np.cumsum(rng.normal(size=(6, 30, 3)), axis=1))
    mask = jnp.arange(30)[None] < jnp.array([30, 30, 25, 30, 20, 30])[:, None]
    model = SLDS(2, 2, 3, transitions=RecurrentTransitions())
    guide = SLDSGuide(model)
    state = jax.jit(guide.init)(jax.random.PRNGKey(0), y, mask)
    p = state.params
    prec = p.C.T @ (p.C / p.obs_var[:, None])
    np.testing.assert_allclose(state.x_cov[0, 3], jnp.linalg.inv(prec), rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(state.x_cov[2, 27], jnp.eye(2), rtol=0)  # a padded step: the N(0, I) ghost
    np.testing.assert_allclose(state.x_logdet, jnp.sum(mask, 1) * jnp.linalg.slogdet(prec)[1], rtol=1e-10)
    elbo = jax.jit(guide.elbo)
    first = float(elbo(state, y, mask))
    swept = jax.jit(dataclasses.replace(guide, fixed_params=True).update)(state, y, mask)
    after = float(elbo(swept, y, mask))
    assert np.isfinite(first) and after > first + 1.0, (first, after)


def test_cavis_step_runs_the_initialisation_and_the_sweep_as_init_then_update():
    # CAVI's compiled step (start_and_sweep) runs the initialisation's ARHMM iterations and the first
    # sweep in one loop, so that they share their q(z) and M-step code: it must give the state and
    # the loss of init, update and elbo called in turn, at the first sweep and at the next
    rng = np.random.default_rng(5)
    y = jnp.asarray(np.cumsum(rng.normal(size=(6, 30, 3)), axis=1))
    mask = jnp.arange(30)[None] < jnp.array([30, 30, 25, 30, 20, 30])[:, None]
    guide = SLDSGuide(SLDS(2, 2, 3, transitions=RecurrentTransitions()), init_arhmm_iters=5)
    key = jax.random.PRNGKey(0)

    @jax.jit
    def in_turn(key):
        first = guide.update(guide.init(key, y, mask), y, mask)
        second = guide.update(first, y, mask)
        return (first, -guide.elbo(first, y, mask)), (second, -guide.elbo(second, y, mask))

    step = jax.jit(guide.start_and_sweep)
    shapes = jax.eval_shape(guide.init, key, y, mask)
    first = step(jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes), True, key, y, mask)
    second = step(first[0], False, key, y, mask)
    for (state, loss), (want_state, want_loss) in zip((first, second), in_turn(key), strict=True):
        jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-10), state, want_state)
        np.testing.assert_allclose(loss, want_loss, rtol=1e-9)
    assert float(second[1]) < float(first[1])  # and the sweeps are the fit's: the loss falls
