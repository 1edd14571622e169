"""The conditional GMM (cGMM): it is its base GMM at zero weights, it learns an intent probability
that depends on the initial state (right sign, right size, better held-out likelihood), its
predictive is per agent, and bad input is a clear error. (Its features: tests/datasets/test_pose_features.py.)"""

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest
from numpyro import handlers
from numpyro.infer import TraceEnum_ELBO

from navsds.datasets.pose_features import ego_frames, initial_state_features
from navsds.datasets.selection import egocentric_selection, select_trajectories, train_test_split
from navsds.datasets.synthetic import generate_scenes
from navsds.inference.cavi import CAVI
from navsds.inference.guides.conditional_gmm import fit_svi, sample_weights
from navsds.inference.guides.gmm import GMMGuide
from navsds.models.conditional import (
    ConditionalGMM,
    LinearWeights,
    standardise,
)
from navsds.models.mixtures import (
    GMM,
    MixtureParams,
    empirical_prior,
    flatten_future,
    mixture_log_likelihood,
    step_mixture,
)
from navsds.models.trajectory_mixture import mixture_log_prob

#: True logistic slope of the turn probability in the intent feature: P(turn | f) = sigmoid(SLOPE f).
SLOPE = 2.0
STEPS, DT = 20, 0.25


def turning_vehicles(n, seed):
    """Vehicles that go straight or turn left (yaw rate 0.4 rad/s up to a quarter circle), with
    P(turn) = sigmoid(SLOPE * f), f ~ N(0, 1) an initial-state feature; speed ~ U(5, 12) m/s scales
    the path but not the intent. Futures: [n, STEPS * 2] positions in the agent's frame with 0.3 m
    noise. Returns (raw features [n, 2] = (f, speed), futures, turn [n] bool, P(turn) [n])."""
    rng = np.random.default_rng(seed)
    f = rng.normal(size=n)
    speed = rng.uniform(5.0, 12.0, n)
    p_turn = 1.0 / (1.0 + np.exp(-SLOPE * f))
    turn = rng.random(n) < p_turn
    heading = np.minimum(np.where(turn, 0.4, 0.0)[:, None] * np.arange(STEPS) * DT, np.pi / 2)
    velocity = speed[:, None, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
    positions = np.cumsum(velocity * DT, axis=1) + rng.normal(0.0, 0.3, (n, STEPS, 2))
    return np.column_stack([f, speed]), jnp.asarray(positions.reshape(n, -1)), turn, p_turn


def fit_base(x, k, covariance="diag", steps=100, covariance_fraction=None):
    gmm = GMM(empirical_prior(x, k, covariance, covariance_fraction=covariance_fraction), covariance)
    guide = GMMGuide(gmm)
    state = CAVI(gmm, guide).run(jax.random.PRNGKey(0), steps, x, num_restarts=2, progress_bar=False).state
    return guide.mixture_params(state)


@pytest.fixture(scope="module")
def turning():
    """Train / test sets of :func:`turning_vehicles`, the fitted 2-component diagonal GMM, and the
    cGMM fitted by MAP (AutoDelta) on standardised (f, speed)."""
    raw_train, x_train, _, _ = turning_vehicles(300, seed=0)
    raw_test, x_test, _, p_test = turning_vehicles(300, seed=1)
    z_train, scaling = standardise(raw_train)
    z_test, _ = standardise(raw_test, scaling)
    base = fit_base(x_train, 2)
    model = ConditionalGMM(base, num_features=2)
    fit = fit_svi(model, jnp.asarray(z_train), x_train, num_steps=1500, learning_rate=2e-2)
    # the turning component is the one whose mean path ends furthest to the left (+y)
    turn_k = int(jnp.argmax(base.means[:, -1]))
    return dict(base=base, model=model, fit=fit, z_train=jnp.asarray(z_train), x_train=x_train,
                z_test=jnp.asarray(z_test), x_test=x_test, p_test=p_test, turn_k=turn_k, scaling=scaling)


def random_base(k, d, seed=0):
    rng = np.random.default_rng(seed)
    return MixtureParams(jnp.asarray(np.log(rng.dirichlet(np.ones(k)))), jnp.asarray(rng.normal(0, 5, (k, d))),
                         jnp.asarray(rng.uniform(0.5, 2.0, (k, d))))


def delta_guide(model, weights):
    """A guide pinning the linear layers at ``weights`` (Delta, log q = 0)."""

    def guide(*args, **kwargs):
        for name, value in model.site_values(weights).items():
            numpyro.sample(name, dist.Delta(value, event_dim=value.ndim))

    return guide


def model_log_joint(model, weights, *args):
    """log p(data, weights) of the numpyro model with the components summed out (-TraceEnum_ELBO of
    a guide pinned at ``weights``)."""
    return -TraceEnum_ELBO(max_plate_nesting=1).loss(jax.random.PRNGKey(0), {}, model, delta_guide(model, weights),
                                                     *args)


def normal_log_prior(weights, scale):
    leaves = jnp.concatenate([jnp.ravel(w) for w in weights])
    return float(jnp.sum(-0.5 * (leaves / scale) ** 2 - 0.5 * jnp.log(2 * jnp.pi) - jnp.log(scale)))


def test_zero_weights_are_the_base_gmm_exactly():
    n, f, k, d = 40, 4, 3, 6
    base = random_base(k, d)
    rng = np.random.default_rng(1)
    features, x = jnp.asarray(rng.normal(size=(n, f))), jnp.asarray(rng.normal(0, 5, (n, d)))
    model = ConditionalGMM(base, num_features=f, prior_scale=0.5)
    zero = model.zero_weights()
    params = model.params(zero, features)
    assert params.log_weights.shape == (n, k) and params.means.shape == (n, k, d)
    np.testing.assert_allclose(params.log_weights, jnp.broadcast_to(base.log_weights, (n, k)), rtol=0, atol=1e-13)
    np.testing.assert_allclose(params.means, jnp.broadcast_to(base.means, (n, k, d)), rtol=1e-14)
    np.testing.assert_allclose(params.covariances, jnp.broadcast_to(base.covariances, (n, k, d)), rtol=1e-13)
    base_ll = mixture_log_likelihood(base, x)
    np.testing.assert_allclose(mixture_log_likelihood(params, x), base_ll, rtol=1e-12)
    # the numpyro model scores the same: log p(data, w = 0) = base log-likelihood + log prior(0)
    log_joint = model_log_joint(model, zero, features, x)
    np.testing.assert_allclose(float(log_joint), float(jnp.sum(base_ll)) + normal_log_prior(zero, 0.5), rtol=1e-12)


def test_the_model_density_is_the_conditional_mixture_and_ignores_masked_rows():
    # at random weights, with padded rows of NaN features and huge data: the numpyro model's log
    # joint is the per-agent mixture's log-likelihood of the unmasked rows plus the prior, and its
    # gradient is finite (the padding is kept out of the gradient, not only out of the value)
    n, f, k, d = 30, 3, 2, 4
    model = ConditionalGMM(random_base(k, d), num_features=f, prior_scale=0.7)
    rng = np.random.default_rng(2)
    weights = LinearWeights(*(jnp.asarray(0.3 * rng.normal(size=w.shape)) for w in model.zero_weights()))
    features, x = jnp.asarray(rng.normal(size=(n, f))), jnp.asarray(rng.normal(0, 5, (n, d)))
    mask = jnp.arange(n) < 24
    features = jnp.where(mask[:, None], features, jnp.nan)
    x = jnp.where(mask[:, None], x, 1e6)
    expected = jnp.sum(mixture_log_likelihood(model.params(weights, features[:24]), x[:24]))
    log_joint = model_log_joint(model, weights, features, x, mask)
    np.testing.assert_allclose(float(log_joint), float(expected) + normal_log_prior(weights, 0.7), rtol=1e-12)
    # jitted: an eager gradient of the enumerated model compiles each of its operations on its own
    grads = jax.jit(jax.grad(lambda w: model_log_joint(model, w, features, x, mask)))(weights)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grads))
    assert float(jnp.max(jnp.abs(grads.logits))) > 0


