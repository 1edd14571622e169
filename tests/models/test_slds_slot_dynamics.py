"""A fitted rSLDS as slot dynamics (SLDSSlotDynamics): one constant-velocity mode is
ConstantVelocity; with several modes ``predict`` has the moments of the stated model (a Monte Carlo
of the rSLDS's own sampler); the frame puts the model where it says; ``transition`` is ``predict``
at a point mass; the slot filter runs with it; a fitted rSLDS moves a belief along its velocity;
bad input names the argument."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from navsds.datasets.selection import egocentric_selection, select_trajectories
from navsds.datasets.synthetic import generate_scene, generate_scenes
from navsds.evaluation.predictors import SLDSPredictor, TrajectorySet
from navsds.inference.guides.laplace_em import SLDSGuide
from navsds.inference.slds_fit import SLDSFitted
from navsds.inference.slot_filter import SlotFilter
from navsds.models.association import ConstantVelocity, PedestrianSlots
from navsds.models.scene import SceneModel, scene_inputs
from navsds.models.slds import SLDS, sample_step
from navsds.models.slds_emissions import GeneralEmissions, IdentityEmissions
from navsds.models.slds_params import SLDSParams
from navsds.models.slds_slot_dynamics import SLDSSlotDynamics
from navsds.models.slds_transitions import RecurrentOnlyTransitions, RecurrentTransitions, StationaryTransitions
from tests.inference.test_slot_filter import _region_slots

DT = 0.1
EYE = np.eye(2)
SCALE = np.array([2.0, 2.0, 0.8, 0.8])
ORIGIN = np.array([3.0, -1.0])
HEADING = 0.4
# a belief with correlations everywhere, metres and m/s, in the world frame
MEAN = np.array([4.0, 0.5, 1.0, 0.3])
CHOL = np.array([[0.8, 0, 0, 0], [0.2, 0.6, 0, 0], [0.1, 0, 0.5, 0], [0, 0.1, -0.1, 0.4]])
COV = CHOL @ CHOL.T
#: The transitions parts by the form of their logits (the test's modes below are written per form).
PARTS = {
    "stationary": StationaryTransitions,
    "recurrent": RecurrentTransitions,
    "recurrent_only": RecurrentOnlyTransitions,
}


def make_params(A, b, Q, trans_logits=None, R=None, r=None) -> SLDSParams:
    """SLDSParams of K = len(A) modes on the 4-D state; the fields the dynamics do not read are filler."""
    k = A.shape[0]
    return SLDSParams(
        log_init=np.full(k, -np.log(k)),
        trans_logits=np.zeros((k, k)) if trans_logits is None else np.asarray(trans_logits, float),
        R=np.zeros((k, 4)) if R is None else np.asarray(R, float),
        r=np.zeros(k) if r is None else np.asarray(r, float),
        init_mean=np.zeros((k, 4)),
        init_cov=np.broadcast_to(np.eye(4), (k, 4, 4)).copy(),
        A=np.asarray(A, float),
        b=np.asarray(b, float),
        Q=np.asarray(Q, float),
        C=np.eye(4),
        d=np.zeros(4),
        obs_var=np.ones(4),
    )


def three_modes(kind: str) -> SLDSParams:
    """Walk (constant velocity, slight drag), stop (velocity decays fast), turn (velocity rotates),
    scaled units; the recurrence spreads the logits by about 2 under ``COV``, so the mode weights
    change across the belief and evaluating them at the mean alone is measurably wrong."""
    c, s = np.cos(0.3), np.sin(0.3)
    A = np.stack(
        [
            np.block([[EYE, DT * EYE], [0 * EYE, 0.95 * EYE]]),
            np.block([[EYE, 0.02 * EYE], [0 * EYE, 0.3 * EYE]]),
            np.block([[EYE, DT * EYE], [0 * EYE, 0.9 * np.array([[c, -s], [s, c]])]]),
        ]
    )
    b = np.array([[0, 0, 0.05, 0], [0.01, 0, 0, 0], [0, 0, 0, 0.1]])
    Q = np.stack(
        [
            np.diag([1e-3, 1e-3, 2e-2, 2e-2]),
            np.diag([5e-4, 5e-4, 1e-2, 1e-2]),
            np.diag([1e-3, 2e-3, 3e-2, 2e-2]) + 4e-4 * np.ones((4, 4)),
        ]
    )
    R = np.array([[0.3, -0.2, 2.0, 0.5], [-0.4, 0.1, -2.5, 0.0], [0.0, 0.5, 0.3, 2.0]])
    r = np.array([0.2, 0.0, -0.3])
    if kind == "stationary":
        sticky = np.array([[0.8, 0.1, 0.1], [0.2, 0.7, 0.1], [0.1, 0.3, 0.6]])
        return make_params(A, b, Q, np.log(sticky))
    logits = np.array([[2.0, -1.0, 0.0], [0.5, 1.5, -0.5], [-1.0, 0.0, 1.0]]) if kind == "recurrent" else None
    return make_params(A, b, Q, logits, R, r)


def _rotation(heading: float) -> np.ndarray:
    c, s = np.cos(heading), np.sin(heading)
    return np.kron(EYE, np.array([[c, -s], [s, c]]))


def to_model(s: np.ndarray) -> np.ndarray:
    """World state [..., 4] -> scaled model state, written out independently of the module."""
    return ((s - np.r_[ORIGIN, 0, 0]) @ _rotation(HEADING)) / SCALE


def to_world(u: np.ndarray) -> np.ndarray:
    return np.r_[ORIGIN, 0, 0] + (u * SCALE) @ _rotation(HEADING).T


def stationary_by_power(params: SLDSParams, kind: str, u: jax.Array) -> jax.Array:
    """[N, K] the stationary distribution of the chain frozen at each u [N, 4], by matrix powers of
    the model's own transition probabilities (not the module's linear solve)."""
    pj = jax.tree_util.tree_map(jnp.asarray, params)
    trans = jnp.exp(PARTS[kind]().log_probs(pj, jnp.stack([u, u], 1))[:, 0])  # [N, K, K]
    return jnp.linalg.matrix_power(trans, 256)[:, 0]


def monte_carlo_step(params, kind, mean, chol, num, key, prev_mode=stationary_by_power):
    """[num, 4] world states one step on: x ~ N(mean, chol chol^T), z_{t-1} ~ ``prev_mode``(x),
    then (z_t, x_t) by the rSLDS's own :func:`sample_step`."""
    k_x, k_z, k_step = jax.random.split(key, 3)
    x = mean + np.asarray(jax.random.normal(k_x, (num, 4))) @ chol.T
    u = jnp.asarray(to_model(x))
    z_prev = jax.random.categorical(k_z, jnp.log(prev_mode(params, kind, u)))
    _, u_next = sample_step(k_step, jax.tree_util.tree_map(jnp.asarray, params), PARTS[kind](), z_prev, u)
    return to_world(np.asarray(u_next))


