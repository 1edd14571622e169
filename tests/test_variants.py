"""Writing a new model variant, as a user does it: a sub-model defined in this file alone — no library
edit — plugs into the trajectory model (as the rSLDS's dynamics) and into the scene model (as the
hidden pedestrians' dynamics), and is fitted with SVI and with the comparison runner.

The sub-model is a constant-turn-rate dynamics: state ``[x, y, vx, vy]`` (metres, m/s); per step the
velocity turns by ``omega dt`` and the position moves along it, plus white-noise acceleration. In the
rSLDS each discrete intent k has its own turn rate ``omega_k`` (a sample site with a Normal prior) and
acceleration noise; in the scene the slots turn at one fixed rate.
"""

from dataclasses import dataclass, field
from typing import NamedTuple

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
from navsds.evaluation.compare import ModelSpec, enumerated_log_joint, register_model, run_comparison
from navsds.evaluation.compare_rslds import MarginalARHMM
from navsds.inference.cavi import CAVI
from navsds.inference.guides.slds import observed_log_likelihood
from navsds.inference.hmm import forward_backward
from navsds.inference.slot_filter import SlotFilter
from navsds.models.association import PedestrianSlots
from navsds.models.scene import SceneModel, scene_inputs
from navsds.models.slds import SLDS, SLDSParams, Transitions, dynamics_log_lik


@dataclass(frozen=True)
class ConstantTurnRate:
    """``v_t = Rot(omega dt) v_{t-1}``, ``p_t = p_{t-1} + dt v_t``, plus white-noise acceleration.

    As rSLDS dynamics (``sample`` / ``site_values``, the protocol of
    :class:`~navsds.models.slds.AffineGaussianDynamics`): per state a turn rate ``turn_rate`` ~
    N(0, turn_scale^2) rad/s and an acceleration noise ``accel_std`` ~ LogNormal(log accel_std, 0.5)
    m/s^2; the initial state ~ N(0, diag(init_var)). As slot dynamics (``initial`` / ``predict`` /
    ``transition``, the :class:`~navsds.models.association.Dynamics` protocol): the fixed ``turn_rate``.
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
        transitions=Transitions("stationary", stickiness=50.0),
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


# --- a CAVI guide for the new sub-model ------------------------------------------------------------


class TurningState(NamedTuple):
    """Point parameters of the turning ARHMM: log pi0 [K], log P [K, K], turn rates [K] rad/s,
    acceleration noise [K] m/s^2."""

    log_init: jax.Array
    log_trans: jax.Array
    turn_rate: jax.Array
    accel_std: jax.Array


def _newton_step(objective, value: jax.Array) -> jax.Array:
    """One damped Newton step up a scalar ``objective``: the full step or a half, quarter or eighth
    of it, whichever is best — or ``value`` itself if none improves (so a sweep never goes down)."""
    g, h = jax.grad(objective)(value), jax.hessian(objective)(value)
    step = jnp.where(h < 0, -g / h, 0.0)
    candidates = jnp.stack([value] + [value + step / 2**i for i in range(4)])
    scores = jax.vmap(objective)(candidates)
    return candidates[jnp.argmax(jnp.where(jnp.isfinite(scores), scores, -jnp.inf))]


@dataclass(frozen=True)
class TurningEMGuide:
    """MAP-EM for the observed-state rSLDS with :class:`ConstantTurnRate` dynamics and stationary
    transitions, as a CAVI guide of :class:`~navsds.evaluation.compare_rslds.MarginalARHMM`.

    A sweep: q(z) exact by forward-backward; then each parameter block to its maximum of
    E_q[log p(x, z | θ)] + log p(θ): pi0 and P closed form (Dirichlet MAP), each turn rate by a grid
    over (-pi/dt, pi/dt) refined by Newton (kept only where it improves), each noise scale by Newton
    in log sigma (the objective is concave there). Every block step improves, so log p(x, θ) — the ELBO
    of a point estimate with q(z) exact — never decreases.
    """

    model: MarginalARHMM
    grid_size: int = 2001

    @property
    def dynamics(self) -> ConstantTurnRate:
        return self.model.slds.dynamics

    def site_values(self, state: TurningState) -> dict[str, jax.Array]:
        name = self.model.name
        return {
            f"{name}/pi0": jnp.exp(state.log_init),
            f"{name}/P": jnp.exp(state.log_trans),
            f"{name}/dynamics/turn_rate": state.turn_rate,
            f"{name}/dynamics/accel_std": state.accel_std,
        }

    def params(self, state: TurningState) -> SLDSParams:
        # the model assembles its own parameters from the sites: no second copy of ConstantTurnRate.sample
        return self.model.params(self.site_values(state))

    def init(self, rng_key: jax.Array, obs: jax.Array, mask: jax.Array | None = None) -> TurningState:
        k = self.model.slds.num_states
        spread = jnp.sort(0.5 * jax.random.normal(rng_key, (k,)))
        sticky = jnp.log(jnp.full((k, k), 0.1 / max(k - 1, 1)) + (0.9 - 0.1 / max(k - 1, 1)) * jnp.eye(k))
        return TurningState(jnp.full(k, -jnp.log(k)), sticky, spread, jnp.full(k, self.dynamics.accel_std))

    def elbo(self, state: TurningState, obs: jax.Array, mask: jax.Array | None = None) -> jax.Array:
        params = self.params(state)
        return jnp.sum(observed_log_likelihood(self.model.slds, params, obs, mask)) + self.model.slds.log_prior(params)

    def _block_objective(self, dyn: ConstantTurnRate, weights: jax.Array, prev: jax.Array, now: jax.Array):
        """θ_k -> E_q[log p(x_t | x_{t-1}, z_t = k)] + log p(θ_k) for one state's weights [B, T-1]."""

        def objective(omega: jax.Array, log_sigma: jax.Array) -> jax.Array:
            f, q = dyn.matrices(omega, jnp.exp(log_sigma))
            resid = now - jnp.einsum("ij,btj->bti", f, prev)
            ll = jax.scipy.stats.multivariate_normal.logpdf(resid, jnp.zeros(4), q)
            prior = jax.scipy.stats.norm.logpdf(omega, 0.0, dyn.turn_scale)
            # LogNormal density of sigma itself (the model's site), not of log sigma
            prior += jax.scipy.stats.norm.logpdf(log_sigma, jnp.log(dyn.accel_std), 0.5) - log_sigma
            return jnp.sum(weights * ll) + prior

        return objective

    def update(self, state: TurningState, obs: jax.Array, mask: jax.Array | None = None) -> TurningState:
        slds, dyn = self.model.slds, self.dynamics
        valid = jnp.ones(obs.shape[:2], bool) if mask is None else jnp.asarray(mask, bool)
        params = self.params(state)
        post = jax.vmap(lambda x, v: forward_backward(state.log_init, state.log_trans, dynamics_log_lik(params, x), v))(
            obs, valid
        )
        tr = slds.transitions
        k = slds.num_states
        first = post.marginals[:, 0].sum(0) + tr.concentration - 1.0
        log_init = jnp.log(first / first.sum())
        counts = post.pairwise.sum((0, 1)) + tr.concentration - 1.0 + tr.stickiness * jnp.eye(k)
        log_trans = jnp.log(counts / counts.sum(-1, keepdims=True))
        prev, now = obs[:, :-1], obs[:, 1:]
        grid = jnp.linspace(-jnp.pi / dyn.dt, jnp.pi / dyn.dt, self.grid_size)

        def one_state(weights, omega, sigma):
            objective = self._block_objective(dyn, weights, prev, now)
            log_sigma = jnp.log(sigma)
            # the turn rate: the better of the old value and the grid's best refined by Newton
            on_grid = jax.vmap(lambda w: objective(w, log_sigma))(grid)
            cand = grid[jnp.argmax(on_grid)]
            for _ in range(3):
                cand = _newton_step(lambda w: objective(w, log_sigma), cand)
            omega = jnp.where(objective(cand, log_sigma) > objective(omega, log_sigma), cand, omega)
            # the noise scale: Newton in log sigma, where the objective is concave
            for _ in range(8):
                log_sigma = _newton_step(lambda v: objective(omega, v), log_sigma)
            return omega, jnp.exp(log_sigma)

        weights = jnp.moveaxis(post.marginals[:, 1:] * valid[:, 1:, None], -1, 0)  # [K, B, T-1]
        omega, sigma = jax.vmap(one_state)(weights, state.turn_rate, state.accel_std)
        return TurningState(log_init, log_trans, omega, sigma)

    def bind(self, state: TurningState):
        sites = self.site_values(state)
        # the event dims of the model's sites: the per-state ones sit in its "states" plate
        per_state = ("slds/dynamics/turn_rate", "slds/dynamics/accel_std")

        def guide(obs=None, mask=None):
            for name, value in sites.items():
                numpyro.sample(name, dist.Delta(value, event_dim=0 if name in per_state else jnp.ndim(value)))

        return guide


