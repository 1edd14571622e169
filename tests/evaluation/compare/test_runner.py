"""The inference comparison run end to end (navsds.evaluation.compare: runner, fitting, scoring,
reports): every algorithm reaches a known conjugate posterior, CAVI and SVI are scored by one ELBO
definition, the table and the files are complete.

One module-scoped run of every GMM algorithm on a K = 1 Normal-Gamma model (the exact posterior is
closed form) serves most tests; it is small (60 points, 2-D) because the cost is compilation (XLA
compiles every algorithm's fit and scores: about a minute of the module's time)."""

import csv
import math

import jax.numpy as jnp
import numpy as np
import optax
import pytest

from navsds.evaluation.compare import (
    AlgorithmSpec,
    format_markdown,
    run_comparison,
    write_outputs,
)
from navsds.models.mixtures import GMMPrior

pytestmark = pytest.mark.slow

ALL = ("cavi", "map_em", "svi_delta", "svi_normal", "svi_lowrank", "nuts")

# an informative prior (m0 = 0, κ0 = 1, a0 = 2, b0 = 1 per dimension) so the posterior is not the
# maximum-likelihood fit and a wrong prior term would show
PRIOR = GMMPrior(
    concentration=jnp.ones(1),
    mean=jnp.zeros(2),
    kappa=jnp.asarray(1.0),
    dof=jnp.asarray(4.0),
    scale_inv=2.0 * jnp.ones(2),
)
TRUE_MEAN, TRUE_STD = np.array([1.0, -2.0]), np.array([0.7, 1.3])


def gaussian(n, seed):
    return jnp.asarray(np.random.default_rng(seed).normal(TRUE_MEAN, TRUE_STD, (n, 2)))


def two_clusters(n, seed):
    rng = np.random.default_rng(seed)
    z = rng.integers(0, 2, n)
    return jnp.asarray(np.array([[-3.0, 0.0], [3.0, 1.0]])[z] + rng.normal(0.0, 0.6, (n, 2)))


def normal_gamma_posterior(x, prior):
    """Per dimension: λ ~ Gamma(a0 = dof / 2, rate b0 = scale_inv / 2), μ | λ ~ N(m0, 1 / (κ0 λ)).
    Returns the posterior mean and variance of μ (a Student t), the mean of λ, and the joint mode's λ
    (one more power of λ than the Gamma's own mode, from N(μ | m, 1 / (κ λ)))."""
    x = np.asarray(x)
    n, xbar = x.shape[0], x.mean(0)
    k0, m0 = float(prior.kappa), np.asarray(prior.mean)
    a0, b0 = float(prior.dof) / 2, np.asarray(prior.scale_inv) / 2
    kn, an = k0 + n, a0 + n / 2
    mn = (k0 * m0 + n * xbar) / kn
    bn = b0 + 0.5 * ((x - xbar) ** 2).sum(0) + k0 * n * (xbar - m0) ** 2 / (2 * kn)
    return {"mean": mn, "var": bn / (kn * (an - 1)), "prec": an / bn, "prec_mode": (an - 0.5) / bn}


@pytest.fixture(scope="module")
def conjugate():
    train, test = gaussian(60, 0), gaussian(40, 1)
    result = run_comparison(
        "gmm",
        train,
        test,
        ALL,
        seed=3,
        cavi_steps=20,
        svi_steps=1500,
        num_checkpoints=5,
        num_warmup=200,
        num_samples=200,
        num_chains=2,
        num_draws=400,
        num_elbo_particles=200,
        model_options={"num_components": 1, "prior": PRIOR},
    )
    return train, result


