"""Writing a new model variant, as a user does it: a sub-model defined in this file alone — no library
edit — plugs into the trajectory model (as the rSLDS's dynamics) and into the scene model (as the
hidden pedestrians' dynamics), and is fitted by the library's own Laplace-EM guide (exact EM on the
observed state, Laplace-EM on a latent one), by SVI and by the comparison runner; and a swap of the
rSLDS's transitions for input-driven ones.

The sub-model is a constant-turn-rate dynamics: state ``[x, y, vx, vy]`` (metres, m/s); per step the
velocity turns by ``omega dt`` and the position moves along it, plus white-noise acceleration. In the
rSLDS each discrete intent k has its own turn rate ``omega_k`` (a sample site with a Normal prior) and
acceleration noise; in the scene the slots turn at one fixed rate.
"""

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import optax
import pytest
from numpyro import handlers
from numpyro.infer import SVI, Trace_ELBO
from numpyro.infer.autoguide import AutoDelta
from numpyro.infer.initialization import init_to_value
from numpyro.infer.util import log_density

from navsds.datasets.synthetic import generate_scene
from navsds.evaluation.compare import ModelSpec, register_model, run_comparison
from navsds.inference.cavi import CAVI
from navsds.inference.collapsed import MarginalARHMM, observed_log_likelihood
from navsds.inference.forecast import predict
from navsds.inference.guides.laplace_em import SLDSGuide
from navsds.inference.slot_filter import SlotFilter
from navsds.models.association import PedestrianSlots
from navsds.models.scene import SceneModel, scene_inputs
from navsds.models.slds import SLDS
from navsds.models.slds_emissions import IdentityEmissions
from navsds.models.slds_linear_dynamics import LinearGaussianDynamics
from navsds.models.slds_params import SLDSParams
from navsds.models.slds_transitions import RecurrentTransitions, StationaryTransitions


