"""A numpyro model's continuous latent sites: their supports and shapes, and the prior medians that
start every autoguide (collapsed or not) at one point."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
from numpyro import handlers
from numpyro.infer.initialization import init_to_median


def latent_site_shapes(model: Callable[..., Any], args: tuple, discrete: Sequence[str] = ()) -> dict[str, tuple]:
    """The model's continuous latent sample sites: name -> (support, shape), in model order;
    ``discrete`` names the sites to leave out.

    Traced abstractly (``jax.eval_shape``): an eager prior run would compile every primitive of the
    model one by one, seconds of XLA work for a shape."""
    sites: dict[str, tuple] = {}

    def record(key: jax.Array) -> int:
        trace = handlers.trace(handlers.seed(model, key)).get_trace(*args)
        for name, site in trace.items():
            if site["type"] == "sample" and not site["is_observed"] and name not in discrete:
                sites[name] = (site["fn"].support, tuple(jnp.shape(site["value"])))
        return 0

    jax.eval_shape(record, jax.random.PRNGKey(0))
    return sites


def prior_medians(model: Callable[..., Any], args: tuple, discrete: Sequence[str] = ()) -> dict[str, jax.Array]:
    """numpyro's ``init_to_median`` value of every continuous latent site (the default start of an
    autoguide, made explicit so that every SVI guide, collapsed or not, starts at the same point)."""

    def medians(key: jax.Array, model_args: tuple) -> dict[str, jax.Array]:
        trace = handlers.trace(handlers.seed(model, key)).get_trace(*model_args)
        return {
            name: init_to_median(site=dict(site, value=None))
            for name, site in trace.items()
            if site["type"] == "sample" and not site["is_observed"] and name not in discrete
        }

    # jitted: one compilation instead of one per primitive of an eager prior run
    return jax.jit(medians)(jax.random.PRNGKey(0), args)