def assert_moments(samples: np.ndarray, mean, cov, sigmas: float = 5.0) -> tuple[float, float]:
    """The samples' mean and covariance agree with ``mean`` / ``cov`` within ``sigmas`` standard
    errors, entry by entry; returns the largest |z| of the mean and of the covariance."""
    n = samples.shape[0]
    centred = samples - samples.mean(0)
    products = centred[:, :, None] * centred[:, None, :]
    z_mean = (samples.mean(0) - np.asarray(mean)) / (samples.std(0) / np.sqrt(n))
    z_cov = (products.mean(0) - np.asarray(cov)) / (products.std(0) / np.sqrt(n))
    assert np.abs(z_mean).max() < sigmas, z_mean
    assert np.abs(z_cov).max() < sigmas, z_cov
    return float(np.abs(z_mean).max()), float(np.abs(z_cov).max())


def cv_mode(cv: ConstantVelocity, scale: np.ndarray) -> SLDSParams:
    """One mode: ConstantVelocity's F and Q written in the scaled units u = s / scale."""
    f, q = (np.asarray(a) for a in cv._matrices(jnp.float64))
    s, s_inv = np.diag(scale), np.diag(1.0 / scale)
    return make_params((s_inv @ f @ s)[None], np.zeros((1, 4)), (s_inv @ q @ s_inv)[None])