def test_a_full_covariance_base_is_reduced_to_its_diagonal():
    cov = jnp.array([[[2.0, 0.5], [0.5, 3.0]]])
    model = ConditionalGMM(MixtureParams(jnp.zeros(1), jnp.zeros((1, 2)), cov), num_features=1)
    np.testing.assert_array_equal(model.base.covariances, [[2.0, 3.0]])


def test_cgmm_beats_the_gmm_in_held_out_likelihood_where_intent_depends_on_the_initial_state(turning):
    # Measured: GMM -75.6 nats per held-out trajectory, cGMM (MAP) -55.0. Part of the gain is the
    # mean residual in speed (faster cars go further), part the turn probability; the margin of
    # 10 nats and the probability check below hold each to account.
    t = turning
    gmm_ll = float(jnp.mean(mixture_log_likelihood(t["base"], t["x_test"])))
    params = t["model"].params(t["fit"].weights, t["z_test"])
    cgmm_ll = float(jnp.mean(mixture_log_likelihood(params, t["x_test"])))
    assert cgmm_ll > gmm_ll + 10.0, (gmm_ll, cgmm_ll)
    # the predicted turn probability tracks the true logistic one, which the GMM's constant cannot
    p_hat = np.exp(np.asarray(params.log_weights[:, t["turn_k"]]))
    p_gmm = float(jnp.exp(t["base"].log_weights[t["turn_k"]]))
    err, gmm_err = np.mean(np.abs(p_hat - t["p_test"])), np.mean(np.abs(p_gmm - t["p_test"]))
    assert err < 0.08 and gmm_err > 0.2, (err, gmm_err)  # measured 0.018 and 0.255


