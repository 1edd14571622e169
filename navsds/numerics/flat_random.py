"""Random draws made over one flat axis and reshaped: the same values as ``jax.random``'s, compiled
several times faster.

Why: on CPU, XLA compiles the threefry hash behind every draw as one kernel per distinct shape of
random bits, and a multi-dimensional shape compiles several times slower than a flat one, at the
same run time (figures in ``bench/README.md``). The threefry counters are the flat index of each
element, so a flat draw reshaped is the very draw ``jax.random`` makes for the shape (tested value
for value). Small draws (key splits, a few uniforms) are made at one common size, ``SMALL_DRAW``, and
cut: with JAX's default partitionable threefry a draw's i-th value does not depend on its size, so
every small draw in a program is one loop compiled once. With another PRNG, draws keep their size.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax.typing import DTypeLike

SMALL_DRAW = 32  # the common size of small draws (see the module docstring)


def _draw_size(key: jax.Array, count: int) -> int:
    """How many values to draw for ``count``: ``SMALL_DRAW`` for a small draw when a prefix of a
    larger draw is the smaller draw itself (partitionable threefry), else ``count``."""
    if count > SMALL_DRAW or not jax.config.jax_threefry_partitionable:
        return count
    return SMALL_DRAW if str(jax.random.key_impl(key)) == "threefry2x32" else count


def split(key: jax.Array, num: int = 2) -> jax.Array:
    """``jax.random.split(key, num)``, small splits made at the common size."""
    return jax.random.split(key, _draw_size(key, num))[:num]


def normal(key: jax.Array, shape: tuple[int, ...], dtype: DTypeLike = float) -> jax.Array:
    """``jax.random.normal(key, shape, dtype)``, drawn flat."""
    count = math.prod(shape)
    return jax.random.normal(key, (_draw_size(key, count),), dtype)[:count].reshape(shape)


def uniform(key: jax.Array, shape: tuple[int, ...], dtype: DTypeLike = float) -> jax.Array:
    """``jax.random.uniform(key, shape, dtype)`` on [0, 1), drawn flat."""
    count = math.prod(shape)
    return jax.random.uniform(key, (_draw_size(key, count),), dtype)[:count].reshape(shape)


def choice(key: jax.Array, n: int, shape: tuple[int, ...], p: jax.Array) -> jax.Array:
    """``jax.random.choice(key, n, shape, replace=True, p=p)``: int indices into ``p`` [n] (weights,
    normalised or not) of shape ``shape``, by inverting the cumulative weights at a flat uniform
    draw, as JAX does."""
    p = jnp.asarray(p)
    if p.shape != (n,):
        raise ValueError(f"choice: p must have shape ({n},), got {p.shape}")
    cumulative = jnp.cumsum(p)
    r = cumulative[-1] * (1 - uniform(key, tuple(shape), cumulative.dtype))
    return jnp.searchsorted(cumulative, r).astype(int)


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
