"""Metrics against hand-computed values: displacement, NCE and NLL closed forms, HDR coverage (exact
for one Gaussian, Monte Carlo for mixtures, checked for calibration on draws from the prediction
itself), minADE_k / minFDE_k, masks that exclude padding exactly, and clear errors for bad input."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navsds.evaluation.metrics import (
    MetricReport,
    _planar_log_density,
    calibration_curve,
    coverage,
    displacement_error,
    evaluate,
    hdr_mass,
    in_region,
    min_displacement,
    negative_log_likelihood,
    normalized_calibration_error,
)
from navsds.models.trajectory_mixture import TrajectoryMixture

KEY = jax.random.key(0)
# Mixture tests share one shape (and the calibration tests another), so the Monte Carlo HDR estimator
# compiles only a few times.
SHAPE = (4, 6)


def mixture(weights, means, covs):
    """A TrajectoryMixture from nested lists / arrays with leading [A, H]."""
    return TrajectoryMixture(jnp.asarray(weights, float), jnp.asarray(means, float), jnp.asarray(covs, float))


def gaussian(mean, cov, shape=(1, 1)):
    """One Gaussian, the same at every one of ``shape`` = (A, H) agent-steps."""
    a, h = shape
    mean, cov = np.asarray(mean, float), np.asarray(cov, float)
    return mixture(np.ones((a, h, 1)), np.broadcast_to(mean, (a, h, 1, 2)), np.broadcast_to(cov, (a, h, 1, 2, 2)))


def random_mixture(rng, a, h, k, spread=3.0):
    w = rng.dirichlet(np.ones(k), (a, h))
    mu = rng.normal(size=(a, h, k, 2)) * spread
    f = np.eye(2) + 0.4 * rng.normal(size=(a, h, k, 2, 2))
    return mixture(w, mu, f @ np.swapaxes(f, -1, -2) + 0.05 * np.eye(2))


def sample_from(rng, m: TrajectoryMixture) -> np.ndarray:
    """[A, H, 2] one draw from each step's mixture (numpy, independent of the code under test)."""
    w, mu, cov = (np.asarray(x) for x in m)
    a, h, k = w.shape
    u = rng.random((a, h, 1))
    comp = np.minimum((u > np.cumsum(w, -1)).sum(-1), k - 1)
    idx = np.ix_(np.arange(a), np.arange(h))
    chol = np.linalg.cholesky(cov[idx[0], idx[1], comp])
    return mu[idx[0], idx[1], comp] + np.einsum("ahij,ahj->ahi", chol, rng.normal(size=(a, h, 2)))


# --- closed forms ----------------------------------------------------------------------------------


def test_single_gaussian_at_known_offset():
    # truth (3, 4) from the mean: distance 5; covariance diag(1, 4)
    m = gaussian([0.0, 0.0], [[1.0, 0.0], [0.0, 4.0]])
    y = jnp.array([[[3.0, 4.0]]])
    assert float(displacement_error(m, y)[0, 0]) == pytest.approx(5.0)
    # NCE = |5 - sqrt(tr Σ)| = |5 - sqrt(5)|
    assert float(normalized_calibration_error(m, y)[0, 0]) == pytest.approx(5.0 - math.sqrt(5.0))
    # NLL = log 2π + ½ log det Σ + ½ r², r² = 9/1 + 16/4 = 13
    nll = math.log(2 * math.pi) + 0.5 * math.log(4.0) + 0.5 * 13.0
    assert float(negative_log_likelihood(m, y)[0, 0]) == pytest.approx(nll)
    # exact HDR mass 1 - exp(-r²/2): outside the 0.9 and 0.95 regions, and inside only from level 1 - e^-6.5
    assert float(hdr_mass(m, y)[0, 0]) == pytest.approx(1.0 - math.exp(-6.5))
    assert not bool(in_region(m, y, 0.95)[0, 0])
    assert bool(in_region(m, y, 0.999)[0, 0])


def test_correlated_gaussian_nll_and_region():
    cov = np.array([[2.0, 0.8], [0.8, 1.0]])
    y = np.array([1.0, -1.0])
    m = gaussian([0.0, 0.0], cov)
    r2 = float(y @ np.linalg.solve(cov, y))
    nll = math.log(2 * math.pi) + 0.5 * math.log(np.linalg.det(cov)) + 0.5 * r2
    assert float(negative_log_likelihood(m, jnp.asarray(y)[None, None])[0, 0]) == pytest.approx(nll)
    level = 1.0 - math.exp(-0.5 * r2)  # the truth sits on this level's boundary
    assert bool(in_region(m, jnp.asarray(y)[None, None], level + 1e-6)[0, 0])
    assert not bool(in_region(m, jnp.asarray(y)[None, None], level - 1e-6)[0, 0])


