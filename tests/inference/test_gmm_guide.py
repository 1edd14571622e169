"""CAVI (variational Bayes) and MAP-EM for the GMM: monotone objectives, a closed-form ELBO that
agrees with numpyro's Monte Carlo, parameter recovery, agreement with sklearn, clear errors."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer import Trace_ELBO, TraceEnum_ELBO
from sklearn.mixture import GaussianMixture

from navsds.datasets.selection import egocentric_selection, select_trajectories, train_test_split
from navsds.datasets.synthetic import generate_scenes
from navsds.inference.cavi import CAVI
from navsds.inference.guides.gmm import GMMGuide
from navsds.inference.svi import auto_guide, enumerated_svi
from navsds.models.mixtures import GMM, GMMPrior, empirical_prior, flatten_future, mixture_log_likelihood

TRUE_W = np.array([0.5, 0.3, 0.2])
TRUE_MU = np.array([[0.0, 0.0], [6.0, 4.0], [-5.0, 5.0]])
TRUE_COV = np.array([[[1.0, 0.6], [0.6, 1.0]], [[0.5, 0.0], [0.0, 2.0]], [[1.5, -0.7], [-0.7, 0.8]]])


TRUE_DIAG = np.diagonal(TRUE_COV, axis1=1, axis2=2)


def sample_mixture(n, seed=0, covariance="full"):
    rng = np.random.default_rng(seed)
    z = rng.choice(3, n, p=TRUE_W)
    cov = TRUE_COV if covariance == "full" else TRUE_DIAG[:, :, None] * np.eye(2)
    chol = np.linalg.cholesky(cov)
    x = TRUE_MU[z] + np.einsum("nij,nj->ni", chol[z], rng.normal(size=(n, 2)))
    return jnp.asarray(x), z


def weak_prior(x, k, covariance):
    """One pseudo-observation of 1 % of the data covariance: the fit is the data's."""
    return empirical_prior(x, k, covariance, pseudo_counts=1.0, covariance_fraction=0.01)


def match_components(means):
    """Permutation of the fitted components onto the true ones (nearest true mean)."""
    d = np.linalg.norm(np.asarray(means)[:, None] - TRUE_MU[None], axis=-1)
    return np.argmin(d, axis=0)


@pytest.fixture(scope="module")
def data():
    return sample_mixture(2000)[0]


@pytest.mark.parametrize("covariance", ["full", "diag"])
@pytest.mark.parametrize("point_estimate", [False, True])
def test_objective_never_decreases(covariance, point_estimate):
    # overlapping clusters and a poor start, so the sweeps have real work to do
    x, _ = sample_mixture(400, seed=1)
    x = x * jnp.array([0.4, 0.4])
    model = GMM(empirical_prior(x, 5, covariance), covariance)
    guide = GMMGuide(model, point_estimate=point_estimate, kmeans_iters=0)
    losses = np.asarray(CAVI(model, guide).run(jax.random.PRNGKey(3), 60, x, progress_bar=False).losses)
    assert losses[0] - losses[-1] > 1.0  # it moved
    assert np.all(np.diff(losses) <= 1e-9 * np.abs(losses[:-1])), np.diff(losses).max()


@pytest.mark.parametrize("covariance", ["full", "diag"])
def test_closed_form_elbo_agrees_with_numpyro_monte_carlo(covariance):
    x, _ = sample_mixture(60, seed=2)
    model = GMM(empirical_prior(x, 3, covariance), covariance)
    guide = GMMGuide(model, kmeans_iters=0)
    # a state away from the optimum, where q(θ) is not the exact conditional posterior and the
    # Monte-Carlo ELBO has real variance
    state = guide.init(jax.random.PRNGKey(0), x)
    state = state._replace(log_resp=jax.nn.log_softmax(jax.random.normal(jax.random.PRNGKey(1), (60, 3)), axis=1))
    closed = float(guide.elbo(state, x))
    bound = guide.bind(state)

    def one(key):
        return -Trace_ELBO().loss(key, {}, model, bound, x)

    # jitted: eager, the vmapped loss compiles every primitive of the model and the guide on its own
    samples = np.asarray(jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(2), 4000)))
    stderr = samples.std() / np.sqrt(samples.size)
    assert samples.std() > 0.1  # the check has teeth: the estimate is noisy
    assert abs(samples.mean() - closed) < 4 * stderr, (closed, samples.mean(), stderr)