@pytest.fixture(scope="module")
def turning_em(turning):
    slds, x, _ = turning
    model = MarginalARHMM(slds)
    guide = TurningEMGuide(model)
    result = CAVI(model, guide).run(jax.random.PRNGKey(2), 25, x, progress_bar=False)
    return model, guide, result


def test_the_new_guide_climbs_and_recovers_the_turn_rates(turning, turning_em):
    _, x, truth = turning
    model, _, result = turning_em
    losses = np.asarray(result.losses)
    assert np.all(np.diff(losses) <= 1e-6 * np.abs(losses[1:]))  # EM: -log p(x, θ) never rises
    fit = np.sort(np.asarray(result.state.turn_rate))
    np.testing.assert_allclose(fit, np.sort(TRUE_TURN_RATES), atol=0.1)
    np.testing.assert_allclose(np.asarray(result.state.accel_std), 0.3, rtol=0.15)
    log_joint_truth = float(enumerated_log_joint(model.slds)(truth, (x,)))
    assert -losses[-1] >= log_joint_truth - 1.0


def test_the_new_guide_is_scored_by_numpyro_on_the_same_elbo(turning, turning_em):
    _, x, _ = turning
    model, guide, result = turning_em
    # a point estimate: the guide's Deltas make Trace_ELBO's loss -log p(x, θ̂), deterministic
    numpyro_loss = Trace_ELBO().loss(jax.random.PRNGKey(0), {}, model, guide.bind(result.state), x)
    np.testing.assert_allclose(numpyro_loss, -guide.elbo(result.state, x), rtol=1e-10)
    # and the marginal model's log joint is the SLDS's own with z enumerated by funsor
    values = guide.site_values(result.state)
    np.testing.assert_allclose(-numpyro_loss, enumerated_log_joint(model.slds)(values, (x,)), rtol=1e-9)


def turning_spec(train, test=None):
    """The user's variant as a comparison model: z summed out inside the model, so every algorithm
    scores one log joint; the new CAVI guide is the MAP-EM row."""
    model = MarginalARHMM(turning_model())
    guide = TurningEMGuide(model)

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