def test_learned_logit_weight_has_the_sign_and_size_of_the_truth(turning):
    t = turning
    logits = np.asarray(t["fit"].weights.logits)  # [F, K]; only differences between components count
    other = 1 - t["turn_k"]
    # per raw unit of f the true slope is SLOPE; the model sees f / std(f)
    slope = (logits[0, t["turn_k"]] - logits[0, other]) / t["scaling"].std[0]
    assert 0.5 * SLOPE < slope < 1.5 * SLOPE, slope
    speed_slope = logits[1, t["turn_k"]] - logits[1, other]
    assert abs(speed_slope) < 0.5, speed_slope  # speed does not drive the intent


def test_autonormal_gives_weight_uncertainty_and_a_pooled_predictive(turning):
    t = turning
    model = t["model"]
    fit = fit_svi(model, t["z_train"], t["x_train"], kind="normal", num_steps=1500, learning_rate=2e-2)
    draws = sample_weights(fit, model, jax.random.PRNGKey(1), 30)
    assert draws.logits.shape == (30, 2, 2)
    assert float(jnp.min(jnp.std(draws.logits, axis=0))) > 1e-3
    pooled = model.posterior_params(draws, t["z_test"])
    assert pooled.means.shape == (300, 60, 40)
    np.testing.assert_allclose(jnp.sum(jnp.exp(pooled.log_weights), -1), 1.0, rtol=1e-12)
    pooled_ll = float(jnp.mean(mixture_log_likelihood(pooled, t["x_test"])))
    gmm_ll = float(jnp.mean(mixture_log_likelihood(t["base"], t["x_test"])))
    assert pooled_ll > gmm_ll + 10.0, (gmm_ll, pooled_ll)


def test_per_agent_predictive_is_each_agents_own_step_mixture(turning):
    t = turning
    params = t["model"].params(t["fit"].weights, t["z_test"][:7])
    mix = step_mixture(params, STEPS)
    assert mix.weights.shape == (7, STEPS, 2) and mix.means.shape == (7, STEPS, 2, 2)
    assert mix.covariances.shape == (7, STEPS, 2, 2, 2)
    truth = t["x_test"][:7].reshape(7, STEPS, 2)
    batched = mixture_log_prob(mix, truth)  # [7, H]
    for i in (0, 6):
        one = MixtureParams(params.log_weights[i], params.means[i], params.covariances[i])
        np.testing.assert_allclose(batched[i], mixture_log_prob(step_mixture(one, STEPS), truth[i]), rtol=1e-12)
    # agents differ: their turn weights are their own
    assert float(jnp.ptp(mix.weights[:, 0, t["turn_k"]])) > 0.2