def test_every_algorithm_reaches_the_conjugate_posterior(conjugate):
    train, result = conjugate
    post = normal_gamma_posterior(train, PRIOR)
    sd = np.sqrt(post["var"])
    for row in result.results:
        assert row.status == "ok", row.notes
        mu = row.draws["gmm/mean"][:, 0]  # [S, 2]
        lam = row.draws["gmm/precision"][:, 0]
        if mu.shape[0] == 1:
            # a point estimate (MAP-EM, AutoDelta): the joint mode, whose μ is the posterior mean
            np.testing.assert_allclose(mu[0], post["mean"], rtol=1e-3, atol=1e-3, err_msg=row.algorithm)
            np.testing.assert_allclose(lam[0], post["prec_mode"], rtol=1e-3, err_msg=row.algorithm)
            continue
        # posterior mean of μ within a fraction of a posterior sd: MC error of 400 draws is 0.05 sd,
        # of NUTS (ESS ~ 200) 0.07 sd; SVI's last Adam iterate (step 1e-2) jitters by ~0.1 sd more
        tol = 0.2 if row.method in ("cavi", "nuts") else 0.3
        assert np.all(np.abs(mu.mean(0) - post["mean"]) < tol * sd), (row.algorithm, mu.mean(0), post["mean"], sd)
        # variances: CAVI's family is the exact Normal-Gamma (and NUTS is exact); mean-field / low-rank
        # Gaussians in the unconstrained space are close (mean field: Var μ off by a / (a - 1) ~ 3 %)
        rtol = 0.2 if row.method in ("cavi", "nuts") else 0.3
        np.testing.assert_allclose(mu.var(0), post["var"], rtol=rtol, err_msg=row.algorithm)
        np.testing.assert_allclose(lam.mean(0), post["prec"], rtol=0.15, err_msg=row.algorithm)


def test_the_table_scores_cavi_and_svi_on_the_same_elbo(conjugate):
    _, result = conjugate
    cavi, normal = result["cavi"], result["svi_normal"]
    # CAVI: numpyro's estimate of its own closed-form objective
    assert abs(cavi.scores["neg_elbo_mc"] - cavi.scores["loss_own"]) < 4 * cavi.scores["neg_elbo_mc_se"] + 1e-6
    # K = 1: CAVI's q is the exact posterior, so its -ELBO is -log p(data), the least any q reaches;
    # the Gaussian SVI families sit a little above it, on the same scale
    assert normal.scores["neg_elbo_mc"] > cavi.scores["neg_elbo_mc"] - 4 * normal.scores["neg_elbo_mc_se"]
    assert normal.scores["neg_elbo_mc"] - cavi.scores["neg_elbo_mc"] < 1.0
    # and the importance-sampled evidence of every VI row agrees with the exact one
    for name in ("cavi", "svi_normal", "svi_lowrank"):
        assert result[name].scores["log_evidence_is"] == pytest.approx(-cavi.scores["loss_own"], abs=0.1), name


def test_table_has_a_row_per_algorithm_with_finite_numbers(conjugate):
    _, result = conjugate
    rows = result.table()
    assert [r["algorithm"] for r in rows] == list(ALL)
    for row in rows:
        name = row["algorithm"]
        assert row["seed"] == 3
        for col in ("compile_s", "run_s", "heldout_ll", "ade", "num_draws"):
            assert math.isfinite(row[col]), (name, col)
        assert row["compile_s"] > 0 and row["run_s"] > 0, name
        if name != "nuts":
            assert math.isfinite(row["loss_own"]) and math.isfinite(row["neg_elbo_mc"]), name
        if name in ("cavi", "svi_normal", "svi_lowrank"):
            for col in ("log_evidence_is", "elpd_loo", "loo_khat_max"):
                assert math.isfinite(row[col]), (name, col)
            # K = 1: CAVI's q is the exact posterior, its importance weights constant, k-hat undefined
            assert math.isfinite(row["psis_khat"]) or "k-hat undefined" in row["notes"], name
            assert math.isnan(row["rhat_max"]) and row["notes"], name
        if name in ("map_em", "svi_delta"):
            assert math.isnan(row["psis_khat"]) and "point estimate" in row["notes"], name
    # held-out density: every fit of the same posterior predicts about equally well
    heldout = [r["heldout_ll"] for r in rows]
    assert max(heldout) - min(heldout) < 0.1, heldout


def test_compile_time_is_apart_from_run_time_and_traces_are_recorded(conjugate):
    _, result = conjugate
    for r in result.results:
        assert r.compile_s > 0 and r.run_s > 0
        if r.method == "nuts":
            assert r.trace_loss.size == 0
            continue
        # steady-state VI steps on 60 points are far cheaper than compiling them
        assert r.run_s < r.compile_s, (r.algorithm, r.run_s, r.compile_s)
        assert r.trace_iterations.tolist() == sorted(r.trace_iterations.tolist())
        assert np.all(np.diff(r.trace_seconds) > 0) and r.trace_seconds[-1] == pytest.approx(r.run_s)
        assert r.losses.size == r.iterations == r.trace_iterations[-1]


