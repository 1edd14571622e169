"""Linear-Gaussian dynamics parts: the statistics and the closed-form expected complete-data log
likelihood against the per-step expectations; the affine part's closed-form M-step against the
generic L-BFGS M-step (one MAP, two routes); and the generic M-step recovering the parameters of a
dynamics written here with only ``sample`` and ``site_values``, from data sampled from it."""

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest

from navsds.models.slds_linear_dynamics import (
    AffineGaussianDynamics,
    LinearGaussianDynamics,
    dynamics_statistics,
    expected_complete_log_lik,
    expected_dynamics_log_lik,
)
from navsds.models.slds_params import SLDSParams, log_density_at

K, D = 2, 2


def params_of(init_mean, init_cov, A, b, Q) -> SLDSParams:
    k, d = A.shape[0], A.shape[-1]
    return SLDSParams(
        log_init=jnp.full(k, -jnp.log(k)),
        trans_logits=jnp.zeros((k, k)),
        R=jnp.zeros((k, d)),
        r=jnp.zeros(k),
        init_mean=init_mean,
        init_cov=init_cov,
        A=A,
        b=b,
        Q=Q,
        C=jnp.eye(d),
        d=jnp.zeros(d),
        obs_var=jnp.ones(d),
    )


def random_posterior(seed, num_sequences=5, num_steps=12):
    """q(z) marginals [B, T, K] and q(x) moments (mean [B, T, D], cov [B, T, D, D] SPD, cross
    [B, T-1, D, D]) of no particular model: the identities below are algebraic."""
    rng = np.random.default_rng(seed)
    marg = rng.gamma(1.0, size=(num_sequences, num_steps, K))
    marg /= marg.sum(-1, keepdims=True)
    mean = np.cumsum(rng.normal(size=(num_sequences, num_steps, D)), axis=1)
    g = 0.3 * rng.normal(size=(num_sequences, num_steps, D, D))
    cov = g @ np.swapaxes(g, -1, -2) + 0.05 * np.eye(D)
    cross = 0.1 * rng.normal(size=(num_sequences, num_steps - 1, D, D))
    return tuple(jnp.asarray(a) for a in (marg, mean, cov, cross))


def rotation(angle):
    return np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])


def some_params(seed):
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(K, D, D))
    return params_of(
        jnp.asarray(rng.normal(size=(K, D))),
        jnp.asarray(g @ np.swapaxes(g, 1, 2) + np.eye(D)),
        jnp.asarray(np.stack([0.9 * rotation(0.3), 0.7 * np.eye(D)])),
        jnp.asarray(rng.normal(size=(K, D))),
        jnp.asarray(0.5 * g @ np.swapaxes(g, 1, 2) + 0.2 * np.eye(D)),
    )


def test_the_expected_complete_log_lik_is_the_weighted_sum_of_the_expected_terms():
    marg, mean, cov, cross = random_posterior(0)
    p = some_params(1)
    per_step = jax.vmap(lambda m, c, x: expected_dynamics_log_lik(p, m, c, x))(mean, cov, cross)  # [B, T, K]
    want = jnp.sum(marg * per_step)
    stats = dynamics_statistics(marg, mean, cov, cross)
    got = expected_complete_log_lik(stats, p.init_mean, p.init_cov, p.A, p.b, p.Q)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    np.testing.assert_allclose(stats.initial_counts, marg[:, 0].sum(0), rtol=1e-12)
    np.testing.assert_allclose(stats.step_counts, marg[:, 1:].sum((0, 1)), rtol=1e-12)


def test_the_generic_m_step_reaches_the_affine_parts_closed_form_map():
    """The same MAP by two routes: AffineGaussianDynamics' conjugate closed form, and the protocol's
    generic M-step (L-BFGS over the Wishart and matrix-normal sites in unconstrained space) run to
    convergence from a start far away."""
    dyn = AffineGaussianDynamics(noise_var=0.05, weight_precision=2.0, init_var=0.5)
    marg, mean, cov, cross = random_posterior(2, num_sequences=8, num_steps=20)
    stats = dyn.statistics(marg, mean, cov, cross)
    start = params_of(
        jnp.zeros((K, D)), jnp.broadcast_to(jnp.eye(D), (K, D, D)), jnp.broadcast_to(jnp.eye(D), (K, D, D)),
        jnp.zeros((K, D)), jnp.broadcast_to(jnp.eye(D), (K, D, D)),
    )  # fmt: skip
    closed = dyn.m_step(stats, start)
    generic = jax.jit(lambda s, p: LinearGaussianDynamics.m_step(dyn, s, p, 400))(stats, start)
    for name in ("A", "b", "Q", "init_mean", "init_cov"):
        np.testing.assert_allclose(getattr(generic, name), getattr(closed, name), rtol=1e-5, atol=1e-6, err_msg=name)

    def objective(p):
        terms = expected_complete_log_lik(stats, p.init_mean, p.init_cov, p.A, p.b, p.Q)
        return float(terms + log_density_at(dyn.sample, dyn.site_values(p), K, D)[1])

    assert objective(closed) >= objective(generic) - 1e-9
    assert objective(closed) > objective(start) + 1.0