@dataclass(frozen=True)
class ConstantTurnRate(LinearGaussianDynamics):
    """``v_t = Rot(omega dt) v_{t-1}``, ``p_t = p_{t-1} + dt v_t``, plus white-noise acceleration.

    As rSLDS dynamics (``sample`` / ``site_values``, all that
    :class:`~navsds.models.slds_linear_dynamics.LinearGaussianDynamics` asks: its generic M-step
    fits the sites): per state a turn rate ``turn_rate`` ~ N(0, turn_scale^2) rad/s and an
    acceleration noise ``accel_std`` ~ LogNormal(log accel_std, 0.5) m/s^2; the initial state ~
    N(0, diag(init_var)). As slot dynamics (``initial`` / ``predict`` / ``transition``, the
    :class:`~navsds.models.association.Dynamics` protocol): the fixed ``turn_rate``.
    """

    dt: float = 0.1
    turn_rate: float = 0.0
    accel_std: float = 0.5
    velocity_std: float = 1.0
    turn_scale: float = 1.0
    init_var: tuple[float, float, float, float] = (100.0, 100.0, 25.0, 25.0)
    state_dim: int = field(default=4, init=False)

    def matrices(self, omega: jax.Array, accel_std: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(F [..., 4, 4], Q [..., 4, 4]) for turn rates ``omega`` [...] rad/s and noise [...] m/s^2."""
        dt = self.dt
        c, s = jnp.cos(omega * dt), jnp.sin(omega * dt)
        rot = jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)
        eye = jnp.broadcast_to(jnp.eye(2), rot.shape)
        top, bottom = jnp.concatenate([eye, dt * rot], -1), jnp.concatenate([jnp.zeros_like(rot), rot], -1)
        f = jnp.concatenate([top, bottom], -2)
        i2 = jnp.eye(2)
        wiener = jnp.block([[dt**3 / 3 * i2, dt**2 / 2 * i2], [dt**2 / 2 * i2, dt * i2]])
        return f, accel_std[..., None, None] ** 2 * wiener

    # --- the rSLDS dynamics protocol ---

    def sample(self, num_states: int, latent_dim: int):
        if latent_dim != 4:
            raise ValueError(f"ConstantTurnRate needs latent_dim 4 ([x, y, vx, vy]), got {latent_dim}")
        with numpyro.plate("states", num_states):
            omega = numpyro.sample("turn_rate", dist.Normal(0.0, self.turn_scale))
            accel = numpyro.sample("accel_std", dist.LogNormal(jnp.log(self.accel_std), 0.5))
        f, q = self.matrices(omega, accel)
        init_cov = jnp.broadcast_to(jnp.diag(jnp.asarray(self.init_var)), (num_states, 4, 4))
        return jnp.zeros((num_states, 4)), init_cov, f, jnp.zeros((num_states, 4)), q

    def site_values(self, params: SLDSParams) -> dict[str, jax.Array]:
        return {
            "turn_rate": jnp.arctan2(params.A[:, 3, 2], params.A[:, 2, 2]) / self.dt,
            "accel_std": jnp.sqrt(params.Q[:, 3, 3] / self.dt),
        }

    # --- the slot dynamics protocol ---

    def _fixed(self) -> tuple[jax.Array, jax.Array]:
        return self.matrices(jnp.asarray(self.turn_rate), jnp.asarray(self.accel_std))

    def initial(self, mean: jax.Array, cov: jax.Array) -> tuple[jax.Array, jax.Array]:
        """A position belief ([..., 2], [..., 2, 2]) lifted to the state: velocity 0 +- velocity_std."""
        vel = jnp.broadcast_to(self.velocity_std**2 * jnp.eye(2, dtype=cov.dtype), cov.shape)
        top = jnp.concatenate([cov, jnp.zeros_like(cov)], -1)
        bottom = jnp.concatenate([jnp.zeros_like(cov), vel], -1)
        return jnp.concatenate([mean, jnp.zeros_like(mean)], -1), jnp.concatenate([top, bottom], -2)

    def predict(self, mean: jax.Array, cov: jax.Array) -> tuple[jax.Array, jax.Array]:
        f, q = self._fixed()
        return mean @ f.T, f @ cov @ f.T + q

    def transition(self, state: jax.Array) -> dist.Distribution:
        f, q = self._fixed()
        return dist.MultivariateNormal(state @ f.T, covariance_matrix=q)


TRUE_TURN_RATES = np.array([-1.0, 0.8])  # rad/s: a right and a left turn


def turning_model() -> SLDS:
    # the agent's state is observed (the observed-state rSLDS: an ARHMM), intents are sticky
    return SLDS(
        num_states=2,
        latent_dim=4,
        emissions=None,
        transitions=StationaryTransitions(stickiness=50.0),
        dynamics=ConstantTurnRate(),
    )


def sample_turning_agents(model: SLDS, num_sequences: int = 6, num_steps: int = 60, seed: int = 0) -> jax.Array:
    """[B, T, 4] states sampled from ``model`` with the true turn rates and a sticky switch."""
    truth = {
        "slds/pi0": jnp.array([0.5, 0.5]),
        "slds/P": jnp.array([[0.97, 0.03], [0.03, 0.97]]),
        "slds/dynamics/turn_rate": jnp.asarray(TRUE_TURN_RATES),
        "slds/dynamics/accel_std": jnp.array([0.3, 0.3]),
    }
    run = handlers.seed(handlers.substitute(model, data=truth), jax.random.PRNGKey(seed))
    trace = handlers.trace(run).get_trace(num_sequences=num_sequences, num_steps=num_steps)
    return jnp.swapaxes(trace["slds/x"]["value"], 0, 1), truth


@pytest.fixture(scope="module")
def turning():
    model = turning_model()
    x, truth = sample_turning_agents(model)
    return model, x, truth


def test_the_new_dynamics_samples_turning_agents_inside_the_rslds(turning):
    _, x, _ = turning
    assert x.shape == (6, 60, 4) and bool(jnp.all(jnp.isfinite(x)))
    # the heading of the velocity turns at one of the two true rates from step to step
    heading = np.unwrap(np.arctan2(np.asarray(x[..., 3]), np.asarray(x[..., 2])), axis=1)
    rates = np.diff(heading, axis=1) / 0.1
    near = np.min(np.abs(rates[..., None] - TRUE_TURN_RATES), axis=-1)
    assert np.median(near) < 0.2


def test_svi_recovers_the_turn_rates_of_the_new_dynamics(turning):
    slds, x, truth = turning
    # z summed out inside the model by the forward algorithm: numpyro's SVI then needs no enumeration
    model = MarginalARHMM(slds)
    # a start that breaks the two intents' symmetry (equal rates are a saddle), far from the truth
    start = {"slds/dynamics/turn_rate": jnp.array([-0.2, 0.2])}
    guide = AutoDelta(model, init_loc_fn=init_to_value(values=start))
    result = SVI(model, guide, optax.adam(0.05), Trace_ELBO()).run(jax.random.PRNGKey(1), 400, x, progress_bar=False)
    assert result.losses[-1] < result.losses[0]
    fit = guide.median(result.params)
    np.testing.assert_allclose(np.sort(np.asarray(fit["slds/dynamics/turn_rate"])), np.sort(TRUE_TURN_RATES), atol=0.1)
    # the MAP fit explains the data at least as well as the parameters that generated it
    assert float(log_density(model, (x,), {}, fit)[0]) >= float(log_density(model, (x,), {}, truth)[0]) - 1.0


def test_the_new_dynamics_drives_the_hidden_pedestrians_of_the_scene_model():
    # scene 0: pedestrian 14, hidden ahead of the parked car 6, steps out into the road from step 43
    scene = generate_scene(0, 0)
    model = SceneModel(PedestrianSlots(dynamics=ConstantTurnRate(turn_rate=0.3)), num_objects=8)
    inputs, truth = scene_inputs(scene, model)
    out = jax.tree_util.tree_map(np.asarray, jax.jit(SlotFilter(model).run)(inputs))
    assert out.mean.shape[-1] == 2 and np.isfinite(out.elbo).all()
    seen = np.flatnonzero((truth.slot_agent == 14).any(1))
    slot = int(np.argmax(out.p_exists[seen[0]]))
    assert out.p_exists[seen[0], slot] > 0.99
    err = np.linalg.norm(out.mean[seen[:20], slot] - scene.tracks.positions[14, seen[:20]], axis=1)
    assert err.max() < 0.1


# --- the library's own guide fits the new sub-model ---------------------------------------------


@pytest.fixture(scope="module")
def turning_em(turning):
    slds, x, _ = turning
    # the observed-state rSLDS: q(x) is the data, so each Laplace-EM sweep is an exact EM iteration
    # (forward-backward, then every part's M-step: the new dynamics' by the generic L-BFGS one)
    guide = SLDSGuide(slds, init_restarts=2)
    return guide, CAVI(slds, guide).run(jax.random.PRNGKey(2), 25, x, progress_bar=False)


def test_the_library_guide_fits_the_new_dynamics_and_recovers_the_turn_rates(turning, turning_em):
    slds, x, truth = turning
    _, result = turning_em
    losses = np.asarray(result.losses)
    assert np.all(np.diff(losses) <= 1e-6 * np.abs(losses[1:]))  # EM: -log p(x, θ) never rises
    fit = slds.dynamics.site_values(result.state.params)  # the part's own sites at the fitted point
    np.testing.assert_allclose(np.sort(np.asarray(fit["turn_rate"])), np.sort(TRUE_TURN_RATES), atol=0.1)
    np.testing.assert_allclose(np.asarray(fit["accel_std"]), 0.3, rtol=0.15)

    # the fit explains the data at least as well as the parameters that generated it
    def log_joint(params):
        return float(jnp.sum(observed_log_likelihood(slds, params, x)) + slds.log_prior(params))

    assert log_joint(result.state.params) >= log_joint(MarginalARHMM(slds).params(truth)) - 1.0


def test_the_library_guide_fits_the_new_dynamics_behind_noisy_observations(turning):
    """The same dynamics as the latent state of identity emissions, y = x + noise of 0.05 m and m/s:
    Laplace-EM (q(x) Gaussian, q(z) by forward-backward) recovers the turn rates from y alone."""
    observed, x, _ = turning
    slds = SLDS(2, 4, dynamics=observed.dynamics, transitions=observed.transitions,
                emissions=IdentityEmissions(noise_var=0.05**2))
    y = x + 0.05 * jax.random.normal(jax.random.PRNGKey(3), x.shape)
    result = CAVI(slds, SLDSGuide(slds, init_restarts=2)).run(jax.random.PRNGKey(2), 25, y, progress_bar=False)
    fit = slds.dynamics.site_values(result.state.params)
    np.testing.assert_allclose(np.sort(np.asarray(fit["turn_rate"])), np.sort(TRUE_TURN_RATES), atol=0.15)
    np.testing.assert_allclose(np.sqrt(result.state.params.obs_var), 0.05, rtol=0.3)


# --- a swap: input-driven transitions ---------------------------------------------------------------


def signalled_model() -> SLDS:
    # the turning rSLDS with its switches driven by an input: u_t = +1 for "turn right", -1 for "left"
    return SLDS(
        num_states=2,
        latent_dim=4,
        emissions=None,
        transitions=RecurrentTransitions(input_dim=1, logit_scale=3.0, weight_scale=3.0),
        dynamics=ConstantTurnRate(),
    )


def test_input_driven_transitions_are_a_swap_fitted_and_steered_by_their_inputs(turning):
    _, _, truth = turning
    model = signalled_model()
    rng = np.random.default_rng(4)
    flips = rng.random((8, 60)) < 0.05
    u = jnp.asarray(np.where(np.cumsum(flips, axis=1) % 2 == 0, 1.0, -1.0)[..., None] * rng.choice([-1, 1], (8, 1, 1)))
    sites = {
        "slds/pi0": truth["slds/pi0"],
        "slds/log_P": jnp.zeros((2, 2)),
        "slds/R": jnp.zeros((2, 4)),
        "slds/r": jnp.zeros(2),
        "slds/W": jnp.array([[3.0], [-3.0]]),  # u = +1: state 0 (the right turn), u = -1: state 1
        "slds/dynamics/turn_rate": truth["slds/dynamics/turn_rate"],
        "slds/dynamics/accel_std": truth["slds/dynamics/accel_std"],
    }
    run = handlers.seed(handlers.substitute(model, data=sites), jax.random.PRNGKey(5))
    x = jnp.swapaxes(handlers.trace(run).get_trace(num_sequences=8, num_steps=60, inputs=u)["slds/x"]["value"], 0, 1)
    guide = SLDSGuide(model, init_restarts=2)
    fit = CAVI(model, guide).run(jax.random.PRNGKey(6), 25, x, inputs=u, progress_bar=False).state.params
    rates = np.asarray(model.dynamics.site_values(fit)["turn_rate"])
    right = int(np.argmin(rates))  # the fitted state that turns right
    np.testing.assert_allclose(rates[right], TRUE_TURN_RATES[0], atol=0.1)
    # the input's pull towards the right turn, W_right - W_left (logits are identified up to a shift)
    assert 4.0 < float(fit.W[right, 0] - fit.W[1 - right, 0]) < 8.0
    # forecasts follow the planned inputs: a left signal over the next second turns the heading left
    context, future = x[:, :20], jnp.concatenate([u[:, :20], jnp.full((8, 10, 1), -1.0)], axis=1)
    paths = predict(jax.random.PRNGKey(7), guide, fit, context, 10, num_samples=50, inputs=future)
    end = np.asarray(paths[:, :, -1, 2] + 1j * paths[:, :, -1, 3])  # [A, S] the last velocity
    start = np.asarray(context[:, -1, 2] + 1j * context[:, -1, 3])[:, None]
    assert np.mean(np.angle(end / start)) > 0.4  # 0.8 rad/s, from the first or second step on


def turning_spec(train, test=None):
    """The user's variant as a comparison model: z summed out inside the model, so every algorithm
    scores one log joint; the library's Laplace-EM guide (exact EM on the observed state) is the
    MAP-EM row, and its initialisation is every algorithm's start."""
    model = MarginalARHMM(turning_model())
    # four segmentation restarts, the best kept: on a few short sequences one segmentation can leave a
    # state no sequence starts in, whose pi0 EM then never raises from 0 (SVI can)
    guide = SLDSGuide(model.slds, init_restarts=4)

    def pointwise(values, args):
        return observed_log_likelihood(model.slds, model.params(values), args[0])

    return ModelSpec(
        name="turning_rslds",
        model=model,
        train_args=(train,),
        test_args=None if test is None else (test,),
        pointwise_log_likelihood=pointwise,
        algorithms=("map_em", "svi_delta", "svi_normal"),
        cavi_guide=lambda point_estimate: guide,
        init_values=lambda key: guide.site_values(guide.init(key, train)),
    )


def test_the_comparison_runner_fits_the_new_variant(turning):
    _, x, _ = turning
    register_model("turning_rslds", turning_spec)
    # two rows keep the test short (each algorithm compiles its fit and its scores); the spec offers
    # svi_normal too, which `navsds compare`-style runs include by default
    result = run_comparison(
        "turning_rslds", x[:4], x[4:], ["map_em", "svi_delta"], seed=0, cavi_steps=20, svi_steps=1500,
        num_checkpoints=3, num_draws=100, num_elbo_particles=50,
    )  # fmt: skip
    rows = {row["algorithm"]: row for row in result.table()}
    assert set(rows) == {"map_em", "svi_delta"}
    assert all(row["status"] == "ok" and np.isfinite(row["heldout_ll"]) for row in rows.values())
    # one ELBO definition: the guide's own loss is numpyro's score of its bound guide
    np.testing.assert_allclose(rows["map_em"]["loss_own"], rows["map_em"]["neg_elbo_mc"], rtol=1e-8)
    # two MAP fits of one objective from starts of one kind meet near the same optimum
    assert abs(rows["svi_delta"]["loss_own"] - rows["map_em"]["loss_own"]) < 2.0
    for name in ("map_em", "svi_delta"):
        rates = np.sort(np.asarray(result[name].draws["slds/dynamics/turn_rate"]).reshape(-1, 2).mean(0))
        np.testing.assert_allclose(rates, np.sort(TRUE_TURN_RATES), atol=0.15)