def test_two_component_mixture_by_hand():
    w = [0.25, 0.75]
    means = [[0.0, 0.0], [10.0, 0.0]]
    covs = [np.eye(2), 9.0 * np.eye(2)]  # sqrt(tr Σ) = √2 and 3√2
    m = mixture([[w]], [[means]], [[covs]])
    y = jnp.array([[[6.0, 8.0]]])
    d1, d2 = 10.0, math.sqrt(16.0 + 64.0)
    assert float(displacement_error(m, y)[0, 0]) == pytest.approx(0.25 * d1 + 0.75 * d2)
    nce = 0.25 * abs(d1 - math.sqrt(2)) + 0.75 * abs(d2 - 3 * math.sqrt(2))
    assert float(normalized_calibration_error(m, y)[0, 0]) == pytest.approx(nce)
    p = 0.25 * math.exp(-0.5 * d1**2) / (2 * math.pi) + 0.75 * math.exp(-0.5 * d2**2 / 9.0) / (2 * math.pi * 9.0)
    assert float(negative_log_likelihood(m, y)[0, 0]) == pytest.approx(-math.log(p))


def test_zero_weight_component_is_ignored():
    y = jnp.array([[[1.0, 1.0]]])
    one = gaussian([0.0, 0.0], np.eye(2))
    two = mixture([[[1.0, 0.0]]], [[[[0.0, 0.0], [50.0, 50.0]]]], [[[np.eye(2), np.eye(2)]]])
    for f in (displacement_error, normalized_calibration_error, negative_log_likelihood):
        assert float(f(two, y)[0, 0]) == pytest.approx(float(f(one, y)[0, 0]))


# --- perfect and useless predictors ----------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 2])
def test_perfect_predictor(k):
    rng = np.random.default_rng(1)
    a, h = SHAPE
    truth = rng.normal(size=(a, h, 2)) * 10
    w = np.full((a, h, k), 1.0 / k)
    mu = np.repeat(truth[:, :, None], k, axis=2)
    m = mixture(w, mu, np.broadcast_to(1e-6 * np.eye(2), (a, h, k, 2, 2)))
    report = evaluate(m, jnp.asarray(truth), KEY)
    assert report.overall["ADE"] == pytest.approx(0.0, abs=1e-12)
    assert report.overall["FDE"] == pytest.approx(0.0, abs=1e-12)
    for level in (50, 90, 95):
        assert report.overall[f"coverage{level}"] == 1.0
    assert coverage(m, jnp.asarray(truth), (0.05, 0.5, 0.99), KEY) == {0.05: 1.0, 0.5: 1.0, 0.99: 1.0}
    assert report.overall["NCE"] == pytest.approx(math.sqrt(2e-6), rel=1e-6)  # |0 - sqrt(tr Σ)|


@pytest.mark.parametrize("k", [1, 2])
def test_useless_predictor_covers_nothing(k):
    rng = np.random.default_rng(2)
    a, h = SHAPE
    truth = rng.normal(size=(a, h, 2))
    mu = truth[:, :, None] + np.array([1000.0, 0.0]) + np.arange(k)[:, None] * np.array([0.0, 5.0])
    m = mixture(np.full((a, h, k), 1.0 / k), mu, np.broadcast_to(np.eye(2), (a, h, k, 2, 2)))
    cov = coverage(m, jnp.asarray(truth), rng_key=KEY)
    assert cov == {0.5: 0.0, 0.9: 0.0, 0.95: 0.0}
    assert evaluate(m, jnp.asarray(truth), KEY).overall["ADE"] > 999.0


# --- calibration ---------------------------------------------------------------------------------


def within_binomial(freq, level, n, sigmas=3.0):
    return abs(freq - level) <= sigmas * math.sqrt(level * (1 - level) / n)


CAL_SHAPE, CAL_DRAWS = (40, 50), 1000  # 2000 agent-steps


def test_calibrated_gaussian_covers_its_level():
    rng = np.random.default_rng(3)
    a, h = CAL_SHAPE
    m = random_mixture(rng, a, h, 1)
    truth = sample_from(rng, m)
    cov = coverage(m, jnp.asarray(truth), (0.5, 0.9, 0.95))
    for level, freq in cov.items():
        assert within_binomial(freq, level, a * h), (level, freq)