@pytest.mark.parametrize("covariance", ["full", "diag"])
@pytest.mark.parametrize("method", ["cavi", "em", "svi"])
def test_parameters_are_recovered_up_to_permutation(covariance, method, request):
    data, _ = sample_mixture(2000, covariance=covariance)
    model = GMM(weak_prior(data, 3, covariance), covariance)
    guide = GMMGuide(model, point_estimate=(method == "em"))
    if method == "svi":
        # MAP by gradient descent (the paper's way), started where k-means puts the components
        start = guide.site_values(guide.init(jax.random.PRNGKey(0), data))
        svi = enumerated_svi(model, auto_guide(model, "delta", ["gmm/component"], start), max_plate_nesting=1)
        # the set-up runs eagerly, op by op, whose many small compiles full optimisation makes dearer;
        # the 3000 gradient steps are one program whose running is the cost (measured, full case:
        # 21.4 + 5.3 s fully optimised, 15.0 + 12.7 s not)
        state = svi.init(jax.random.PRNGKey(1), data)
        request.getfixturevalue("fully_optimised")
        result = svi.run(jax.random.PRNGKey(1), 3000, data, progress_bar=False, init_state=state)
        sites = svi.guide.median(result.params)
        weights, means = sites["gmm/weights"], sites["gmm/mean"]
        prec = sites["gmm/precision"]
        cov = jnp.linalg.inv(prec) if covariance == "full" else 1.0 / prec
    else:
        fit = CAVI(model, guide).run(jax.random.PRNGKey(0), 100, data, progress_bar=False)
        params = guide.mixture_params(fit.state)
        weights, means, cov = jnp.exp(params.log_weights), params.means, params.covariances
    # Tolerances are about 3 standard errors for n = 2000 draws (400 to 1000 per component): the
    # weights' SE is ~0.011, the means' ~0.05, a variance's ~6 % of itself.
    perm = match_components(means)
    np.testing.assert_allclose(np.asarray(weights)[perm], TRUE_W, atol=0.035)
    np.testing.assert_allclose(np.asarray(means)[perm], TRUE_MU, atol=0.15)
    if covariance == "full":
        np.testing.assert_allclose(np.asarray(cov)[perm], TRUE_COV, rtol=0.15, atol=0.1)
    else:
        np.testing.assert_allclose(np.asarray(cov)[perm], TRUE_DIAG, rtol=0.15)


def test_map_em_matches_sklearn_maximum_likelihood(data):
    # a vanishing prior turns MAP-EM into maximum-likelihood EM
    d = data.shape[1]
    prior = GMMPrior(jnp.ones(3), jnp.zeros(d), jnp.asarray(1e-8), jnp.asarray(d + 1e-6), 1e-8 * jnp.eye(d))
    model = GMM(prior, "full")
    guide = GMMGuide(model, point_estimate=True)
    fit = CAVI(model, guide).run(jax.random.PRNGKey(0), 300, data, progress_bar=False)
    ours = float(jnp.mean(mixture_log_likelihood(guide.mixture_params(fit.state), data)))
    sk = GaussianMixture(3, covariance_type="full", tol=1e-10, max_iter=1000, reg_covar=1e-9, random_state=0,
                         n_init=3).fit(np.asarray(data))
    assert ours == pytest.approx(sk.score(np.asarray(data)), abs=1e-4)


