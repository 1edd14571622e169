"""Flat random draws: value for value the draws of jax.random, for any shape."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navsds.inference import flat_random

SHAPES = [(7,), (10, 4), (3, 5, 2), (2, 1, 3, 4)]


@pytest.mark.parametrize("shape", SHAPES)
def test_normal_and_uniform_are_jax_randoms_own_draws(shape):
    key = jax.random.PRNGKey(11)
    np.testing.assert_array_equal(flat_random.normal(key, shape), jax.random.normal(key, shape))
    np.testing.assert_array_equal(
        flat_random.uniform(key, shape, jnp.float32), jax.random.uniform(key, shape, jnp.float32)
    )


@pytest.mark.parametrize(
    "logits_shape, axis, shape",
    [
        ((5,), -1, (9,)),
        ((4, 3), -1, None),
        ((4, 3), -1, (6, 2, 4)),
        ((3, 4), 0, (5, 4)),
        ((2, 3, 4), 1, None),
        # singleton batch dimensions broadcast, as in the samplers that call it
        ((1, 1, 3, 2), -1, (1, 6, 3)),
        ((1, 1, 4), 2, (1, 7)),
    ],
)
def test_categorical_is_jax_randoms_own_draw(logits_shape, axis, shape):
    logits = jax.random.normal(jax.random.PRNGKey(0), logits_shape)
    key = jax.random.PRNGKey(5)
    ours = flat_random.categorical(key, logits, axis=axis, shape=shape)
    np.testing.assert_array_equal(ours, jax.random.categorical(key, logits, axis=axis, shape=shape))


def test_categorical_frequencies_follow_the_probabilities():
    probs = jnp.array([0.1, 0.6, 0.3])
    draws = flat_random.categorical(jax.random.PRNGKey(2), jnp.log(probs), shape=(20000,))
    np.testing.assert_allclose(np.bincount(np.asarray(draws), minlength=3) / 20000, probs, atol=0.015)


def test_a_shape_that_does_not_end_with_the_batch_shape_is_named():
    with pytest.raises(ValueError, match="batch shape"):
        flat_random.categorical(jax.random.PRNGKey(0), jnp.zeros((4, 3)), shape=(4, 2))
    with pytest.raises(ValueError, match="batch shape"):
        flat_random.categorical(jax.random.PRNGKey(0), jnp.zeros((4, 3)), shape=(3,))