def test_calibrated_mixture_covers_its_level_monte_carlo():
    # the Monte Carlo HDR estimator (K > 1): truth drawn from the predicted 2-component mixture itself
    rng = np.random.default_rng(4)
    a, h = CAL_SHAPE
    m = random_mixture(rng, a, h, 2)
    truth = sample_from(rng, m)
    levels, freq = calibration_curve(m, jnp.asarray(truth), jax.random.key(1), num_draws=CAL_DRAWS)
    assert levels.shape == freq.shape == (19,)
    i90 = int(np.argmin(np.abs(levels - 0.9)))
    assert within_binomial(freq[i90], 0.9, a * h)
    # the whole curve near the diagonal (19 correlated checks: 3.5 standard errors)
    assert all(within_binomial(f, lv, a * h, 3.5) for lv, f in zip(levels, freq, strict=True)), freq
    assert np.all(np.diff(freq) >= 0)


def test_monte_carlo_mass_matches_exact_for_a_duplicated_gaussian():
    # two identical components are one Gaussian: the estimate must track the exact chi-square mass
    rng = np.random.default_rng(5)
    one = random_mixture(rng, *CAL_SHAPE, 1)
    two = mixture(
        jnp.full((*CAL_SHAPE, 2), 0.5), jnp.repeat(one.means, 2, axis=2), jnp.repeat(one.covariances, 2, axis=2)
    )
    truth = jnp.asarray(sample_from(rng, one))
    exact = np.asarray(hdr_mass(one, truth))
    mc = np.asarray(hdr_mass(two, truth, jax.random.key(7), num_draws=CAL_DRAWS))
    # standard error sqrt(u (1 - u) / n) <= 0.016; the largest of 2000 within 4.5 of those
    err = np.abs(exact - mc)
    assert np.max(err) < 0.07
    assert np.mean(err) < 0.012  # E|error| ~ 0.8 x the mean standard error (about 0.011)


def test_planar_density_is_the_mixture_density():
    # the Monte Carlo estimator's closed-form 2-D density against numpy's linear algebra
    rng = np.random.default_rng(11)
    m = random_mixture(rng, 1, 1, 3)
    w, mu, cov = (np.asarray(v)[0, 0] for v in m)
    x = rng.normal(size=(50, 2)) * 3
    d = x[:, None] - mu  # [50, K, 2]
    maha = np.einsum("nki,kij,nkj->nk", d, np.linalg.inv(cov), d)
    want = np.log(np.sum(w * np.exp(-0.5 * maha) / (2 * np.pi * np.sqrt(np.linalg.det(cov))), axis=1))
    got = _planar_log_density(*(jnp.asarray(v) for v in (w, mu, cov, x)))
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-10)


def test_hdr_mass_is_deterministic_and_jittable():
    rng = np.random.default_rng(6)
    m = random_mixture(rng, *SHAPE, 2)
    truth = jnp.asarray(sample_from(rng, m))
    u1 = hdr_mass(m, truth, jax.random.key(3))
    np.testing.assert_array_equal(np.asarray(u1), np.asarray(hdr_mass(m, truth, jax.random.key(3))))
    # jitted, and in chunks of 5 agent-steps: the draws are the same
    jitted = jax.jit(lambda m, y, k: in_region(m, y, 0.9, k, chunk_size=5))
    np.testing.assert_array_equal(np.asarray(jitted(m, truth, jax.random.key(3))), np.asarray(u1 <= 0.9))
    assert not np.array_equal(np.asarray(u1), np.asarray(hdr_mass(m, truth, jax.random.key(4))))
    de = jax.jit(displacement_error)(m, truth)
    np.testing.assert_allclose(np.asarray(de), np.asarray(displacement_error(m, truth)))


# --- sampled futures -----------------------------------------------------------------------------


