"""Comparing inference algorithms on one model and one data set: CAVI, MAP-EM, numpyro SVI with
autoguides and NUTS, every fit scored the same way (:doc:`/evaluation`, "Comparing inference
algorithms"). The public names of its modules are importable from the package.

Deprecated here, kept for one release: ``collapsed_model``, ``enumerated_log_joint`` and
``unscoped_plates`` (now in :mod:`navsds.inference.enumeration`), ``prior_medians``
(:mod:`navsds.inference.latent_sites`) and ``monte_carlo_neg_elbo``
(:mod:`navsds.inference.monte_carlo_elbo`).
"""

from navsds.evaluation.compare.mixture_specs import cgmm_spec, gmm_spec, mixture_ade, mixture_comparison_data
from navsds.evaluation.compare.registry import (
    ALGORITHMS,
    MODEL_MODULES,
    MODELS,
    AlgorithmSpec,
    ModelSpec,
    model_builder,
    register_model,
)
from navsds.evaluation.compare.reports import format_markdown, plot_elbo, write_csv, write_outputs
from navsds.evaluation.compare.results import COLUMNS, AlgorithmResult, ComparisonResult
from navsds.evaluation.compare.runner import run_comparison

# the numpyro utilities that moved to navsds.inference, re-exported for one release
from navsds.inference.enumeration import collapsed_model, enumerated_log_joint, unscoped_plates
from navsds.inference.latent_sites import prior_medians
from navsds.inference.monte_carlo_elbo import monte_carlo_neg_elbo

__all__ = [
    "ALGORITHMS",
    "COLUMNS",
    "MODELS",
    "MODEL_MODULES",
    "AlgorithmResult",
    "AlgorithmSpec",
    "ComparisonResult",
    "ModelSpec",
    "cgmm_spec",
    "collapsed_model",
    "enumerated_log_joint",
    "format_markdown",
    "gmm_spec",
    "mixture_ade",
    "mixture_comparison_data",
    "model_builder",
    "monte_carlo_neg_elbo",
    "plot_elbo",
    "prior_medians",
    "register_model",
    "run_comparison",
    "unscoped_plates",
    "write_csv",
    "write_outputs",
]
