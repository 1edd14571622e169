"""numpyro's Monte Carlo -ELBO of a fitted guide against a model, and draws from the guide with
their log q: one yardstick for CAVI states (``guide.bind(state)``) and SVI guides alike."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np
from numpyro import handlers
from numpyro.infer import Trace_ELBO
from numpyro.infer.util import log_density


def guide_draws(
    guide: Callable[..., Any], args: tuple, rng_key: jax.Array, num: int, names: Sequence[str]
) -> tuple[dict[str, jax.Array], jax.Array]:
    """``num`` draws of the sites ``names`` from a numpyro guide ({site: [num, ...]}) and log q of
    each draw ([num]): the sum of the guide's sample-site log densities, as Trace_ELBO scores the
    guide (so the constrained-space Jacobians of autoguides are in)."""

    def one(k: jax.Array) -> tuple[dict[str, jax.Array], jax.Array]:
        log_q, trace = log_density(handlers.seed(guide, k), args, {}, {})
        return {n: trace[n]["value"] for n in names}, log_q

    return jax.jit(jax.vmap(one))(jax.random.split(rng_key, num))


def _one_particle_losses(
    elbo: Any, model: Callable[..., Any], guide: Callable[..., Any], params: dict, args: tuple, key: jax.Array, num: int
) -> jax.Array:
    """[num] one-particle numpyro losses (-ELBO estimates) of ``guide`` with ``params``."""

    def one(k: jax.Array) -> jax.Array:
        return elbo.loss(k, params, model, guide, *args)

    keys = jax.random.split(key, num)
    return jax.jit(lambda ks: jax.lax.map(one, ks, batch_size=min(num, 100)))(keys)


def monte_carlo_neg_elbo(
    model: Callable[..., Any],
    guide: Callable[..., Any],
    args: tuple,
    rng_key: jax.Array,
    num_particles: int = 1000,
    elbo: Any = None,
    params: dict | None = None,
) -> tuple[float, float]:
    """numpyro's Monte Carlo -ELBO of ``guide`` (with ``params``) against ``model``, and its
    standard error, from ``num_particles`` one-particle estimates (nats); ``elbo`` defaults to
    ``Trace_ELBO`` (what a CAVI guide's ``bind(state)`` is scored with)."""
    if not (isinstance(num_particles, int | np.integer) and num_particles >= 1):
        raise ValueError(f"num_particles must be a positive integer, got {num_particles!r}")
    losses = np.asarray(
        _one_particle_losses(
            Trace_ELBO() if elbo is None else elbo, model, guide, params or {}, args, rng_key, num_particles
        )
    )
    return float(losses.mean()), float(losses.std() / math.sqrt(losses.size))
