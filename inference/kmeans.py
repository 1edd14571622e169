"""k-means++ seeding and Lloyd iterations in JAX: the initialisation of mixture and switching
models (sklearn's default for GaussianMixture), jit-able, masked, seeded."""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp

from navsds.numerics import flat_random


@partial(jax.jit, static_argnames=("num_clusters",))
def kmeans_plus_plus(key: jax.Array, data: jax.Array, num_clusters: int, mask: jax.Array | None = None) -> jax.Array:
    """[K, D] seeds by greedy k-means++ (as sklearn): the first uniform over the unmasked rows of
    ``data`` [N, D]; each next one the best of ``2 + ln K`` candidates drawn with probability
    proportional to the squared distance to the nearest seed so far, best meaning the one that
    lowers the total squared distance most. The greedy choice avoids the plain draw's occasional
    two seeds in one cluster, which Lloyd's iterations cannot undo."""
    n = data.shape[0]
    trials = 2 + int(math.log(num_clusters))
    w = jnp.ones(n, data.dtype) if mask is None else jnp.asarray(mask, data.dtype)
    keys = flat_random.split(key, num_clusters)
    first = flat_random.choice(keys[0], n, (), p=w / jnp.sum(w))
    centres = jnp.zeros((num_clusters, data.shape[1]), data.dtype).at[0].set(data[first])
    nearest = jnp.sum((data - data[first]) ** 2, axis=1)

    def pick(k, carry):
        centres, nearest = carry
        p = w * nearest
        # all remaining rows coincide with seeds: fall back to uniform so the draw stays defined
        p = jnp.where(jnp.sum(p) > 0, p, w)
        candidates = flat_random.choice(keys[k], n, (trials,), p=p / jnp.sum(p))
        dist = jnp.sum((data[None, :, :] - data[candidates][:, None, :]) ** 2, axis=2)  # [trials, N]
        updated = jnp.minimum(nearest[None, :], dist)
        best = jnp.argmin(jnp.sum(w[None, :] * updated, axis=1))
        return centres.at[k].set(data[candidates[best]]), updated[best]

    centres, _ = jax.lax.fori_loop(1, num_clusters, pick, (centres, nearest))
    return centres


@partial(jax.jit, static_argnames=("num_clusters", "num_iters"))
def kmeans(
    key: jax.Array, data: jax.Array, num_clusters: int, mask: jax.Array | None = None, num_iters: int = 20
) -> tuple[jax.Array, jax.Array]:
    """Lloyd's algorithm from k-means++ seeds.

    Args:
        data: [N, D]. mask: [N] bool, rows to cluster (masked rows get a label but do not move centres).

    Returns:
        centres [K, D] and labels [N] int. An empty cluster keeps its previous centre.
    """
    w = jnp.ones(data.shape[0], data.dtype) if mask is None else jnp.asarray(mask, data.dtype)
    centres = kmeans_plus_plus(key, data, num_clusters, mask)

    def assign(centres):
        d2 = jnp.sum(data**2, 1)[:, None] - 2 * data @ centres.T + jnp.sum(centres**2, 1)[None, :]
        return jnp.argmin(d2, axis=1)

    def step(_, centres):
        onehot = jax.nn.one_hot(assign(centres), num_clusters, dtype=data.dtype) * w[:, None]
        counts = jnp.sum(onehot, 0)
        sums = onehot.T @ data
        return jnp.where(counts[:, None] > 0, sums / jnp.maximum(counts, 1)[:, None], centres)

    centres = jax.lax.fori_loop(0, num_iters, step, centres)
    return centres, assign(centres)