def test_nuts_diagnostics_on_the_easy_case(conjugate):
    _, result = conjugate
    nuts = result["nuts"]
    assert nuts.scores["rhat_max"] < 1.05
    assert nuts.scores["ess_bulk_min"] > 50
    assert math.isfinite(nuts.scores["elpd_loo"]) and nuts.scores["loo_khat_max"] < 0.7
    assert set(nuts.arviz.children) >= {"posterior", "log_likelihood", "sample_stats"}
    assert nuts.arviz["posterior"]["gmm.mean"].shape[:2] == (2, 200)


def test_psis_khat_is_finite_and_small_for_good_vi(conjugate):
    _, result = conjugate
    for name in ("svi_normal", "svi_lowrank"):
        khat = result[name].scores["psis_khat"]
        assert math.isfinite(khat) and khat < 0.7, (name, khat)


def test_outputs_csv_markdown_and_plot(conjugate, tmp_path):
    _, result = conjugate
    paths = write_outputs(result, tmp_path / "out")
    with paths["csv"].open() as f:
        rows = list(csv.DictReader(f))
    assert [r["algorithm"] for r in rows] == list(ALL)
    assert {"compile_s", "run_s", "neg_elbo_mc", "heldout_ll", "ade", "psis_khat", "rhat_max", "seed"} <= set(rows[0])
    md = paths["markdown"].read_text()
    assert all(f"| {name} |" in md for name in ALL) and "n/a" in md
    assert md == format_markdown(result)
    png = paths["plot"].read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_cgmm_with_svi_and_an_optax_optimiser():
    rng = np.random.default_rng(0)
    features = rng.normal(size=(80, 2))
    z = rng.integers(0, 2, 80)
    data = np.array([[-2.0, 0.0], [2.0, 1.0]])[z] + 0.8 * features[:, :1] + rng.normal(0, 0.4, (80, 2))
    train = (jnp.asarray(features[:60]), jnp.asarray(data[:60]))
    test = (jnp.asarray(features[60:]), jnp.asarray(data[60:]))
    # one algorithm (compilation is the cost): AutoNormal over the linear weights with an optax
    # optimiser passed in; AutoDelta on the cGMM goes through the same code as on the GMM
    algo = AlgorithmSpec("svi_normal_sgd", "svi", "normal", optimizer=optax.sgd(1e-3, momentum=0.9), num_steps=300)
    result = run_comparison("cgmm", train, test, [algo], num_checkpoints=3, num_draws=200, num_elbo_particles=100)
    (row,) = result.table()
    for col in ("compile_s", "run_s", "loss_own", "neg_elbo_mc", "heldout_ll", "ade", "psis_khat", "elpd_loo"):
        assert math.isfinite(row[col]), col
    fit = result["svi_normal_sgd"]
    assert fit.iterations == 300 and fit.objective == "TraceEnum_ELBO"
    # feature 0 explains part of the spread: the linear weights (started at zero, the base mixture)
    # learn, and pick the informative feature
    assert fit.losses[-20:].mean() < fit.losses[:20].mean() - 5.0
    weights = fit.draws["cgmm/mean_weights"].mean(0)  # [F, K, D]
    assert np.abs(weights[0]).max() > 0.3 > np.abs(weights[1]).max()  # feature 0 moves the means, 1 does not


def test_nuts_size_guard_skips_with_a_reason_and_a_task_metric_can_be_passed(tmp_path):
    def mean_square(draws, args):  # squared error of the posterior-mean weighted component mean
        centre = np.einsum("sk,skd->d", draws["gmm/weights"], draws["gmm/mean"]) / draws["gmm/weights"].shape[0]
        return float(np.mean((np.asarray(args[0]) - centre) ** 2))

    x, xt = two_clusters(40, 0), two_clusters(20, 1)
    result = run_comparison(
        "gmm",
        x,
        xt,
        ["map_em", "nuts"],
        cavi_steps=5,
        nuts_max_size=10,
        task_metric=mean_square,
        task_metric_name="mse",
    )
    em, nuts = result.table()
    assert nuts["status"] == "skipped" and "nuts_max_size=10" in nuts["notes"] and math.isnan(nuts["run_s"])
    assert em["status"] == "ok" and "ade" not in em and em["mse"] > 1.0  # two clusters 6 apart, one centre
    assert write_outputs(result, tmp_path)["plot"].exists()


