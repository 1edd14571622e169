"""Emissions parts: the general and identity M-steps at the MAP of the expected log joint (the
gradient of E_q[log p(y | x)] plus the sites' log density vanishes there, in the sites' own
parameterisation); the starts they give the initialisation; the state in the observation's frame."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navsds.models.slds_emissions import GeneralEmissions, IdentityEmissions, OrthogonalEmissions, pca_states
from navsds.models.slds_params import SLDSParams, log_density_at

B, T, D = 4, 15, 2


def moments(seed, n):
    """q(x) moments (mean [B, T, D], cov [B, T, D, D]), data y [B, T, n] and valid weights [B, T]
    (the last sequence padded after step 9)."""
    rng = np.random.default_rng(seed)
    mean = rng.normal(size=(B, T, D))
    g = 0.2 * rng.normal(size=(B, T, D, D))
    cov = g @ np.swapaxes(g, -1, -2) + 0.01 * np.eye(D)
    y = mean @ rng.normal(size=(D, n)) + 0.3 * rng.normal(size=(B, T, n)) + 1.0
    w = np.ones((B, T))
    w[-1, 10:] = 0.0
    return tuple(jnp.asarray(a) for a in (mean, cov, y, w))


def start(n):
    k = 1
    return SLDSParams(
        log_init=jnp.zeros(k), trans_logits=jnp.zeros((k, k)), R=jnp.zeros((k, D)), r=jnp.zeros(k),
        init_mean=jnp.zeros((k, D)), init_cov=jnp.eye(D)[None], A=jnp.eye(D)[None], b=jnp.zeros((k, D)),
        Q=jnp.eye(D)[None], C=jnp.eye(n, D), d=jnp.zeros(n), obs_var=jnp.ones(n),
    )  # fmt: skip


@pytest.mark.parametrize(("part", "n"), [(GeneralEmissions(noise_var=0.2), 3), (IdentityEmissions(noise_var=0.2), D)])
def test_the_regression_m_step_is_the_map_of_the_expected_log_joint(part, n):
    mean, cov, y, w = moments(0, n)
    new = part.m_step(part.statistics(mean, cov, y, w), start(n))

    def objective(sites):
        (C, d, obs_var), log_prior = log_density_at(part.sample, sites, n, D)
        p = start(n)._replace(C=C, d=d, obs_var=obs_var)
        per_step = jax.vmap(lambda m, c, yy: part.expected_log_lik(p, m, c, yy))(mean, cov, y)  # [B, T]
        return jnp.sum(w * per_step) + log_prior

    sites = part.site_values(new)
    grads = jax.grad(objective)(sites)
    for name, grad in grads.items():
        assert float(jnp.max(jnp.abs(grad))) < 1e-8, name
    assert float(objective(sites)) > float(objective(part.site_values(start(n))))


def test_the_starts_the_parts_give_the_initialisation():
    _, _, y, w = moments(1, 3)
    valid = w > 0
    x0, (C, d, obs_var) = GeneralEmissions().initial_states(y, valid, D)
    np.testing.assert_allclose(C.T @ C, np.eye(D), atol=1e-12)  # principal components
    np.testing.assert_allclose(x0, jnp.einsum("btn,nd->btd", y - d, C) * w[..., None], atol=1e-12)
    np.testing.assert_array_equal(x0[-1, 10:], 0.0)
    assert bool(jnp.all(obs_var > 0))
    assert (x0, (C, d, obs_var))[0].shape == pca_states(y, valid, D)[0].shape
    x_id, (c_id, _, var_id) = IdentityEmissions(noise_var=0.02).initial_states(y[..., :D], valid, D)
    np.testing.assert_array_equal(x_id, y[..., :D])
    np.testing.assert_array_equal(c_id, np.eye(D))
    np.testing.assert_allclose(var_id, 0.02)
    assert GeneralEmissions.noise_from_residuals and OrthogonalEmissions.noise_from_residuals
    assert not IdentityEmissions.noise_from_residuals


def test_only_identity_emissions_put_the_state_in_the_observations_frame():
    p = start(D)._replace(A=jnp.asarray([[[0.9, 0.1], [0.0, 0.8]]]), b=jnp.asarray([[0.2, -0.1]]),
                          R=jnp.asarray([[1.0, -2.0]]), r=jnp.asarray([0.5]), d=jnp.asarray([0.3, -0.4]))
    folded = IdentityEmissions().in_observation_frame(jax.tree_util.tree_map(np.asarray, p))
    # y - e = x + d follows the same dynamics with b' = b + (I - A) d and logits R (y - e) + (r - R d)
    x = np.array([1.0, 2.0])
    np.testing.assert_allclose(p.A[0] @ x + p.b[0] + p.d, p.A[0] @ (x + p.d) + folded.b[0], atol=1e-12)
    np.testing.assert_allclose(p.R @ x + p.r, p.R @ (x + p.d) + folded.r, atol=1e-12)
    with pytest.raises(ValueError, match="GeneralEmissions: the latent state is not the observation"):
        GeneralEmissions().in_observation_frame(p)
    with pytest.raises(ValueError, match="orthogonal emissions need obs_dim >= latent_dim"):
        OrthogonalEmissions().check_dims(1, D)