def test_map_objective_is_what_numpyro_scores_for_an_autodelta_at_the_same_point(data):
    x = data[:300]
    model = GMM(empirical_prior(x, 3, "full"), "full")
    guide = GMMGuide(model, point_estimate=True)
    state = CAVI(model, guide).run(jax.random.PRNGKey(0), 20, x, progress_bar=False).state
    delta = auto_guide(model, "delta", ["gmm/component"], guide.site_values(state))
    svi = enumerated_svi(model, delta, max_plate_nesting=1)
    svi_state = svi.init(jax.random.PRNGKey(0), x)
    loss = TraceEnum_ELBO().loss(jax.random.PRNGKey(0), svi.get_params(svi_state), model, delta, x)
    assert -float(loss) == pytest.approx(float(guide.elbo(state, x)), rel=1e-8)


def test_masked_trajectories_change_nothing(data):
    x = data[:200]
    padded = jnp.concatenate([x, 1e3 * jnp.ones((37, 2))])
    mask = jnp.arange(237) < 200
    model = GMM(empirical_prior(x, 3, "full"), "full")
    guide = GMMGuide(model)
    a = CAVI(model, guide).run(jax.random.PRNGKey(0), 30, x, progress_bar=False)
    b = CAVI(model, guide).run(jax.random.PRNGKey(0), 30, padded, mask, progress_bar=False)
    np.testing.assert_allclose(a.losses, b.losses, rtol=1e-10)
    np.testing.assert_allclose(a.state.mean, b.state.mean, rtol=1e-8)


def test_restarts_keep_the_best_final_elbo():
    x, _ = sample_mixture(300, seed=4)
    model = GMM(empirical_prior(x, 6, "full"), "full")
    fit = CAVI(model, GMMGuide(model, kmeans_iters=0)).run(jax.random.PRNGKey(0), 20, x, num_restarts=4,
                                                          progress_bar=False)
    assert fit.all_losses.shape == (4, 20)
    assert fit.best == int(np.argmin(fit.all_losses[:, -1]))
    np.testing.assert_array_equal(fit.losses, fit.all_losses[fit.best])


def test_progress_bar_run_equals_scan_run(data):
    x = data[:300]
    model = GMM(empirical_prior(x, 3, "diag"), "diag")
    cavi = CAVI(model, GMMGuide(model))
    a = cavi.run(jax.random.PRNGKey(0), 10, x, progress_bar=True)
    b = cavi.run(jax.random.PRNGKey(0), 10, x, progress_bar=False)
    np.testing.assert_allclose(a.losses, b.losses, rtol=1e-10)


def test_where_sklearn_overfits_full_covariance_the_prior_keeps_held_out_likelihood_high():
    # Vehicle futures (90 steps x 2, egocentric) of the synthetic scenes: ~27 trajectories per
    # component for 16,000 covariance entries. sklearn's maximum-likelihood EM fits near-singular
    # covariances (train ~ +975 nats per path, held out ~ -4300); the Normal-Wishart prior keeps
    # every component regular, and the held-out likelihood shows it (646 measured; a prior of one
    # pseudo-observation gives -28, so the threshold 500 checks the prior's strength too).
    scenes = generate_scenes(80, seed=1)
    sel = select_trajectories(scenes, "vehicle")
    sel = sel.subset(np.flatnonzero(~np.char.startswith(sel.tracks.ids.astype(str), "parked")))
    ego, _ = egocentric_selection(sel)
    x = flatten_future(jnp.asarray(ego.positions))
    train, test = train_test_split(x.shape[0], 0.7, seed=0)
    model = GMM(empirical_prior(x[train], 10, "full"), "full")
    guide = GMMGuide(model)
    fit = CAVI(model, guide).run(jax.random.PRNGKey(0), 60, x[train], num_restarts=2, progress_bar=False)
    params = guide.mixture_params(fit.state)
    ours_test = float(jnp.mean(mixture_log_likelihood(params, x[test])))
    sk = GaussianMixture(10, covariance_type="full", random_state=0).fit(np.asarray(x[train]))
    sk_test = sk.score(np.asarray(x[test]))
    assert np.isfinite(ours_test)
    assert ours_test > 500.0
    assert ours_test > sk_test + 1000.0, (ours_test, sk_test)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda x: (x[:2], None), "only 2 unmasked"),
        (lambda x: (x.at[5, 1].set(jnp.nan), None), "non-finite value in trajectory 5"),
        (lambda x: (x, jnp.zeros(x.shape[0], bool)), "every trajectory is masked"),
        (lambda x: (x[:, :1], None), "features"),
    ],
)
def test_bad_input_is_a_clear_error(data, make, message):
    model = GMM(empirical_prior(data, 3, "full"), "full")
    x, mask = make(data[:50])
    with pytest.raises(ValueError, match=message):
        CAVI(model, GMMGuide(model)).run(jax.random.PRNGKey(0), 2, x, mask, progress_bar=False)