def test_min_displacement_by_hand():
    truth = np.zeros((1, 2, 2))
    samples = np.array(
        [
            [
                [[1.0, 0.0], [1.0, 0.0]],  # errors 1, 1: ADE 1, FDE 1
                [[0.0, 0.0], [3.0, 0.0]],  # errors 0, 3: ADE 1.5, FDE 3
                [[0.0, 0.2], [0.0, 0.1]],  # errors 0.2, 0.1: best on both, but third
            ]
        ]
    )
    ade, fde = min_displacement(jnp.asarray(samples), jnp.asarray(truth), 2)
    assert float(ade[0]) == pytest.approx(1.0)
    assert float(fde[0]) == pytest.approx(1.0)
    samples[0, 0, 1] = [4.0, 0.0]  # sample 0: ADE 2.5, FDE 4; sample 1 wins both
    ade, fde = min_displacement(jnp.asarray(samples), jnp.asarray(truth), 2)
    assert (float(ade[0]), float(fde[0])) == pytest.approx((1.5, 3.0))
    # minADE and minFDE from different samples
    samples[0, 0] = [[3.0, 0.0], [0.5, 0.0]]  # sample 0: ADE 1.75, FDE 0.5
    samples[0, 1] = [[0.0, 0.0], [2.0, 0.0]]  # sample 1: ADE 1, FDE 2
    ade, fde = min_displacement(jnp.asarray(samples), jnp.asarray(truth), 2)
    assert (float(ade[0]), float(fde[0])) == pytest.approx((1.0, 0.5))
    ade, fde = min_displacement(jnp.asarray(samples), jnp.asarray(truth), 3)
    assert (float(ade[0]), float(fde[0])) == pytest.approx((0.15, 0.1))
    # a mask: step 1 invalid, so the final step is step 0 for this agent
    ade, fde = min_displacement(jnp.asarray(samples), jnp.asarray(truth), 3, mask=jnp.array([[True, False]]))
    assert (float(ade[0]), float(fde[0])) == pytest.approx((0.0, 0.0))


# --- masks ---------------------------------------------------------------------------------------


def assert_reports_equal(a: MetricReport, b: MetricReport, steps=slice(None)):
    assert a.overall.keys() == b.overall.keys()
    for key in a.overall:
        assert a.overall[key] == pytest.approx(b.overall[key], rel=1e-12, abs=1e-12), key
    for key in a.per_step:
        np.testing.assert_allclose(a.per_step[key][steps], b.per_step[key], rtol=1e-12, err_msg=key)


def pad(x, agents, steps, fill=np.nan):
    x = np.asarray(x)
    width = [(0, agents), (0, steps)] + [(0, 0)] * (x.ndim - 2)
    return np.pad(x, width, constant_values=fill)


def test_padding_is_excluded_exactly():
    # K = 1 (exact coverage): padding agents and steps with NaN garbage changes nothing
    rng = np.random.default_rng(7)
    a, h, s = 4, 6, 5
    m = random_mixture(rng, a, h, 1)
    truth = sample_from(rng, m)
    samples = truth[:, None] + rng.normal(size=(a, s, h, 2))
    ref = evaluate(m, jnp.asarray(truth), KEY, samples=jnp.asarray(samples), ks=(1, 3))
    padded = mixture(*(pad(x, 2, 3) for x in m))
    mask = pad(np.ones((a, h), bool), 2, 3, False)
    samples_p = np.pad(samples, [(0, 2), (0, 0), (0, 3), (0, 0)], constant_values=np.nan)
    with pytest.warns(RuntimeWarning, match="no valid agent"):
        got = evaluate(
            padded,
            jnp.asarray(pad(truth, 2, 3)),
            KEY,
            mask=jnp.asarray(mask),
            samples=jnp.asarray(samples_p),
            ks=(1, 3),
        )
    assert_reports_equal(got, ref, steps=slice(0, h))
    assert all(np.isnan(v[h:]).all() for v in got.per_step.values())
    np.testing.assert_array_equal(got.count, [a] * h + [0] * 3)


def test_masked_steps_inside_tracks():
    rng = np.random.default_rng(8)
    a, h = SHAPE
    m = random_mixture(rng, a, h, 2)
    truth = sample_from(rng, m)
    mask = rng.random((a, h)) > 0.3
    mask[0] = [True, True, True, False, False, False]  # agent 0 ends at step 2
    truth_nan = np.where(mask[..., None], truth, np.nan)
    report = evaluate(m, jnp.asarray(truth_nan), KEY, mask=jnp.asarray(mask))
    de = np.asarray(displacement_error(m, jnp.asarray(truth)))
    nll = np.asarray(negative_log_likelihood(m, jnp.asarray(truth)))
    assert report.overall["ADE"] == pytest.approx(de[mask].mean())
    assert report.overall["NLL"] == pytest.approx(nll[mask].mean())
    last = [max(np.flatnonzero(row)) for row in mask if row.any()]
    fde = [de[i, j] for i, j in zip(np.flatnonzero(mask.any(1)), last, strict=True)]
    assert report.overall["FDE"] == pytest.approx(np.mean(fde))
    for j in range(h):
        assert report.per_step["ADE"][j] == pytest.approx(de[mask[:, j], j].mean())
    np.testing.assert_array_equal(report.count, mask.sum(0))


