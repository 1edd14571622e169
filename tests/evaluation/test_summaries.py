"""Per-step mixture summaries of sampled futures: recovery of a known mixture, degenerate clouds,
shapes, determinism, one compilation per shape, jit, and clear errors. Few distinct shapes, so the
EM is compiled only a few times."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navsds.evaluation.metrics import negative_log_likelihood
from navsds.evaluation.summaries import MIN_STD, _summarise, single_gaussian, summarise_samples

A, S, H = 2, 400, 3
KEY = jax.random.key(0)


def true_mixtures(seed=0):
    """Per (agent, step) a well-separated 2-component mixture: weights [A, H, 2], means [A, H, 2, 2],
    covariances [A, H, 2, 2, 2] (component 0 left of component 1)."""
    rng = np.random.default_rng(seed)
    w0 = rng.uniform(0.25, 0.45, (A, H))
    weights = np.stack([w0, 1 - w0], -1)
    centre = rng.normal(size=(A, H, 1, 2)) * 50.0
    means = centre + np.array([[-4.0, 0.0], [4.0, 1.5]]) + rng.normal(size=(A, H, 2, 2)) * 0.3
    f = np.diag([0.6, 1.0]) + 0.3 * rng.normal(size=(A, H, 2, 2, 2))
    covs = f @ np.swapaxes(f, -1, -2) + 0.05 * np.eye(2)
    return weights, means, covs


def draw(weights, means, covs, n, seed):
    """[A, n, H, 2] draws (numpy, independent of the code under test)."""
    rng = np.random.default_rng(seed)
    comp = (rng.random((A, H, n)) > weights[..., :1]).astype(int)  # [A, H, n]
    mu = np.take_along_axis(means, comp[..., None], axis=2)
    chol = np.take_along_axis(np.linalg.cholesky(covs), comp[..., None, None], axis=2)
    x = mu + np.einsum("ahnij,ahnj->ahni", chol, rng.normal(size=(A, H, n, 2)))
    return np.swapaxes(x, 1, 2)


@pytest.fixture(scope="module")
def truth():
    return true_mixtures()


@pytest.fixture(scope="module")
def samples(truth):
    return jnp.asarray(draw(*truth, S, seed=1))


@pytest.fixture(scope="module")
def fit2(samples):
    return summarise_samples(samples, KEY, num_components=2)


def test_shapes_and_valid_output(fit2):
    assert fit2.weights.shape == (A, H, 2)
    assert fit2.means.shape == (A, H, 2, 2)
    assert fit2.covariances.shape == (A, H, 2, 2, 2)
    np.testing.assert_allclose(np.sum(fit2.weights, -1), 1.0, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(np.asarray(fit2.covariances)) >= MIN_STD**2)


def test_recovers_a_known_mixture_up_to_permutation(truth, fit2):
    w, mu, cov = truth
    order = np.argsort(np.asarray(fit2.means)[..., 0], axis=-1)  # left component first, as in the truth
    fw = np.take_along_axis(np.asarray(fit2.weights), order, -1)
    fmu = np.take_along_axis(np.asarray(fit2.means), order[..., None], 2)
    fcov = np.take_along_axis(np.asarray(fit2.covariances), order[..., None, None], 2)
    n = w * S  # expected samples per component
    z = 3.5  # standard errors (24 weights, 48 mean and 72 covariance entries)
    assert np.all(np.abs(fw - w) <= z * np.sqrt(w * (1 - w) / S))
    var = np.diagonal(cov, axis1=-2, axis2=-1)  # [A, H, 2, 2]
    assert np.all(np.abs(fmu - mu) <= z * np.sqrt(var / n[..., None]))
    # Var(sample covariance_ij) = (Σ_ii Σ_jj + Σ_ij²) / n
    se = np.sqrt((var[..., :, None] * var[..., None, :] + cov**2) / n[..., None, None])
    assert np.all(np.abs(fcov - cov) <= z * se)


def test_deterministic_per_key_and_compiled_once(samples, fit2):
    size = _summarise._cache_size()
    again = summarise_samples(samples, KEY, num_components=2)
    for x, y in zip(fit2, again, strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    other = summarise_samples(samples + 1.0, KEY, num_components=2)  # new values, same shape
    assert _summarise._cache_size() == size
    np.testing.assert_allclose(np.asarray(other.means), np.asarray(fit2.means) + 1.0, atol=1e-6)


def test_jittable_and_independent_of_chunking(samples, fit2):
    jitted = jax.jit(lambda x, key: summarise_samples(x, key, num_components=2, chunk_size=1))
    got = jitted(samples, KEY)
    for x, y in zip(fit2, got, strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-9, atol=1e-9)


def test_ten_components_fit_held_out_draws(truth, samples):
    fit = summarise_samples(samples, KEY, num_components=10)
    held_out = np.swapaxes(draw(*truth, 500, seed=2), 1, 2)  # [A, H, 500, 2]

    def mean_nll(m):  # numpy, so that no density is compiled for three more shapes
        w, mu, cov = (np.asarray(v) for v in m)
        d = held_out[:, :, :, None] - mu[:, :, None]  # [A, H, n, K, 2]
        maha = np.einsum("ahnki,ahkij,ahnkj->ahnk", d, np.linalg.inv(cov), d)
        dens = w[:, :, None] * np.exp(-0.5 * maha) / (2 * np.pi * np.sqrt(np.linalg.det(cov)))[:, :, None]
        return float(-np.mean(np.log(dens.sum(-1))))

    nll_fit, nll_true, nll_one = mean_nll(fit), mean_nll(truth), mean_nll(single_gaussian(samples))
    assert nll_fit < nll_true + 0.15  # ~60 parameters from 400 points: a small held-out penalty
    assert nll_fit < nll_one - 0.5  # the two modes matter


def test_degenerate_clouds_give_finite_positive_definite_covariances():
    x = np.empty((A, S, H, 2))
    x[0] = [1234.5, -87.25]  # every sample identical
    points = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 2.0]])
    x[1] = points[np.arange(S) % 3][:, None, :]  # three distinct points for ten components
    fit = summarise_samples(jnp.asarray(x), KEY, num_components=10)
    w, mu, cov = (np.asarray(v) for v in fit)
    assert np.all(np.isfinite(mu)) and np.all(np.isfinite(cov))
    eig = np.linalg.eigvalsh(cov)
    assert np.all(eig >= MIN_STD**2) and np.all(eig < 1.0)
    np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("hk,hkd->hd", w[0], mu[0]), np.broadcast_to([1234.5, -87.25], (H, 2)))
    # agent 1: each point's share of the samples sits on components at that point
    near = np.linalg.norm(mu[1][:, :, None] - points[None, None], axis=-1) < 1e-3  # [H, K, 3]
    share = np.bincount(np.arange(S) % 3) / S
    np.testing.assert_allclose(np.einsum("hk,hkp->hp", w[1], near), np.broadcast_to(share, (H, 3)), atol=1e-6)
    # densities stay finite at the points themselves
    truth = np.stack([np.broadcast_to([1234.5, -87.25], (H, 2)), np.broadcast_to(points[0], (H, 2))])
    assert np.all(np.isfinite(np.asarray(negative_log_likelihood(fit, jnp.asarray(truth)))))


def test_single_gaussian_is_the_moment_match(samples):
    m = single_gaussian(samples, min_std=0.0)
    x = np.asarray(samples)
    np.testing.assert_allclose(np.asarray(m.means[:, :, 0]), x.mean(1))
    for a in range(A):
        for h in range(H):
            np.testing.assert_allclose(np.asarray(m.covariances[a, h, 0]), np.cov(x[a, :, h].T, bias=True))
    floored = single_gaussian(samples)
    np.testing.assert_allclose(
        np.asarray(floored.covariances - m.covariances), np.broadcast_to(MIN_STD**2 * np.eye(2), (A, H, 1, 2, 2))
    )
    assert np.all(np.asarray(m.weights) == 1.0)


def test_bad_input_raises():
    good = jnp.zeros((A, 5, H, 2))
    with pytest.raises(ValueError, match="samples must be"):
        summarise_samples(good[..., 0], KEY)
    with pytest.raises(ValueError, match="samples must be"):
        summarise_samples(jnp.zeros((A, 5, H, 3)), KEY)
    with pytest.raises(ValueError, match="non-finite value"):
        summarise_samples(good.at[1, 2, 0, 1].set(jnp.nan), KEY, num_components=2)
    with pytest.raises(ValueError, match="num_components"):
        summarise_samples(good, KEY, num_components=6)
    with pytest.raises(ValueError, match="chunk_size"):
        summarise_samples(good, KEY, num_components=2, chunk_size=0)
    with pytest.raises(ValueError, match="min_std"):
        summarise_samples(good, KEY, num_components=2, min_std=0.0)


def test_the_planar_sweeps_are_the_guides_map_em_sweeps():
    # _planar_em spells out GMMGuide's MAP-EM for 2-D points; from the same start both must agree
    from navsds.evaluation.summaries import _planar_em, cloud_prior
    from navsds.inference.guides.gmm import GMMGuide
    from navsds.models.mixtures import GMM

    x = jax.random.normal(jax.random.PRNGKey(3), (120, 2)) * jnp.array([2.0, 0.5])
    x = x.at[:40].add(jnp.array([6.0, -1.0]))
    x = x - x.mean(0)
    prior = cloud_prior(x, 4)
    guide = GMMGuide(GMM(prior, "full"), point_estimate=True)
    state = guide.init(jax.random.PRNGKey(0), x)
    start = state.log_resp
    for _ in range(7):
        state = guide.update(state, x)
    ref = guide.mixture_params(state)
    weights, means, covs = _planar_em(x, start, prior, 7)
    np.testing.assert_allclose(weights, np.exp(ref.log_weights), atol=1e-10)
    np.testing.assert_allclose(means, ref.means, atol=1e-10)
    np.testing.assert_allclose(covs, ref.covariances, atol=1e-10)
