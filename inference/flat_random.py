"""Random draws made over one flat axis and reshaped: the same values as ``jax.random``'s, compiled
several times faster.

On CPU, JAX lowers the threefry hash behind every draw to a loop that XLA compiles as one kernel per
distinct shape of random bits, and that kernel compiles ~4x slower for a multi-dimensional shape
than for a flat one (measured: ~0.8 s for a [10, 4] uniform draw against ~0.2 s for [40]; ~1.3 s
against ~0.2 s for the [300, 4, 91, 4] draws of the Laplace-EM benchmark), at the same run time.
The threefry counters are the flat index of each element, so a flat draw reshaped is the very draw
``jax.random`` makes for the shape (the tests check it value for value).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.typing import DTypeLike


def normal(key: jax.Array, shape: tuple[int, ...], dtype: DTypeLike = float) -> jax.Array:
    """``jax.random.normal(key, shape, dtype)``, drawn flat."""
    return jax.random.normal(key, (math.prod(shape),), dtype).reshape(shape)


def uniform(key: jax.Array, shape: tuple[int, ...], dtype: DTypeLike = float) -> jax.Array:
    """``jax.random.uniform(key, shape, dtype)`` on [0, 1), drawn flat."""
    return jax.random.uniform(key, (math.prod(shape),), dtype).reshape(shape)


def categorical(key: jax.Array, logits: jax.Array, axis: int = -1, shape: tuple[int, ...] | None = None) -> jax.Array:
    """``jax.random.categorical(key, logits, axis, shape)`` (with replacement), its Gumbel noise drawn
    flat: int indices of shape ``shape`` (default the batch shape of ``logits``, ``axis`` removed,
    which must broadcast to the trailing dimensions of ``shape``)."""
    logits = jnp.asarray(logits)
    axis = axis % logits.ndim
    batch_shape = logits.shape[:axis] + logits.shape[axis + 1 :]
    shape = batch_shape if shape is None else tuple(shape)
    prefix = len(shape) - len(batch_shape)
    # as jax.random.categorical: the batch shape broadcasts to the trailing dimensions of shape
    if prefix < 0 or any(b not in (1, s) for b, s in zip(batch_shape, shape[prefix:], strict=True)):
        raise ValueError(f"categorical: the batch shape of logits, {batch_shape}, does not broadcast to shape {shape}")
    cat_axis = prefix + axis
    noise_shape = (*shape[:cat_axis], logits.shape[axis], *shape[cat_axis:])
    noise = jax.random.gumbel(key, (math.prod(noise_shape),), logits.dtype).reshape(noise_shape)
    return jnp.argmax(noise + logits.reshape((1,) * prefix + logits.shape), axis=cat_axis)