@pytest.mark.slow
def test_on_synthetic_scenes_the_pose_in_the_ego_frame_lifts_the_held_out_likelihood():
    # Vehicle futures of the synthetic scenes (185 from 40 scenes, 90 steps x 2): turning cars start
    # near the cross street, oncoming cars head at pi in the ego frame, speed scales every path.
    # Measured per held-out path: diagonal GMM (K = 5) 5.0 nats, the cGMM on the five pose
    # features 160 (300 Adam steps; 80 scenes and K = 10: 62 against 378). A full-covariance GMM
    # reaches ~650 on 80 scenes: the cGMM's per-dimension standard deviations give up the temporal
    # correlations, as the paper's model does.
    scenes = generate_scenes(40, seed=1)
    sel = select_trajectories(scenes, "vehicle")
    sel = sel.subset(np.flatnonzero(~np.char.startswith(sel.tracks.ids.astype(str), "parked")))
    ego, _ = egocentric_selection(sel)
    x = flatten_future(jnp.asarray(ego.positions))
    raw = initial_state_features(sel.tracks, ego_frames(scenes, sel))
    train, test = train_test_split(x.shape[0], 0.7, seed=0)
    z_train, scaling = standardise(raw[train])
    z_test, _ = standardise(raw[test], scaling)
    # the base prior these figures were measured with (a variance floor of 1e-4 of the data's), fixed
    # here so the test measures the pose's lift over its base, not the library's default prior
    base = fit_base(x[train], 5, steps=60, covariance_fraction=1e-4)
    model = ConditionalGMM(base, num_features=5, prior_scale=0.3)
    fit = fit_svi(model, jnp.asarray(z_train), x[train], num_steps=300, learning_rate=3e-2)
    gmm_ll = float(jnp.mean(mixture_log_likelihood(base, x[test])))
    cgmm_ll = float(jnp.mean(mixture_log_likelihood(model.params(fit.weights, jnp.asarray(z_test)), x[test])))
    assert cgmm_ll > gmm_ll + 100.0, (gmm_ll, cgmm_ll)


def test_standardise_uses_the_train_statistics():
    train = np.column_stack([np.arange(10.0), np.full(10, 4.0)])
    z, scaling = standardise(train)
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-12)
    np.testing.assert_allclose(z[:, 0].std(), 1.0)
    np.testing.assert_array_equal(z[:, 1], 0.0)  # a constant column is centred, not blown up
    z_test, same = standardise(np.array([[4.5, 4.0]]), scaling)
    assert same is scaling
    np.testing.assert_allclose(z_test, [[0.0, 0.0]], atol=1e-12)
    with pytest.raises(ValueError, match="features must be"):
        standardise(np.zeros((3, 5)), scaling)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda z, x, m: (z[:, :1], x, m), "features have 1 columns, the model was built for 2"),
        (lambda z, x, m: (z.at[5, 1].set(jnp.nan), x, m), "features has a non-finite value in trajectory 5"),
        (lambda z, x, m: (z, x.at[7, 0].set(jnp.inf), m), "data has a non-finite value in trajectory 7"),
        (lambda z, x, m: (z, x[:-1], m), "features have 50 rows but data has 49"),
        (lambda z, x, m: (z, x[:, :3], m), "data must be"),
        (lambda z, x, m: (z, x, jnp.ones(49, bool)), "mask must be"),
        (lambda z, x, m: (z[0], x, m), "features must be"),
    ],
)
def test_bad_input_is_a_clear_error(turning, make, message):
    model = turning["model"]
    z, x, mask = make(turning["z_train"][:50], turning["x_train"][:50], None)
    with pytest.raises(ValueError, match=message):
        fit_svi(model, z, x, mask, num_steps=2)
    # the model itself says the same when run on concrete arrays (e.g. under Predictive)
    with pytest.raises(ValueError, match=message):
        handlers.seed(model, jax.random.PRNGKey(0))(z, x, mask)


def test_nan_features_of_masked_rows_are_allowed(turning):
    z = turning["z_train"][:10].at[3].set(jnp.nan)
    mask = jnp.arange(10) != 3
    turning["model"].check_input(z, turning["x_train"][:10], mask)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(num_features=0), "num_features"),
        (dict(num_features=2, prior_scale=0.0), "prior_scale"),
        (dict(num_features=2, base=MixtureParams(jnp.zeros((4, 2)), jnp.zeros((4, 2, 3)), jnp.ones((4, 2, 3)))),
         "base.means"),
        (dict(num_features=2, base=MixtureParams(jnp.zeros(2), jnp.zeros((2, 3)), -jnp.ones((2, 3)))), "variances"),
    ],
)
def test_bad_model_is_a_clear_error(kwargs, message):
    args = dict(base=MixtureParams(jnp.zeros(2), jnp.zeros((2, 3)), jnp.ones((2, 3)))) | kwargs
    with pytest.raises(ValueError, match=message):
        ConditionalGMM(**args)
