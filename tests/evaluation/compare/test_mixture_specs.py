"""The trajectory mixtures in the comparison (navsds.evaluation.compare.mixture_specs): the pooled
ADE is exact on a tiny case, the GMM spec's pointwise likelihood is the mixture density, and the
data from scenes are the split futures flattened."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from navsds.datasets.synthetic import generate_scenes
from navsds.evaluation.compare import gmm_spec, mixture_ade, mixture_comparison_data


def test_mixture_ade_by_hand_for_shared_and_per_agent_mixtures():
    # S = 2 draws, K = 2 components, H = 2 steps of 2-D positions, N = 2 agents
    rng = np.random.default_rng(0)
    log_w = np.log(np.array([[0.25, 0.75], [0.5, 0.5]]))  # [S, K]
    means = rng.normal(size=(2, 2, 4))  # [S, K, H * 2]
    truth = rng.normal(size=(2, 4))  # [N, H * 2]
    expected = np.mean(
        [
            np.exp(log_w[s, k]) * np.linalg.norm(means[s, k].reshape(2, 2)[h] - truth[n].reshape(2, 2)[h])
            for s in range(2)
            for n in range(2)
            for h in range(2)
            for k in range(2)
        ]
    ) * 2  # the mean over (s, n, h) of a sum over k
    assert mixture_ade(log_w, means, truth) == pytest.approx(expected, rel=1e-12)
    # per agent: the same mixture for every agent gives the same number
    per_agent = (np.repeat(log_w[:, None], 2, 1), np.repeat(means[:, None], 2, 1))
    assert mixture_ade(*per_agent, truth) == pytest.approx(expected, rel=1e-12)
    # velocities after the positions of each step (step_dim 4) are not part of the displacement
    with_velocity = np.concatenate([means.reshape(2, 2, 2, 2), np.full((2, 2, 2, 2), 9.0)], -1).reshape(2, 2, 8)
    truth_v = np.concatenate([truth.reshape(2, 2, 2), np.zeros((2, 2, 2))], -1).reshape(2, 8)
    assert mixture_ade(log_w, with_velocity, truth_v, step_dim=4) == pytest.approx(expected, rel=1e-12)
    with pytest.raises(ValueError, match="step_dim"):
        mixture_ade(log_w, means, truth[:, :3])


def test_the_gmm_specs_pointwise_likelihood_is_the_mixture_density():
    x = jnp.asarray(np.random.default_rng(1).normal(size=(5, 2)))
    spec = gmm_spec(x, num_components=2, covariance="diag")
    values = {"gmm/weights": jnp.array([0.3, 0.7]), "gmm/mean": jnp.array([[0.0, 1.0], [-1.0, 0.5]]),
              "gmm/precision": jnp.array([[1.0, 4.0], [0.25, 1.0]])}
    got = np.asarray(spec.pointwise_log_likelihood(values, (x,)))
    sd = 1.0 / np.sqrt(np.asarray(values["gmm/precision"]))
    dens = [
        sum(float(values["gmm/weights"][k]) * np.prod(norm.pdf(np.asarray(x[n]), np.asarray(values["gmm/mean"][k]),
                                                                 sd[k])) for k in range(2))
        for n in range(5)
    ]
    np.testing.assert_allclose(got, np.log(dens), rtol=1e-10)
    assert spec.task_metric_name == "ade" and spec.size == 5 * 2 * 2 and spec.enum_elbo
    # K = 1: TraceEnum_ELBO mis-shapes a size-1 plate (numpyro #1448), so SVI takes the collapsed model
    assert not gmm_spec(x, num_components=1).enum_elbo
    assert math.isfinite(spec.task_metric({k: v[None] for k, v in values.items()}, (x,)))


def test_mixture_comparison_data_flattens_the_split_futures_of_scenes():
    scenes = generate_scenes(3, 0)
    train, test, options = mixture_comparison_data(scenes, seed=0, agent_type="pedestrian", step_stride=10)
    # 90 future positions at every 10th step: 9 positions, 18 numbers per agent
    assert train.shape[1] == test.shape[1] == 18 and train.shape[0] > test.shape[0] > 0
    assert options == {"num_components": 3, "covariance": "diag"}
    (features, futures), (test_features, cgmm_test), _ = mixture_comparison_data(
        scenes, seed=0, agent_type="pedestrian", model="cgmm"
    )
    np.testing.assert_array_equal(futures, train)
    np.testing.assert_array_equal(cgmm_test, test)
    assert features.shape[0] == train.shape[0] and test_features.shape[0] == test.shape[0]
    np.testing.assert_allclose(np.mean(np.asarray(features), 0), 0.0, atol=1e-9)  # standardised on train
    with pytest.raises(ValueError, match="step_stride"):
        mixture_comparison_data(scenes, step_stride=0)
    with pytest.raises(ValueError, match="model must be"):
        mixture_comparison_data(scenes, model="rslds")
