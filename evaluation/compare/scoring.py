"""Scoring every fit of the comparison the same way: numpyro's Monte Carlo -ELBO, the
importance-sampled evidence with its PSIS k-hat, held-out log likelihood, PSIS-LOO, arviz r-hat
and ESS, and the model's task metric (each defined in :doc:`/evaluation`)."""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from scipy.special import logsumexp

from navsds.evaluation.compare.fitting import Fit, PointFit, VariationalFit
from navsds.evaluation.compare.registry import ModelSpec
from navsds.evaluation.compare.results import AlgorithmResult
from navsds.inference.enumeration import enumerated_log_joint
from navsds.inference.latent_sites import latent_site_shapes
from navsds.inference.mcmc import ChainDraws, draws_to_arviz, flatten_chains
from navsds.inference.monte_carlo_elbo import guide_draws, monte_carlo_neg_elbo

# isort: split
# arviz after numpyro (see navsds.inference.mcmc)
import arviz as az


class Scorer:
    """The jitted scoring functions of one spec, built once so every algorithm reuses their
    compilations (draws of equal shape hit the cache).

    Attributes:
        names: the continuous latent sites, in model order.
        pointwise: ``(draws {site: [S, ...]}, args) -> [S, N]`` log p(item_n | θ_s).
        log_joint: ``(draws, args) -> [S]`` log p(data, θ_s), discrete sites summed out.
    """

    def __init__(self, spec: ModelSpec) -> None:
        self.names = list(latent_site_shapes(spec.model, spec.train_args, spec.discrete_sites))
        log_joint = enumerated_log_joint(spec.model, spec.max_plate_nesting)
        self.pointwise = jax.jit(jax.vmap(spec.pointwise_log_likelihood, in_axes=(0, None)))
        self.log_joint = jax.jit(jax.vmap(log_joint, in_axes=(0, None)))


def psis_or_note(res: AlgorithmResult, what: str, compute: Callable[[], Any]) -> Any:
    """``compute()`` (an arviz PSIS computation), or None with a note where arviz refuses the
    weights: a piecewise-constant log-likelihood (the slot model's, through a visibility indicator)
    ties the tail values, and arviz fits no Pareto tail to them ("All tail values are the same")."""
    try:
        return compute()
    except ValueError as exc:
        res.notes.append(f"no {what}: arviz PSIS refused the weights ({exc})")
        return None


def score(
    spec: ModelSpec,
    scorer: Scorer,
    fit: Fit,
    num_draws: int,
    num_elbo_particles: int,
    key: jax.Array,
    res: AlgorithmResult,
) -> None:
    """Every score of ``fit`` into ``res.scores`` (and its draws and DataTree into ``res``), with
    the reasons for missing ones in ``res.notes``. ``num_draws``: draws from a variational
    posterior; ``num_elbo_particles``: one-particle estimates in the Monte Carlo -ELBO."""
    draw_key, elbo_key = jax.random.split(key)
    args = spec.train_args
    log_q = None
    if isinstance(fit, PointFit):
        flat = {k: jnp.asarray(np.asarray(v)[None]) for k, v in fit.values.items()}
        res.scores["neg_elbo_mc"] = -float(scorer.log_joint(flat, args)[0])
        res.scores["neg_elbo_mc_se"] = 0.0
        res.notes.append("point estimate: neg_elbo_mc is -log p(data, θ̂), no entropy term; no k-hat or LOO")
    elif isinstance(fit, ChainDraws):
        flat = flatten_chains(fit.samples)
        res.notes.append("MCMC: no variational objective; draws are not importance samples (no k-hat)")
    else:
        flat, log_q = guide_draws(fit.draw_guide, args, draw_key, num_draws, scorer.names)
        mean, se = monte_carlo_neg_elbo(
            fit.elbo_model, fit.elbo_guide, args, elbo_key, num_elbo_particles, fit.elbo, fit.params
        )
        res.scores["neg_elbo_mc"], res.scores["neg_elbo_mc_se"] = mean, se
    num = next(iter(flat.values())).shape[0]
    res.scores["num_draws"] = float(num)
    res.draws = {k: np.asarray(v) for k, v in flat.items()}
    _score_heldout(spec, scorer, fit, flat, res)
    if isinstance(fit, PointFit):
        return
    ll_train = np.asarray(scorer.pointwise(flat, args))  # [S, N]
    if isinstance(fit, ChainDraws):
        _score_chains(fit, ll_train, res)
    else:
        _score_importance(scorer, flat, np.asarray(log_q), ll_train, args, res)


