"""The point parameters of an SLDS (:class:`SLDSParams`): the common currency of its parts, its
E-steps and its forecasts, so that every linear-Gaussian part works with all of them."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpyro
from numpyro import handlers

from navsds.numerics import small_linalg


class SLDSParams(NamedTuple):
    """Point parameters of an SLDS (K states, D latent dims, N outputs).

    Attributes:
        log_init: [K] log pi0 (normalised).
        trans_logits: [K, K] stationary transitions: log P (rows normalised); recurrent: the z_{t-1}
            logits log_P (unnormalised); recurrent-only: zeros (unused).
        R: [K, D] recurrence weights on x_{t-1} (zeros for stationary transitions).
        r: [K] recurrence biases (zeros for stationary transitions).
        init_mean: [K, D]. init_cov: [K, D, D].
        A: [K, D, D]. b: [K, D]. Q: [K, D, D] dynamics noise covariance.
        C: [N, D]. d: [N]. obs_var: [N] diagonal emission noise variance (the observed-state
            variant carries C = I, d = 0, obs_var = 1, unused).
        W: [K, M] input weights of input-driven transitions, or None (no inputs; the default, so
            that models without inputs carry nothing for them).
    """

    log_init: jax.Array
    trans_logits: jax.Array
    R: jax.Array
    r: jax.Array
    init_mean: jax.Array
    init_cov: jax.Array
    A: jax.Array
    b: jax.Array
    Q: jax.Array
    C: jax.Array
    d: jax.Array
    obs_var: jax.Array
    W: jax.Array | None = None


def spd_inverse(a: jax.Array) -> jax.Array:
    """[..., D, D] inverse of symmetric positive-definite ``a`` from its Cholesky factor: a fraction
    of the compiled kernels of ``jnp.linalg.inv``'s pivoted LU, and exactly symmetric
    (:func:`~navsds.numerics.small_linalg.cholesky_inverse`: in float32 an asymmetric inverse had put
    a fitted precision outside its site's support, and the log prior at -inf)."""
    return small_linalg.cholesky_inverse(jnp.linalg.cholesky(a))


def outer(a: jax.Array, b: jax.Array) -> jax.Array:
    """[..., D, E] the outer products of ``a`` [..., D] and ``b`` [..., E]."""
    return a[..., :, None] * b[..., None, :]


def log_density_at(fn: Callable[..., Any], values: Mapping[str, jax.Array], *args: Any) -> tuple[Any, jax.Array]:
    """(what ``fn(*args)`` returns, the sum of its sample sites' log densities) with every sample
    site of ``fn`` at ``values`` (site name -> value): a part's prior at point parameters.

    Without numpyro's argument validation: the hyperparameters were checked when the parts were
    built, and the checks run eagerly, op by op, at every trace (the substituted values are tracers
    under jit anyway)."""
    with numpyro.validation_enabled(False), handlers.trace() as tr:
        out = handlers.substitute(handlers.seed(fn, 0), data=dict(values))(*args)
    return out, sum(jnp.sum(s["fn"].log_prob(s["value"])) for s in tr.values() if s["type"] == "sample")


__all__ = ["SLDSParams", "log_density_at", "outer", "spd_inverse"]