@dataclass(frozen=True)
class DampedWalk(LinearGaussianDynamics):
    """``x_t = a_k x_{t-1} + N(0, s_k^2 I)``: per state a decay ``a_k`` ~ N(1, 1) and a noise scale
    ``s_k`` ~ LogNormal(log 0.1, 1); x_0 ~ N(0, I). Only ``sample`` and ``site_values``."""

    def sample(self, num_states, latent_dim):
        with numpyro.plate("states", num_states):
            decay = numpyro.sample("decay", dist.Normal(1.0, 1.0))
            noise = numpyro.sample("noise_std", dist.LogNormal(jnp.log(0.1), 1.0))
        eye = jnp.eye(latent_dim)
        k = num_states
        return (
            jnp.zeros((k, latent_dim)),
            jnp.broadcast_to(eye, (k, latent_dim, latent_dim)),
            decay[:, None, None] * eye,
            jnp.zeros((k, latent_dim)),
            noise[:, None, None] ** 2 * eye,
        )

    def site_values(self, params):
        return {"decay": params.A[:, 0, 0], "noise_std": jnp.sqrt(params.Q[:, 0, 0])}


def test_the_generic_m_step_recovers_a_new_dynamics_from_its_own_samples():
    truth_decay, truth_noise = np.array([0.5, 0.95]), np.array([0.3, 0.1])
    rng = np.random.default_rng(3)
    b_count, t_count = 20, 60
    z = (np.arange(t_count)[None, :] // 15 + np.arange(b_count)[:, None]) % 2  # blocks of 15 steps
    x = np.zeros((b_count, t_count, D))
    x[:, 0] = rng.normal(size=(b_count, D))
    for t in range(1, t_count):
        x[:, t] = truth_decay[z[:, t], None] * x[:, t - 1] + truth_noise[z[:, t], None] * rng.normal(size=(b_count, D))
    # q(z) the true states, q(x) a point mass on the data: the M-step of exact EM on observed states
    marg = jax.nn.one_hot(z, K, dtype=jnp.float64)
    zeros = jnp.zeros((b_count, t_count, D, D))
    dyn = DampedWalk()
    stats = dyn.statistics(marg, jnp.asarray(x), zeros, zeros[:, 1:])
    start = params_of(
        jnp.zeros((K, D)), jnp.broadcast_to(jnp.eye(D), (K, D, D)), jnp.broadcast_to(jnp.eye(D), (K, D, D)),
        jnp.zeros((K, D)), jnp.broadcast_to(jnp.eye(D), (K, D, D)),
    )  # fmt: skip
    fit = jax.jit(lambda s: dyn.m_step(s, start, 100))(stats)
    got = dyn.site_values(fit)
    # ~600 steps per state: sampling error ~0.03 on the decay, ~3 % on the noise
    np.testing.assert_allclose(got["decay"], truth_decay, atol=0.06)
    np.testing.assert_allclose(got["noise_std"], truth_noise, rtol=0.08)
    # the initial state is fixed by the part: the M-step leaves what the part does not sample as sampled
    np.testing.assert_array_equal(fit.init_cov, start.init_cov)

    # a generalised EM step: a few L-BFGS iterations raise the objective, never lower it
    def objective(p):
        terms = expected_complete_log_lik(stats, p.init_mean, p.init_cov, p.A, p.b, p.Q)
        return float(terms + log_density_at(dyn.sample, dyn.site_values(p), K, D)[1])

    values = [objective(start)]
    p = start
    for _ in range(4):
        p = dyn.m_step(stats, p, 2)
        values.append(objective(p))
    assert np.all(np.diff(values) >= 0), values
    assert values[-1] <= objective(fit) + 1e-8


def test_a_site_without_a_value_is_refused():
    @dataclass(frozen=True)
    class Forgetful(DampedWalk):
        def site_values(self, params):
            return {"decay": params.A[:, 0, 0]}

    marg, mean, cov, cross = random_posterior(4)
    stats = dynamics_statistics(marg, mean, cov, cross)
    with pytest.raises(ValueError, match=r"Forgetful.site_values gives no value for the sample sites \['noise_std'\]"):
        Forgetful().m_step(stats, some_params(0), 3)