def _score_heldout(spec: ModelSpec, scorer: Scorer, fit: Fit, flat: dict[str, jax.Array], res: AlgorithmResult) -> None:
    """``heldout_ll`` and the task metric (the CAVI guide's own where the spec has one)."""
    args, test = spec.train_args, spec.test_args
    if test is not None:
        ll_test = np.asarray(scorer.pointwise(flat, test))  # [S, M]
        res.scores["heldout_ll"] = float(np.mean(logsumexp(ll_test, 0) - math.log(ll_test.shape[0])))
    if test is not None or spec.task_metric_without_test:
        cavi_state = fit.cavi_state if isinstance(fit, PointFit | VariationalFit) else None
        if cavi_state is not None and spec.guide_task_metric is not None:
            res.scores["task_metric"] = float(spec.guide_task_metric(cavi_state, args, test))
        elif spec.task_metric is not None:
            res.scores["task_metric"] = float(spec.task_metric(flat, test))
        else:
            res.notes.append("no task metric for this model")
    if test is None:
        res.notes.append(
            "no held-out data: no heldout_ll" + ("" if spec.task_metric_without_test else " or task metric")
        )


def _score_chains(fit: ChainDraws, ll_train: np.ndarray, res: AlgorithmResult) -> None:
    """r-hat, bulk ESS and PSIS-LOO of MCMC draws."""
    ll = ll_train.reshape(fit.num_chains, -1, ll_train.shape[-1])
    dt = draws_to_arviz(fit.samples, {"obs": ll}, {"diverging": fit.diverging})
    with warnings.catch_warnings():
        # a constant site (the weights of K = 1) has no r-hat or ESS: NaN, left out of the extremes;
        # LOO's k-hats are reported, so arviz's warning about them adds nothing
        warnings.simplefilter("ignore", RuntimeWarning)
        warnings.simplefilter("ignore", UserWarning)
        rhat, ess = az.rhat(dt), az.ess(dt, method="bulk")
        rhat = np.concatenate([np.ravel(rhat[v].values) for v in rhat.data_vars])
        ess = np.concatenate([np.ravel(ess[v].values) for v in ess.data_vars])
        loo = psis_or_note(res, "elpd_loo", lambda: az.loo(dt, var_name="obs"))
    res.scores["rhat_max"] = float(np.nanmax(rhat)) if np.isfinite(rhat).any() else float("nan")
    res.scores["ess_bulk_min"] = float(np.nanmin(ess)) if np.isfinite(ess).any() else float("nan")
    if loo is not None:
        res.scores["elpd_loo"] = float(loo.elpd)
        res.scores["loo_khat_max"] = float(np.max(loo.pareto_k.values))
    divergences = int(fit.diverging.sum())
    if divergences:
        res.notes.append(f"{divergences} divergent transitions")
    res.arviz = dt


def _score_importance(
    scorer: Scorer,
    flat: dict[str, jax.Array],
    log_q: np.ndarray,
    ll_train: np.ndarray,
    args: tuple,
    res: AlgorithmResult,
) -> None:
    """The importance-sampled evidence, its PSIS k-hat and the approximate-posterior PSIS-LOO of
    draws from a variational posterior."""
    log_p = np.asarray(scorer.log_joint(flat, args))
    lw = log_p - log_q
    dt = draws_to_arviz(
        {k: np.asarray(v)[None] for k, v in flat.items()},
        {"obs": ll_train[None]},
        {"log_weight": lw[None], "log_p": log_p[None], "log_q": log_q[None]},
    )
    finite = np.isfinite(lw)
    if not finite.all():
        res.notes.append(f"{int((~finite).sum())} draws with non-finite importance weight")
    with np.errstate(all="ignore"), warnings.catch_warnings():
        # near-constant weights (q = the posterior, e.g. CAVI on a conjugate model) make the Pareto
        # fit divide by ~0: the warning is noise, and a NaN k-hat is explained in the notes below
        warnings.simplefilter("ignore", RuntimeWarning)
        psis = psis_or_note(
            res, "psis_khat", lambda: dt.sample_stats["log_weight"].azstats.psislw(dim=["chain", "draw"])
        )
    res.scores["psis_khat"] = float("nan") if psis is None else float(psis[1])
    if not np.isfinite(res.scores["psis_khat"]) and np.ptp(lw[finite]) < 1e-6 * max(1.0, np.abs(lw).max()):
        res.notes.append("importance weights constant: q is the exact posterior, k-hat undefined")
    res.scores["log_evidence_is"] = float(logsumexp(lw) - math.log(lw.size))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loo = psis_or_note(
            res,
            "elpd_loo",
            lambda: az.loo_approximate_posterior(dt, log_p=log_p, log_q=log_q, var_name="obs"),
        )
    if loo is not None:
        res.scores["elpd_loo"] = float(loo.elpd)
        res.scores["loo_khat_max"] = float(np.max(np.asarray(loo.pareto_k)))
    res.notes.append("VI: no r-hat/ESS (independent draws from q)")
    res.arviz = dt
