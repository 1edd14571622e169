"""Log-space HMM kernels against brute-force enumeration of every path on tiny chains."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.special import logsumexp

from navsds.inference.hmm import expected_potential, forward_backward, forward_filter, sample_posterior


def random_chain(seed, num_states=3, num_steps=5, time_varying=True):
    rng = np.random.default_rng(seed)
    log_init = rng.normal(size=num_states)
    shape = (num_steps - 1, num_states, num_states) if time_varying else (num_states, num_states)
    log_trans = jax.nn.log_softmax(jnp.asarray(rng.normal(size=shape) * 2), axis=-1)
    log_lik = jnp.asarray(rng.normal(size=(num_steps, num_states)) * 3)
    return jnp.asarray(log_init), log_trans, log_lik


def path_scores(log_init, log_trans, log_lik):
    """[K^T] log potential of every path and the paths themselves."""
    num_steps, k = log_lik.shape
    trans = jnp.broadcast_to(log_trans, (num_steps - 1, k, k)) if log_trans.ndim == 2 else log_trans
    paths = np.array(list(itertools.product(range(k), repeat=num_steps)))
    scores = log_init[paths[:, 0]] + log_lik[np.arange(num_steps), paths].sum(1)
    scores = scores + trans[np.arange(num_steps - 1), paths[:, :-1], paths[:, 1:]].sum(1)
    return np.asarray(scores), paths


@pytest.mark.parametrize("time_varying", [True, False])
def test_forward_backward_matches_enumeration(time_varying):
    log_init, log_trans, log_lik = random_chain(0, time_varying=time_varying)
    scores, paths = path_scores(log_init, log_trans, log_lik)
    post = forward_backward(log_init, log_trans, log_lik)
    np.testing.assert_allclose(post.log_normalizer, logsumexp(scores), rtol=1e-12)
    prob = np.exp(scores - logsumexp(scores))
    k, num_steps = log_lik.shape[1], log_lik.shape[0]
    marg = np.zeros((num_steps, k))
    pair = np.zeros((num_steps - 1, k, k))
    for p, path in zip(prob, paths, strict=True):
        marg[np.arange(num_steps), path] += p
        pair[np.arange(num_steps - 1), path[:-1], path[1:]] += p
    np.testing.assert_allclose(post.marginals, marg, atol=1e-12)
    np.testing.assert_allclose(post.pairwise, pair, atol=1e-12)
    # entropy identity: H = log Z - E[potential]
    entropy = -np.sum(prob * np.log(prob))
    e_pot = expected_potential(post.marginals, post.pairwise, log_init, log_trans, log_lik)
    np.testing.assert_allclose(post.log_normalizer - e_pot, entropy, rtol=1e-10)


def test_padding_is_exact():
    log_init, log_trans, log_lik = random_chain(1, num_steps=4)
    pad = 3
    rng = np.random.default_rng(5)
    trans_p = jnp.concatenate([log_trans, jnp.asarray(rng.normal(size=(pad, 3, 3)))], 0)
    lik_p = jnp.concatenate([log_lik, jnp.asarray(rng.normal(size=(pad, 3)) * 10)], 0)
    mask = jnp.arange(7) < 4
    a = forward_backward(log_init, log_trans, log_lik)
    b = forward_backward(log_init, trans_p, lik_p, mask)
    assert float(a.log_normalizer) == pytest.approx(float(b.log_normalizer), rel=1e-14)
    np.testing.assert_allclose(b.marginals[:4], a.marginals, atol=1e-14)
    np.testing.assert_array_equal(b.marginals[4:], 0.0)
    np.testing.assert_allclose(b.pairwise[:3], a.pairwise, atol=1e-14)
    np.testing.assert_array_equal(b.pairwise[3:], 0.0)


def test_long_peaked_chain_does_not_underflow():
    rng = np.random.default_rng(2)
    log_lik = jnp.asarray(rng.normal(size=(2000, 4)) * 50.0)
    log_trans = jax.nn.log_softmax(jnp.asarray(rng.normal(size=(4, 4))), -1)
    log_norm, log_filt = forward_filter(jnp.zeros(4), log_trans, log_lik)
    assert np.isfinite(float(log_norm)) and np.all(np.isfinite(log_filt))


def test_sampler_matches_posterior_marginals():
    log_init, log_trans, log_lik = random_chain(3, num_steps=4)
    post = forward_backward(log_init, log_trans, log_lik)
    keys = jax.random.split(jax.random.PRNGKey(0), 20000)
    z = jax.vmap(lambda k: sample_posterior(k, log_init, log_trans, log_lik))(keys)
    freq = jax.nn.one_hot(z, 3).mean(0)
    # 20000 draws: binomial standard error <= 0.0036
    np.testing.assert_allclose(freq, post.marginals, atol=0.015)
    pair = jnp.mean(jax.nn.one_hot(z[:, :-1], 3)[:, :, :, None] * jax.nn.one_hot(z[:, 1:], 3)[:, :, None, :], 0)
    np.testing.assert_allclose(pair, post.pairwise, atol=0.015)


@pytest.mark.parametrize("spread", [1.0, 60.0])
def test_factored_transitions_give_the_dense_posterior(spread):
    """forward_backward and expected_potential on FactoredTransitions (shared [K, K] + col[t, j] +
    row[t, i], never formed) equal the dense computation, trailing padding included, also with
    logits spread over tens of nats (where a naive exp would lose the small entries)."""
    from navsds.inference.hmm import FactoredTransitions

    rng = np.random.default_rng(7)
    k, t = 4, 9
    trans = FactoredTransitions(
        jnp.asarray(spread * rng.normal(size=(k, k))),
        jnp.asarray(spread * rng.normal(size=(t - 1, k))),
        jnp.asarray(spread * rng.normal(size=(t - 1, k))),
    )
    log_init = jnp.asarray(rng.normal(size=k))
    log_lik = jnp.asarray(3.0 * rng.normal(size=(t, k)))
    for mask in (None, jnp.arange(t) < 6):
        dense = forward_backward(log_init, trans.dense(), log_lik, mask)
        fast = forward_backward(log_init, trans, log_lik, mask)
        for a, b in zip(fast, dense, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
        lik = log_lik if mask is None else jnp.where(mask[:, None], log_lik, 0.0)
        np.testing.assert_allclose(
            expected_potential(fast.marginals, fast.pairwise, log_init, trans, lik),
            expected_potential(dense.marginals, dense.pairwise, log_init, trans.dense(), lik),
            rtol=1e-10,
        )