# --------------------------------------------------------------------------------------------------
# The prediction


@pytest.mark.parametrize("kind", ["stationary", "recurrent", "recurrent_only"])
@pytest.mark.parametrize(
    "scale, origin, heading", [(np.ones(4), (0.0, 0.0), 0.0), (SCALE, tuple(ORIGIN), HEADING)], ids=["unit", "scaled"]
)
def test_one_constant_velocity_mode_is_constant_velocity(kind, scale, origin, heading):
    # constant velocity with isotropic noise commutes with translations and rotations: any frame gives it
    cv = ConstantVelocity(accel_std=0.7, velocity_std=1.3, dt=DT)
    dyn = SLDSSlotDynamics(cv_mode(cv, scale), scale, PARTS[kind](), velocity_std=1.3, origin=origin, heading=heading)
    rng = np.random.default_rng(0)
    mean = jnp.asarray(rng.normal(size=(5, 4)))
    half = rng.normal(size=(5, 4, 4))
    cov = jnp.asarray(half @ np.swapaxes(half, -1, -2) + 0.1 * np.eye(4))
    got, want = dyn.predict(mean, cov), cv.predict(mean, cov)
    np.testing.assert_allclose(got[0], want[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got[1], want[1], rtol=0, atol=1e-12)
    lifted, cv_lifted = dyn.initial(mean[:, :2], cov[:, :2, :2]), cv.initial(mean[:, :2], cov[:, :2, :2])
    np.testing.assert_array_equal(lifted[0], cv_lifted[0])
    np.testing.assert_array_equal(lifted[1], cv_lifted[1])


@pytest.mark.parametrize("kind", ["recurrent_only", "recurrent", "stationary"])
def test_predict_has_the_moments_of_the_rslds_step(kind):
    params = three_modes(kind)
    dyn = SLDSSlotDynamics(params, SCALE, PARTS[kind](), origin=ORIGIN, heading=HEADING)
    mean, cov = (np.asarray(a) for a in dyn.predict(jnp.asarray(MEAN), jnp.asarray(COV)))
    samples = monte_carlo_step(params, kind, MEAN, CHOL, 500_000, jax.random.PRNGKey(1))
    assert_moments(samples, mean, cov)
    if kind == "stationary":
        return
    # the test can tell: weights taken at the belief's mean only (no quadrature) miss by > 10 SE
    u = to_model(MEAN)[None]
    weights = np.asarray(stationary_by_power(params, kind, jnp.asarray(u)))[0]
    at_mean = to_world(weights @ (np.einsum("kde,e->kd", params.A, u[0]) + params.b))
    z = (at_mean - samples.mean(0)) / (samples.std(0) / np.sqrt(len(samples)))
    assert np.abs(z).max() > 10
    if kind == "recurrent":
        # and the stated approximation is what is tested: z_{t-1} uniform instead is > 10 SE away
        uniform = monte_carlo_step(
            params, kind, MEAN, CHOL, 500_000, jax.random.PRNGKey(2), lambda p, k, u: jnp.full((len(u), 3), 1 / 3)
        )
        z = (uniform.mean(0) - mean) / (uniform.std(0) / np.sqrt(len(uniform)))
        assert np.abs(z).max() > 10


def test_the_frame_puts_the_model_frame_at_origin_and_heading():
    # one mode: velocity held, position pulled halfway to the model origin, a drift of 0.5 (scaled)
    # along the model's +x velocity axis; no noise to speak of
    a = np.block([[0.5 * EYE, 0 * EYE], [0 * EYE, EYE]])
    params = make_params(a[None], np.array([[0.0, 0.0, 0.5, 0.0]]), 1e-8 * np.eye(4)[None])
    dyn = SLDSSlotDynamics(params, SCALE, RecurrentOnlyTransitions(), origin=(10.0, -4.0), heading=np.pi / 2)
    mean, cov = dyn.predict(jnp.array([14.0, 2.0, 0.0, 0.0]), 1e-12 * jnp.eye(4))
    # halfway to (10, -4); the drift is 0.5 * 0.8 m/s along world +y (the model's +x)
    np.testing.assert_allclose(mean, [12.0, -1.0, 0.0, 0.4], atol=1e-9)
    assert np.abs(np.asarray(cov)).max() < 1e-7


def test_transition_samples_have_the_moments_of_a_point_mass_prediction():
    params = three_modes("recurrent")
    dyn = SLDSSlotDynamics(params, SCALE, RecurrentTransitions(), origin=ORIGIN, heading=HEADING)
    state = jnp.asarray(MEAN)
    step = dyn.transition(state)
    assert step.batch_shape == () and step.event_shape == (4,)
    mean, cov = dyn.predict(state, jnp.zeros((4, 4)))
    samples = np.asarray(step.sample(jax.random.PRNGKey(3), (400_000,)))
    assert_moments(samples, mean, cov)
    assert np.isfinite(float(step.log_prob(state)))
    batch = dyn.transition(jnp.stack([state, state + 1.0]))
    assert batch.batch_shape == (2,) and batch.event_shape == (4,)


def test_predict_is_batched_and_jits():
    dyn = SLDSSlotDynamics(three_modes("recurrent"), SCALE, RecurrentTransitions(), origin=ORIGIN, heading=HEADING)
    rng = np.random.default_rng(4)
    mean = rng.normal(size=(3, 5, 4)) + MEAN
    half = 0.5 * rng.normal(size=(3, 5, 4, 4))
    cov = half @ np.swapaxes(half, -1, -2) + 0.01 * np.eye(4)
    got_mean, got_cov = jax.jit(dyn.predict)(jnp.asarray(mean), jnp.asarray(cov))
    assert got_mean.shape == (3, 5, 4) and got_cov.shape == (3, 5, 4, 4)
    for i, j in [(0, 0), (1, 3), (2, 4)]:
        one_mean, one_cov = dyn.predict(jnp.asarray(mean[i, j]), jnp.asarray(cov[i, j]))
        np.testing.assert_allclose(got_mean[i, j], one_mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got_cov[i, j], one_cov, rtol=1e-12, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(np.asarray(got_cov)) > 0)


def test_equal_dynamics_are_equal_and_hash_alike():
    # a SceneModel keys compile caches (functools.lru_cache of the experiments' runner)
    one = SLDSSlotDynamics(three_modes("recurrent"), SCALE, RecurrentTransitions())
    two = SLDSSlotDynamics(three_modes("recurrent"), tuple(SCALE), RecurrentTransitions())
    assert one == two and hash(one) == hash(two)
    assert one != dataclasses.replace(one, heading=0.1)
    assert hash(SceneModel(PedestrianSlots(dynamics=one))) == hash(SceneModel(PedestrianSlots(dynamics=two)))


# --------------------------------------------------------------------------------------------------
# In the slot filter, and from a fit


def pedestrian_modes() -> SLDSSlotDynamics:
    """Walk (constant velocity, 0.5 m/s^2 of white-noise acceleration) and slow down (velocity halves
    each step), switched by the velocity; translation invariant, so the world origin is as good as any."""
    s, s_inv = np.diag([5.0, 5.0, 1.0, 1.0]), np.diag([0.2, 0.2, 1.0, 1.0])
    q = 0.5**2 * np.block([[DT**3 / 3 * EYE, DT**2 / 2 * EYE], [DT**2 / 2 * EYE, DT * EYE]])
    walk = np.block([[EYE, DT * EYE], [0 * EYE, 0.98 * EYE]])
    slow = np.block([[EYE, DT * EYE], [0 * EYE, 0.5 * EYE]])
    A = np.stack([s_inv @ walk @ s, s_inv @ slow @ s])
    Q = np.stack([s_inv @ q @ s_inv, s_inv @ (q + 1e-4 * np.eye(4)) @ s_inv])
    R = np.array([[0, 0, 1.0, 0.5], [0, 0, -1.0, -0.5]])
    params = make_params(A, np.zeros((2, 4)), Q, R=R, r=np.zeros(2))
    return SLDSSlotDynamics(params, np.diag(s), RecurrentOnlyTransitions())


@pytest.mark.slow
def test_the_slot_filter_runs_with_it_and_existence_falls_where_the_region_is_revealed_empty():
    # the scene of test_slot_filter's revealed-empty case: pedestrian 14 (ahead of parked car 6) removed
    scene = generate_scene(1, 0)
    peds = scene.tracks.roles()[2]
    model = SceneModel(PedestrianSlots(dynamics=pedestrian_modes()), num_objects=8)
    inputs, truth = scene_inputs(scene, model, peds != 14)
    out = jax.tree_util.tree_map(np.asarray, jax.jit(SlotFilter(model).run)(inputs))
    assert out.state_mean.shape == (91, 16, 4) and out.state_cov.shape == (91, 16, 4, 4)
    for name in ("p_exists", "state_mean", "state_cov", "elbo"):
        assert np.isfinite(getattr(out, name)).all(), name
    assert np.all(np.linalg.eigvalsh(out.state_cov) > 0)
    p = out.p_exists[:, _region_slots(truth, scene.extras["occluder"][14])]
    assert np.all((p[0] > 0.4) & (p[0] <= 0.5))
    assert np.all(np.diff(p, axis=0) <= 1e-9)  # nothing is ever seen there: existence only falls
    # Each step the region is in view and empty multiplies the odds by about e^-1 (L = M, p_d = 0.99:
    # association.py); once the ego has passed, the belief has been in view for tens of steps, so it
    # must end far below 1 %, as with the other dynamics: ConstantPosition's test asks the same, and
    # ConstantVelocity(accel_std=0.5) ends at (1.4e-4, 3.9e-4) on these two slots.
    assert p[-1].max() < 0.01


@pytest.mark.slow
def test_a_fitted_rslds_moves_the_belief_along_its_velocity():
    sel = select_trajectories(generate_scenes(2, 0), "pedestrian", steps=30)
    tracks, _ = egocentric_selection(sel)
    train = TrajectorySet(tracks.positions, tracks.velocities)
    predictor = SLDSPredictor(num_states=2, transitions=RecurrentTransitions(), iters=2, init_restarts=1,
                              init_arhmm_iters=2)
    fitted = predictor.fit(train, jax.random.PRNGKey(0))
    cov = jnp.diag(jnp.array([0.1, 0.1, 0.05, 0.05]))
    # the egocentric frames walk along +x; heading pi / 2 turns that onto world +y
    for heading, velocity in [(0.0, (1.2, 0.0)), (np.pi / 2, (0.0, 1.2))]:
        dyn = SLDSSlotDynamics.from_fitted(fitted, heading=heading, origin=(2.0, 3.0))
        start = jnp.array([2.0, 3.0, *velocity])
        mean, next_cov = dyn.predict(start, cov)
        assert np.isfinite(mean).all() and np.all(np.linalg.eigvalsh(np.asarray(next_cov)) > 0)
        moved = np.asarray(mean[:2] - start[:2])
        direction = np.asarray(velocity) / 1.2
        # about one step's worth (0.12 m at 10 Hz) along the velocity, little across it
        assert 0.05 < moved @ direction < 0.25
        assert abs(moved @ np.array([-direction[1], direction[0]])) < 0.05


def test_a_latent_fit_is_rewritten_on_the_kinematic_state():
    # identity emissions y = x + d: the dynamics of y - noise = x + d are the fit's, shifted by d
    params = three_modes("recurrent")._replace(d=np.array([0.3, -0.2, 0.1, 0.05]))
    model = SLDS(3, 4, 4, emissions=IdentityEmissions())
    fitted = SLDSFitted(SLDSGuide(model), params, SCALE)
    folded = SLDSSlotDynamics.from_fitted(fitted)
    raw = SLDSSlotDynamics(params, SCALE, RecurrentTransitions())
    shift = jnp.asarray(SCALE * params.d)
    mean, cov = folded.predict(jnp.asarray(MEAN), jnp.asarray(COV))
    raw_mean, raw_cov = raw.predict(jnp.asarray(MEAN) - shift, jnp.asarray(COV))
    np.testing.assert_allclose(mean, raw_mean + shift, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cov, raw_cov, rtol=0, atol=1e-12)
    assert folded.transitions == RecurrentTransitions() and folded.scale == tuple(SCALE)
    general = SLDSFitted(SLDSGuide(SLDS(3, 4, 4, emissions=GeneralEmissions())), params, SCALE)
    with pytest.raises(ValueError, match="fitted: GeneralEmissions: the latent state is not the observation"):
        SLDSSlotDynamics.from_fitted(general)
    with pytest.raises(ValueError, match="3 dims"):
        SLDSSlotDynamics.from_fitted(SLDSFitted(SLDSGuide(SLDS(3, 3, 3, emissions=None)), params, SCALE))


# --------------------------------------------------------------------------------------------------
# Bad input


def _bad_params(**fields) -> SLDSParams:
    return three_modes("recurrent")._replace(**fields)


def _two_absorbing_modes() -> SLDSParams:
    """A stationary chain that never leaves its first mode: two stationary distributions."""
    eye4 = np.broadcast_to(np.eye(4), (2, 4, 4))
    return make_params(eye4, np.zeros((2, 4)), eye4, np.where(np.eye(2) > 0, 0.0, -np.inf))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"params": _bad_params(A=np.zeros((3, 3, 3)))}, r"params\.A must have shape \(3, 4, 4\)"),
        ({"params": _bad_params(R=np.zeros((3, 2)))}, r"params\.R must have shape"),
        ({"params": _bad_params(b=np.full((3, 4), np.nan))}, r"params\.b has a non-finite"),
        ({"params": _bad_params(trans_logits=np.full((3, 3), -np.inf))}, r"params\.trans_logits has a non-finite"),
        ({"params": _bad_params(Q=-np.broadcast_to(np.eye(4), (3, 4, 4)))}, r"params\.Q\[0\] is not"),
        ({"params": _two_absorbing_modes(), "transitions": StationaryTransitions()}, r"params\.trans_logits: .*unique"),
        ({"params": (1, 2)}, r"params must be SLDSParams"),
        ({"scale": np.ones(3)}, r"scale must have shape \(4,\)"),
        ({"scale": np.array([1.0, 1.0, 0.0, 1.0])}, r"scale must be positive"),
        ({"scale": np.array([1.0, 1.0, np.inf, 1.0])}, r"scale must be positive and finite"),
        ({"transitions": "sticky"}, r"transitions must be a transitions part"),
        ({"velocity_std": 0.0}, r"velocity_std must be positive"),
        ({"origin": (1.0, 2.0, 3.0)}, r"origin must be 2 finite"),
        ({"heading": np.nan}, r"heading must be finite"),
        ({"points_per_axis": 1}, r"points_per_axis must be an integer >= 2"),
    ],
)
def test_bad_input_raises_naming_the_argument(kwargs, match):
    args = {"params": three_modes("recurrent"), "scale": SCALE, "transitions": RecurrentTransitions(), **kwargs}
    with pytest.raises(ValueError, match=match):
        SLDSSlotDynamics(**args)


def test_states_of_the_wrong_size_raise():
    dyn = SLDSSlotDynamics(three_modes("recurrent"), SCALE, RecurrentTransitions())
    with pytest.raises(ValueError, match=r"state must be \[\.\.\., 4\]"):
        dyn.predict(jnp.zeros((3, 2)), jnp.eye(2)[None].repeat(3, 0))
    with pytest.raises(ValueError, match=r"covariance must be \[\.\.\., 4, 4\]"):
        dyn.predict(jnp.zeros((3, 4)), jnp.eye(3)[None].repeat(3, 0))
    with pytest.raises(ValueError, match=r"state must be"):
        dyn.transition(jnp.zeros(2))
