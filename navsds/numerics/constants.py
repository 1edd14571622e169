"""Constants of the log-space arithmetic, defined once for every package."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

#: log(2 pi), the Gaussian normaliser's constant.
LOG_2PI = math.log(2.0 * math.pi)

#: Log weight standing in for log 0: finite, so that logsumexp and numpyro's validation stay clean,
#: and exp() of it is exactly 0 in float32 and float64.
IMPOSSIBLE = -1e30


def is_possible(log_weight: jax.Array) -> jax.Array:
    """[...] bool: ``log_weight`` is a real log weight, not the :data:`IMPOSSIBLE` marker of padding
    (a slot without a region, a cut component). Anything above a tenth of the marker counts: no
    log probability a model computes comes near it."""
    return jnp.asarray(log_weight) > 0.1 * IMPOSSIBLE
