"""NUTS on a numpyro model, discrete sites summed out by enumeration, and its draws as arrays or as
an arviz DataTree."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.infer import MCMC, NUTS
from numpyro.infer.initialization import init_to_median, init_to_value

from navsds.inference.enumeration import unscoped_plates

# isort: split
# arviz after numpyro: arviz_base registers numpyro as a lazy module (lazy_loader), and a numpyro
# first imported after that lacks numpyro.distributions.distribution, so numpyro.factor fails
import arviz as az


class ChainDraws(NamedTuple):
    """Posterior draws of a run of chains.

    Attributes:
        samples: site -> [C, S, ...] (C chains, S kept draws each), constrained values.
        diverging: [C, S] bool, the divergent transitions.
    """

    samples: dict[str, np.ndarray]
    diverging: np.ndarray

    @property
    def num_chains(self) -> int:
        return self.diverging.shape[0]


def run_nuts(
    model: Callable[..., Any],
    args: tuple,
    rng_key: jax.Array,
    *,
    num_warmup: int = 500,
    num_samples: int = 500,
    num_chains: int = 2,
    thinning: int = 1,
    max_tree_depth: int = 10,
    init_values: Mapping[str, jax.Array] | None = None,
    enumerated: bool = False,
    chain_method: str = "sequential",
) -> ChainDraws:
    """NUTS draws of ``model(*args)``.

    Args:
        num_warmup, num_samples, num_chains, max_tree_depth: per chain, as numpyro's.
        thinning: keep every ``thinning``-th draw (``num_samples // thinning`` per chain).
        init_values: site -> value where every chain starts (a shared start keeps the chains on one
            labelling of a mixture's components, so r-hat measures mixing, not label switching);
            None: the prior medians.
        enumerated: the model has enumerated discrete sites, summed out by numpyro's funsor
            enumeration (its plates unscoped, :func:`~navsds.inference.enumeration.unscoped_plates`).
        chain_method: numpyro's ("sequential", "parallel" or "vectorized").

    Raises:
        ValueError: a setting out of range.
    """
    for name, value, least in (
        ("num_warmup", num_warmup, 0),
        ("num_samples", num_samples, 1),
        ("num_chains", num_chains, 1),
        ("thinning", thinning, 1),
        ("max_tree_depth", max_tree_depth, 1),
    ):
        if not (isinstance(value, int | np.integer) and value >= least):
            raise ValueError(f"{name} must be an integer >= {least}, got {value!r}")
    strategy = init_to_median if init_values is None else init_to_value(values=dict(init_values))
    kernel = NUTS(unscoped_plates(model) if enumerated else model, max_tree_depth=max_tree_depth,
                  init_strategy=strategy)
    mcmc = MCMC(
        kernel,
        num_warmup=num_warmup,
        num_samples=num_samples,
        num_chains=num_chains,
        thinning=thinning,
        chain_method=chain_method,
        progress_bar=False,
    )
    mcmc.run(rng_key, *args, extra_fields=("diverging",))
    samples = jax.block_until_ready(mcmc.get_samples(group_by_chain=True))
    diverging = np.asarray(mcmc.get_extra_fields(group_by_chain=True)["diverging"]).reshape(num_chains, -1)
    return ChainDraws({k: np.asarray(v) for k, v in samples.items()}, diverging)


def flatten_chains(samples: Mapping[str, np.ndarray]) -> dict[str, jax.Array]:
    """site -> [C * S, ...]: the chains of :attr:`ChainDraws.samples` pooled."""
    return {k: jnp.asarray(v.reshape(-1, *v.shape[2:])) for k, v in samples.items()}


def arviz_name(site: str) -> str:
    """The site's name in a DataTree: "/" separates groups there, so ``gmm/mean`` becomes ``gmm.mean``."""
    return site.replace("/", ".")


def draws_to_arviz(
    posterior: Mapping[str, np.ndarray],
    log_likelihood: Mapping[str, np.ndarray] | None = None,
    sample_stats: Mapping[str, np.ndarray] | None = None,
) -> Any:
    """An arviz DataTree of draws, every array [C, S, ...] (chains, draws): ``posterior`` by site name,
    ``log_likelihood`` and ``sample_stats`` by variable name.

    ``az.from_dict`` rather than ``az.from_numpyro``: the scoped site names hold the DataTree path
    separator, which from_numpyro passes through and xarray rejects (:func:`arviz_name`)."""
    data: dict[str, dict[str, np.ndarray]] = {"posterior": {arviz_name(k): np.asarray(v) for k, v in posterior.items()}}
    if log_likelihood is not None:
        data["log_likelihood"] = {k: np.asarray(v) for k, v in log_likelihood.items()}
    if sample_stats is not None:
        data["sample_stats"] = {k: np.asarray(v) for k, v in sample_stats.items()}
    return az.from_dict(data)