def test_full_covariance_in_float32_is_refused_with_a_clear_error_not_nan():
    # The test process runs in float64, so the float32 case runs in a fresh interpreter.
    code = """
import jax.numpy as jnp, numpy as np, jax
from navsds.models.mixtures import GMM, empirical_prior
from navsds.inference.guides.gmm import GMMGuide
from navsds.inference.cavi import CAVI
t = np.linspace(0.1, 9.0, 90)
rng = np.random.default_rng(0)
x = jnp.asarray(np.concatenate([np.stack([v * t, 0.01 * v * t**2], -1).reshape(1, -1)
                                for v in rng.uniform(5, 12, 300)]), dtype=jnp.float32)
model = GMM(empirical_prior(x, 10, "full"), "full")
try:
    CAVI(model, GMMGuide(model)).run(jax.random.PRNGKey(0), 2, x, progress_bar=False)
except ValueError as e:
    print("REFUSED", e)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert "REFUSED" in out.stdout and "float64" in out.stdout, out.stdout + out.stderr


def test_a_second_run_on_data_of_the_same_shape_reuses_the_compiled_sweep(data):
    traces = []

    class CountingGuide(GMMGuide):
        def sweep(self, state, x, mask=None):
            traces.append(1)  # Python runs only while JAX traces
            return super().sweep(state, x, mask)

    x = data[:300]
    model = GMM(empirical_prior(x, 3, "diag"), "diag")
    cavi = CAVI(model, CountingGuide(model))
    cavi.run(jax.random.PRNGKey(0), 5, x, progress_bar=False)
    after_first = len(traces)
    cavi.run(jax.random.PRNGKey(1), 5, x + 1.0, progress_bar=False)
    assert after_first > 0 and len(traces) == after_first


@pytest.mark.parametrize("covariance", ["full", "diag"])
@pytest.mark.parametrize("point_estimate", [False, True])
def test_the_fused_sweep_is_update_then_elbo(data, covariance, point_estimate):
    x = data[:200]
    mask = jnp.arange(200) < 170
    model = GMM(empirical_prior(x, 3, covariance), covariance)
    guide = GMMGuide(model, point_estimate=point_estimate, kmeans_iters=0)
    state = guide.init(jax.random.PRNGKey(0), x, mask)
    fused, loss = guide.sweep(state, x, mask)
    plain = guide.update(state, x, mask)
    np.testing.assert_allclose(fused.mean, plain.mean, rtol=1e-12)
    np.testing.assert_allclose(loss, -guide.elbo(plain, x, mask), rtol=1e-10)


def test_one_restart_is_init_then_sweeps_unbatched(data):
    # the single-restart path (no vmap) is the plain sequence init(split(key, 1)[0]), update, update, ...
    x = data[:300]
    model = GMM(empirical_prior(x, 3, "full"), "full")
    guide = GMMGuide(model)
    cavi = CAVI(model, guide)
    fit = cavi.run(jax.random.PRNGKey(3), 5, x, progress_bar=False)
    state = guide.init(jax.random.split(jax.random.PRNGKey(3), 1)[0], x)
    losses = []
    for _ in range(5):
        state, loss = cavi.update(state, x)
        losses.append(loss)
    assert fit.all_losses.shape == (1, 5) and fit.best == 0
    np.testing.assert_allclose(fit.losses, jnp.stack(losses), rtol=1e-10)
    np.testing.assert_allclose(fit.state.mean, state.mean, rtol=1e-10)


@pytest.mark.parametrize("progress_bar", [True, False])
@pytest.mark.parametrize("num_restarts", [1, 2])
def test_a_run_compiles_one_program_that_initialises_and_sweeps(data, progress_bar, num_restarts):
    # XLA shares kernels only inside one program, so CAVI.run compiles the initialisation into the
    # sweep's program (stepped: the first call initialises) rather than an init program of its own
    compiled = []

    def listen(event, secs, fun_name=None, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiled.append(fun_name)

    x = data[:300]
    model = GMM(empirical_prior(x, 3, "diag"), "diag")
    cavi = CAVI(model, GMMGuide(model))
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        cavi.run(jax.random.PRNGKey(0), 4, x, num_restarts=num_restarts, progress_bar=progress_bar)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    cavi_programs = {f"jit({m})" for m in dir(CAVI) if m.startswith("_") and callable(getattr(CAVI, m))}
    programs = [name for name in compiled if name in cavi_programs]
    if num_restarts == 1:
        fit = "jit(_start_and_sweep_from_run_key)" if progress_bar else "jit(_init_and_scan_from_run_key)"
        assert programs == [fit]
    else:
        fit = "jit(_start_and_sweep)" if progress_bar else "jit(_init_and_scan_many)"
        # besides the small program that picks out the best restart's state (compiled once per
        # state structure, so an earlier run in this process may have compiled it)
        assert [name for name in programs if name != "jit(_take_restart)"] == [fit]


def test_a_run_compiles_no_small_programs_of_its_own(data):
    # an eager jnp operation between the compiled calls compiles a program for every new shape
    # (tens of ms each on a 2-core host); CAVI.run keeps its host-side work in numpy
    x = data[:300]
    model = GMM(empirical_prior(x, 3, "diag"), "diag")
    cavi = CAVI(model, GMMGuide(model))
    key = jax.random.PRNGKey(0)
    cavi.run(key, 3, x, progress_bar=True)  # compiles the fit
    compiled = []

    def listen(event, secs, fun_name=None, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiled.append(fun_name)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        fit = cavi.run(key, 4, x, progress_bar=True)  # new shapes of the losses, none of the state
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert compiled == []
    assert fit.losses.shape == (4,) and fit.all_losses.shape == (1, 4) and fit.best == 0


@pytest.mark.parametrize("num_restarts", [1, 2])
def test_the_stepped_run_with_a_callback_equals_the_scanned_run(data, num_restarts):
    x = data[:300]
    model = GMM(empirical_prior(x, 3, "diag"), "diag")
    cavi = CAVI(model, GMMGuide(model))
    seen = []
    stepped = cavi.run(jax.random.PRNGKey(2), 6, x, num_restarts=num_restarts, progress_bar=False,
                       callback=lambda i, states, loss: seen.append((i, loss)))
    scanned = cavi.run(jax.random.PRNGKey(2), 6, x, num_restarts=num_restarts, progress_bar=False)
    assert [i for i, _ in seen] == list(range(6))
    np.testing.assert_allclose(jnp.stack([loss for _, loss in seen], axis=1), stepped.all_losses, rtol=1e-12)
    np.testing.assert_allclose(stepped.all_losses, scanned.all_losses, rtol=1e-10)
    np.testing.assert_allclose(stepped.state.mean, scanned.state.mean, rtol=1e-10)


def test_a_run_from_a_given_state_does_not_initialise(data):
    x = data[:300]
    model = GMM(empirical_prior(x, 3, "diag"), "diag")
    guide = GMMGuide(model)
    cavi = CAVI(model, guide)
    start = guide.init(jax.random.PRNGKey(5), x)
    for progress_bar in (True, False):
        fit = cavi.run(jax.random.PRNGKey(9), 3, x, progress_bar=progress_bar, init_state=start)
        state = start
        for _ in range(3):
            state, loss = cavi.update(state, x)
        np.testing.assert_allclose(fit.losses[-1], loss, rtol=1e-10)
        np.testing.assert_allclose(fit.state.mean, state.mean, rtol=1e-10)
