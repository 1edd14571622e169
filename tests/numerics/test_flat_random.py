"""Flat random draws: value for value the draws of jax.random, for any shape."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navsds.numerics import flat_random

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


SMALL_AND_LARGE = [1, 2, 3, 10, flat_random.SMALL_DRAW, flat_random.SMALL_DRAW + 1, 100]


@pytest.mark.parametrize("num", SMALL_AND_LARGE)
def test_split_is_jax_randoms_own_split(num):
    key = jax.random.PRNGKey(7)
    np.testing.assert_array_equal(flat_random.split(key, num), jax.random.split(key, num))


@pytest.mark.parametrize("shape", [(), (1,), (4,), (3, 5, 2), (flat_random.SMALL_DRAW + 1,)])
def test_small_draws_are_jax_randoms_own_draws(shape):
    key = jax.random.PRNGKey(3)
    np.testing.assert_array_equal(flat_random.uniform(key, shape), jax.random.uniform(key, shape))
    np.testing.assert_array_equal(flat_random.normal(key, shape), jax.random.normal(key, shape))


@pytest.mark.parametrize("shape", [(), (4,), (2, 3), (50,)])
def test_choice_is_jax_randoms_own_weighted_choice(shape):
    p = jnp.array([0.05, 0.4, 0.0, 0.25, 0.3])
    key = jax.random.PRNGKey(9)
    ours = flat_random.choice(key, 5, shape, p)
    np.testing.assert_array_equal(ours, jax.random.choice(key, 5, shape, p=p))
    assert ours.shape == shape and not np.any(np.asarray(ours) == 2)  # a zero weight is never drawn


def test_choice_names_weights_of_the_wrong_shape():
    with pytest.raises(ValueError, match="p must have shape"):
        flat_random.choice(jax.random.PRNGKey(0), 4, (2,), jnp.ones(5))


def test_small_draws_made_in_one_program_share_one_size():
    # the point of the common size: every small split or draw hashes SMALL_DRAW counters, so a
    # program holds one size of threefry loop, not one per size asked for
    def draws(key):
        a = flat_random.split(key, 10)
        return flat_random.split(a[1], 3), flat_random.uniform(a[2], (4,)), flat_random.choice(a[3], 5, (), jnp.ones(5))

    hlo = jax.jit(draws).lower(jax.random.PRNGKey(0)).as_text()
    sizes = re.findall(r"call @_(?:threefry_split|uniform)\(.*\) -> tensor<(\d+)x", hlo)
    assert len(sizes) == 4 and set(sizes) == {str(flat_random.SMALL_DRAW)}, sizes


@pytest.mark.parametrize("partitionable", [False, True])
def test_the_draws_are_jax_randoms_own_under_either_threefry_mode(partitionable):
    # the legacy mode's draws of different sizes do not share a prefix: they are made at their own size
    key = jax.random.PRNGKey(5)
    with jax.threefry_partitionable(partitionable):
        np.testing.assert_array_equal(flat_random.split(key, 3), jax.random.split(key, 3))
        np.testing.assert_array_equal(flat_random.uniform(key, (4,)), jax.random.uniform(key, (4,)))
        np.testing.assert_array_equal(flat_random.normal(key, (2, 3)), jax.random.normal(key, (2, 3)))


def test_another_prng_draws_at_its_own_size():
    key = jax.random.key(5, impl="rbg")
    np.testing.assert_array_equal(
        jax.random.key_data(flat_random.split(key, 3)), jax.random.key_data(jax.random.split(key, 3))
    )
    np.testing.assert_array_equal(flat_random.uniform(key, (4,)), jax.random.uniform(key, (4,)))