def test_report_keys():
    rng = np.random.default_rng(9)
    m = random_mixture(rng, *SHAPE, 2)
    truth = jnp.asarray(sample_from(rng, m))
    samples = jnp.asarray(rng.normal(size=(SHAPE[0], 20, SHAPE[1], 2)))
    report = evaluate(m, truth, KEY, samples=samples)
    base = ["ADE", "FDE", "NCE", "NLL", "coverage50", "coverage90", "coverage95"]
    assert list(report.overall) == [*base, "minADE_1", "minFDE_1", "minADE_5", "minFDE_5", "minADE_20", "minFDE_20"]
    assert set(report.per_step) == {"ADE", "NCE", "NLL", "coverage90"}
    assert all(v.shape == (SHAPE[1],) for v in report.per_step.values())
    assert report.overall["minADE_20"] <= report.overall["minADE_5"] <= report.overall["minADE_1"]
    assert list(evaluate(m, truth, KEY).overall) == base


# --- bad input -----------------------------------------------------------------------------------


@pytest.fixture
def good():
    rng = np.random.default_rng(10)
    m = random_mixture(rng, *SHAPE, 2)
    return m, jnp.asarray(sample_from(rng, m))


def test_shape_mismatches_raise(good):
    m, y = good
    with pytest.raises(ValueError, match="truth must be"):
        displacement_error(m, y[:, :-1])
    with pytest.raises(ValueError, match=r"mixture\.means"):
        evaluate(m._replace(means=m.means[..., :1, :]), y, KEY)
    with pytest.raises(ValueError, match=r"mixture\.covariances"):
        negative_log_likelihood(m._replace(covariances=m.covariances[..., 0]), y)
    with pytest.raises(ValueError, match="mask must be"):
        evaluate(m, y, KEY, mask=jnp.ones((4, 7), bool))
    with pytest.raises(ValueError, match="samples must be"):
        evaluate(m, y, KEY, samples=jnp.zeros((4, 5, 7, 2)))
    with pytest.raises(ValueError, match="ks"):
        evaluate(m, y, KEY, samples=jnp.zeros((4, 5, 6, 2)), ks=(1, 6))
    with pytest.raises(ValueError, match="k must be"):
        min_displacement(jnp.zeros((4, 5, 6, 2)), y, 0)


def test_bad_values_raise(good):
    m, y = good
    with pytest.raises(ValueError, match="truth has a non-finite"):
        evaluate(m, y.at[1, 2, 0].set(jnp.nan), KEY)
    with pytest.raises(ValueError, match=r"mixture\.means has a non-finite value at \(0, 1\)"):
        coverage(m._replace(means=m.means.at[0, 1, 0, 0].set(jnp.inf)), y)
    with pytest.raises(ValueError, match="sum to 1"):
        displacement_error(m._replace(weights=m.weights * 0.9), y)
    with pytest.raises(ValueError, match="sum to 1"):
        displacement_error(m._replace(weights=m.weights.at[0, 0].set(jnp.array([1.5, -0.5]))), y)
    with pytest.raises(ValueError, match="positive definite"):
        negative_log_likelihood(
            m._replace(covariances=m.covariances.at[0, 0, 0].set(jnp.diag(jnp.array([1.0, -1.0])))), y
        )
    with pytest.raises(ValueError, match="mask removes every"):
        evaluate(m, y, KEY, mask=jnp.zeros(SHAPE, bool))
    # a NaN the mask removes is fine
    mask = jnp.ones(SHAPE, bool).at[1, 2].set(False)
    assert np.isfinite(evaluate(m, y.at[1, 2].set(jnp.nan), KEY, mask=mask).overall["ADE"])


@pytest.mark.parametrize("levels", [(0.0,), (0.5, 1.0), (1.5,), ()])
def test_levels_outside_the_unit_interval_raise(good, levels):
    m, y = good
    with pytest.raises(ValueError, match="levels"):
        coverage(m, y, levels)
    with pytest.raises(ValueError, match="levels"):
        calibration_curve(m, y, KEY, levels=levels)


def test_level_of_in_region_checked(good):
    m, y = good
    with pytest.raises(ValueError, match="level"):
        in_region(m, y, 1.0, KEY)
