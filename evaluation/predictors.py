"""The trajectory predictors of the paper's Table 1 behind one interface: fit on training tracks,
then predict, for test agents observed over their first ``context`` steps, a per-step Gaussian
mixture (:class:`~navsds.models.trajectory_mixture.TrajectoryMixture`) over the rest of the track.

- :class:`GMMPredictor` — a Gaussian mixture over whole future trajectories (steps 1..T-1 of each
  agent's egocentric frame), closed-form CAVI; the same mixture for every agent.
- :class:`ConditionalGMMPredictor` — the paper's cGMM: a diagonal base GMM whose weights, means and
  log standard deviations shift linearly with the agent's initial pose in the ego's frame.
- :class:`SLDSPredictor` — an (r)SLDS over the kinematic state (position and velocity per step),
  fitted by :func:`~navsds.inference.slds_fit.fit_kinematic_slds`; prediction is the posterior over
  (z_C, x_C) after ``context`` steps, then ``num_samples`` sampled futures, summarised per step by a
  fitted mixture (the paper's protocol).

Predictors are frozen dataclasses of hyperparameters; ``fit`` returns the fitted state (no hidden
mutable state), ``predict`` takes it. Data travel as a
:class:`~navsds.evaluation.trajectory_splits.TrajectorySet`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from navsds.evaluation.summaries import summarise_samples
from navsds.evaluation.trajectory_splits import TrajectorySet
from navsds.inference.cavi import CAVI
from navsds.inference.guides.conditional_gmm import fit_svi
from navsds.inference.guides.gmm import GMMGuide
from navsds.inference.slds_fit import SLDSFitted, fit_kinematic_slds, kinematic_state
from navsds.models.conditional import ConditionalGMM, FeatureScaling, standardise
from navsds.models.mixtures import GMM, MixtureParams, empirical_prior, flatten_future, step_mixture
from navsds.models.slds_emissions import IdentityEmissions
from navsds.models.slds_transitions import RecurrentTransitions, SLDSTransitions, Transitions
from navsds.models.trajectory_mixture import TrajectoryMixture, mixture_mode
from navsds.numerics import flat_random


class Prediction(NamedTuple):
    """A predictor's output for A test agents.

    Attributes:
        mixture: per-step mixtures over steps ``first_step .. first_step + H - 1`` ([A, H, K, ...]).
        first_step: the first predicted step (the context length C).
        samples: [A, S, H, 2] sampled future positions (sample-based predictors), else None.
        step_mixtures: True when each step's mixture is fitted on its own (a summary of samples), so no
            component is a trajectory; False when component k is one trajectory at every step.
    """

    mixture: TrajectoryMixture
    first_step: int
    samples: jax.Array | None = None
    step_mixtures: bool = False


def _check_context(context: int, steps: int) -> None:
    if not 1 <= context < steps:
        raise ValueError(f"context must be in [1, {steps - 1}] for tracks of {steps} steps, got {context}")


def sample_trajectories(
    rng_key: jax.Array, params: MixtureParams, num_samples: int, steps: int, num_agents: int | None = None
) -> jax.Array:
    """[A, S, H, 2] position paths drawn from trajectory mixtures over H steps of 2-D positions:
    per-agent ``params`` (log weights [A, K], means [A, K, H*2], covariances [A, K, H*2, H*2] full or
    [A, K, H*2] diagonal), or one unconditional mixture (no agent axis) shared by ``num_agents``."""
    shared = params.log_weights.ndim == 1
    if shared:
        if num_agents is None:
            raise ValueError("num_agents is needed for an unconditional mixture")
        params = MixtureParams(*(None if v is None else v[None] for v in params))
    a = params.log_weights.shape[0]
    draws_per = num_samples * (num_agents if shared else 1)
    k_z, k_x = jax.random.split(rng_key)
    z = flat_random.categorical(k_z, params.log_weights[:, None, :], shape=(a, draws_per))  # [A, S]
    mean = jnp.take_along_axis(params.means, z[..., None], axis=1)  # [A, S, D]
    noise = flat_random.normal(k_x, mean.shape, mean.dtype)
    if params.covariances.ndim == params.means.ndim + 1:
        chol = jnp.linalg.cholesky(params.covariances) if params.scale_tril is None else params.scale_tril

        # one component at a time, so memory stays [A, S, D] (gathering a factor per draw would be
        # [A, S, D, D]: gigabytes for 90-step futures)
        def add_component(acc, k):
            shaped = jnp.einsum("ade,ase->asd", chol[:, k], noise)
            return acc + jnp.where((z == k)[..., None], shaped, 0.0), None

        draws, _ = jax.lax.scan(add_component, mean, jnp.arange(params.log_weights.shape[-1]))
    else:
        std = jnp.sqrt(jnp.take_along_axis(params.covariances, z[..., None], axis=1))
        draws = mean + std * noise
    out_agents = num_agents if shared else a
    return draws.reshape(out_agents, num_samples, steps, 2)


def _mixture_prediction(
    params: MixtureParams,
    steps: int,
    fit_from: int,
    context: int,
    num_samples: int,
    rng_key: jax.Array,
    num_agents: int,
) -> Prediction:
    """Per-step marginals (and optionally sampled paths) of trajectory mixtures over steps
    ``fit_from..`` — per-agent ``params`` or one shared by ``num_agents`` — cut to the steps after
    the ``context``. A shared mixture is broadcast only after the per-step reduction (a full
    covariance over 90 steps is 260 kB per component, too much to copy per agent)."""
    if context < fit_from:
        raise ValueError(f"context ({context}) must be >= the first modelled step ({fit_from})")
    cut = context - fit_from
    mix = step_mixture(params, steps)
    if params.log_weights.ndim == 1:
        mix = TrajectoryMixture(*(jnp.broadcast_to(v, (num_agents, *v.shape)) for v in mix))
    mix = TrajectoryMixture(*(v[:, cut:] for v in mix))
    samples = None
    if num_samples > 0:
        samples = sample_trajectories(rng_key, params, num_samples, steps, num_agents)[:, :, cut:]
    return Prediction(mix, context, samples)


@dataclass(frozen=True)
class GMMPredictor:
    """Unconditional mixture over future positions (steps ``fit_from..T-1``), fitted by CAVI with
    restarts (the paper's GMM: ``fit_from = 1`` in the frame of the first step).

    It sees nothing of the test agent beyond its frame, so a longer context changes only which steps
    are scored: ``predict`` returns the marginals of steps ``context..T-1`` (and ``num_samples``
    paths drawn from the mixture, when positive).
    """

    num_components: int = 10
    covariance: Literal["full", "diag"] = "full"
    sweeps: int = 100
    restarts: int = 3
    point_estimate: bool = False
    fit_from: int = 1
    num_samples: int = 0

    def fit(self, train: TrajectorySet, rng_key: jax.Array) -> MixtureParams:
        x = flatten_future(jnp.asarray(train.positions), start=self.fit_from)
        model = GMM(empirical_prior(x, self.num_components, self.covariance), self.covariance)
        guide = GMMGuide(model, point_estimate=self.point_estimate)
        state = CAVI(model, guide).run(rng_key, self.sweeps, x, num_restarts=self.restarts, progress_bar=False).state
        return guide.mixture_params(state)

    def predict(self, fitted: MixtureParams, test: TrajectorySet, context: int, rng_key: jax.Array) -> Prediction:
        _check_context(context, test.num_steps)
        return _mixture_prediction(
            fitted, test.num_steps - self.fit_from, self.fit_from, context, self.num_samples, rng_key, test.num_agents
        )


class ConditionalFitted(NamedTuple):
    model: ConditionalGMM
    weights: Any
    scaling: FeatureScaling


@dataclass(frozen=True)
class ConditionalGMMPredictor:
    """The paper's cGMM: a diagonal base mixture (CAVI) whose parameters shift linearly with the
    standardised initial-pose features, the linear layers fitted by MAP (full-batch Adam)."""

    num_components: int = 10
    base_sweeps: int = 100
    restarts: int = 3
    svi_steps: int = 1000
    learning_rate: float = 3e-2
    prior_scale: float = 0.3
    fit_from: int = 1
    num_samples: int = 0

    def fit(self, train: TrajectorySet, rng_key: jax.Array) -> ConditionalFitted:
        if train.features is None:
            raise ValueError("ConditionalGMMPredictor needs train.features (the initial pose in the ego's frame)")
        k_base, k_svi = jax.random.split(rng_key)
        base = GMMPredictor(self.num_components, "diag", self.base_sweeps, self.restarts, fit_from=self.fit_from)
        base = base.fit(train, k_base)
        z, scaling = standardise(train.features)
        model = ConditionalGMM(base, num_features=z.shape[1], prior_scale=self.prior_scale)
        x = flatten_future(jnp.asarray(train.positions), start=self.fit_from)
        fit = fit_svi(
            model, jnp.asarray(z), x, num_steps=self.svi_steps, learning_rate=self.learning_rate, rng_key=k_svi
        )
        return ConditionalFitted(model, fit.weights, scaling)

    def predict(self, fitted: ConditionalFitted, test: TrajectorySet, context: int, rng_key: jax.Array) -> Prediction:
        _check_context(context, test.num_steps)
        if test.features is None:
            raise ValueError("ConditionalGMMPredictor needs test.features")
        z, _ = standardise(test.features, fitted.scaling)
        params = fitted.model.params(fitted.weights, jnp.asarray(z))
        return _mixture_prediction(
            params, test.num_steps - self.fit_from, self.fit_from, context, self.num_samples, rng_key, test.num_agents
        )


@dataclass(frozen=True)
class SLDSPredictor:
    """An rSLDS over the kinematic state (x, y, vx, vy) (:func:`~navsds.inference.slds_fit.kinematic_state`).

    ``emissions="observed"`` (default) is the observed-state variant — the state is the measured
    position and velocity, so the model is a recurrent autoregressive HMM, fitted by exact EM and
    conditioned exactly on the context by the forward filter; ``"latent"`` adds identity emissions
    with noise and fits by Laplace-EM (far slower). The state is divided by the training RMS of
    positions and of velocities (:func:`~navsds.inference.slds_fit.kinematic_scale`) so the
    recurrence weights' prior means the same for metres and metres per second; predictions are mapped
    back to metres. ``transitions`` is the transitions part (a kind string is the deprecated
    spelling of :func:`~navsds.models.slds_transitions.Transitions`).
    """

    num_states: int = 10
    transitions: SLDSTransitions | str = RecurrentTransitions()  # noqa: RUF009  (frozen: shared safely)
    emissions: Literal["observed", "latent"] = "observed"
    iters: int = 25
    init_restarts: int = 2
    num_samples: int = 300
    summary_components: int = 10
    #: EM sweeps of each per-step summary (from its k-means start)
    summary_iters: int = 20
    #: L-BFGS steps on the recurrence weights per sweep; warm-started across sweeps, so a few
    #: suffice (bench/README.md: the ELBO at 3 and at 10 steps)
    lbfgs_steps: int = 3
    #: ARHMM EM sweeps of the initialisation (for the observed state these are the same sweeps as the fit)
    init_arhmm_iters: int = 10

    def fit(self, train: TrajectorySet, rng_key: jax.Array) -> SLDSFitted:
        transitions = Transitions(self.transitions) if isinstance(self.transitions, str) else self.transitions
        # scaled state: noise_var 1e-2 is ~10 % of the state's RMS, a measurement-noise scale
        emissions = None if self.emissions == "observed" else IdentityEmissions(noise_var=1e-2)
        return fit_kinematic_slds(
            rng_key,
            train,
            num_states=self.num_states,
            transitions=transitions,
            emissions=emissions,
            num_sweeps=self.iters,
            lbfgs_steps=self.lbfgs_steps,
            init_arhmm_iters=self.init_arhmm_iters,
            init_restarts=self.init_restarts,
            progress_bar=False,
        )

    def predict(self, fitted: SLDSFitted, test: TrajectorySet, context: int, rng_key: jax.Array) -> Prediction:
        _check_context(context, test.num_steps)
        k_pred, k_sum = jax.random.split(rng_key)
        context_state = kinematic_state(test)[:, :context]
        futures = fitted.forecast(k_pred, context_state, test.num_steps - context, num_samples=self.num_samples)
        positions = futures[..., :2]
        # summarised on the full horizon (the first predicted step repeated in front), so every
        # context shares one compiled summary; the repeated steps are cut off again
        lead = context - 1
        full = jnp.pad(positions, ((0, 0), (0, 0), (lead, 0), (0, 0)), mode="edge")
        mixture = summarise_samples(full, k_sum, num_components=self.summary_components, num_iters=self.summary_iters)
        mixture = TrajectoryMixture(*(v[:, lead:] for v in mixture))
        return Prediction(mixture, context, positions, step_mixtures=True)


@dataclass(frozen=True)
class ConstantVelocityPredictor:
    """Constant velocity from the last two context positions, with a Gaussian spread that grows
    linearly with the horizon: ``y_{C-1+h} ~ N(p + h v dt, (h s)^2 I)`` where ``p`` is the last
    observed position and ``v dt`` its last displacement — the velocity is uncertain by ``s`` metres
    per step, isotropically. ``fit`` takes ``s`` by maximum likelihood on the training tracks
    (``s^2 = mean over tracks and steps of |e_h|^2 / (2 h^2)``). Samples are straight lines with a
    perturbed velocity, a fan."""

    num_samples: int = 0
    context: int = 8

    def _mean(self, positions: np.ndarray, context: int) -> np.ndarray:
        last = positions[:, context - 1]
        step = last - positions[:, context - 2]
        h = np.arange(1, positions.shape[1] - context + 1)
        return last[:, None] + h[None, :, None] * step[:, None]

    def fit(self, train: TrajectorySet, rng_key: jax.Array) -> float:
        del rng_key
        _check_context(self.context, train.num_steps)
        if self.context < 2:
            raise ValueError("constant velocity needs a context of at least 2 steps")
        err = train.positions[:, self.context :] - self._mean(train.positions, self.context)
        h = np.arange(1, err.shape[1] + 1)
        return float(np.sqrt(np.mean(np.sum(err**2, -1) / (2.0 * h**2))))

    def predict(self, fitted: float, test: TrajectorySet, context: int, rng_key: jax.Array) -> Prediction:
        _check_context(context, test.num_steps)
        if context < 2:
            raise ValueError("constant velocity needs a context of at least 2 steps")
        mean = jnp.asarray(self._mean(test.positions, context))  # [A, H, 2]
        h = jnp.arange(1, mean.shape[1] + 1, dtype=mean.dtype)
        cov = (fitted * h)[None, :, None, None] ** 2 * jnp.eye(2, dtype=mean.dtype)
        cov = jnp.broadcast_to(cov, (*mean.shape[:2], 2, 2))
        mix = TrajectoryMixture(jnp.ones((*mean.shape[:2], 1), mean.dtype), mean[:, :, None], cov[:, :, None])
        samples = None
        if self.num_samples > 0:
            dv = fitted * flat_random.normal(rng_key, (mean.shape[0], self.num_samples, 1, 2), mean.dtype)
            samples = mean[:, None] + h[None, None, :, None] * dv
        return Prediction(mix, context, samples)


def most_likely(prediction: Prediction) -> jax.Array:
    """[A, H, 2] the single most likely future (metres).

    - A trajectory mixture (component k is one path): the heaviest component's path, the mean of the
      most likely mode, as Trajectron++'s "most likely" takes its most likely latent's mean. Each
      step's density mode instead can jump to a narrow, light component, which made the cGMM's
      single-future ADE on ETH/UCY markedly worse (bench/README.md).
    - Per-step mixtures (``step_mixtures``, the rSLDS's summaries of sampled futures): no component
      spans the steps, so each step's mode (:func:`~navsds.models.trajectory_mixture.mixture_mode`);
      the heaviest component's mean is a noisy mode there."""
    if prediction.step_mixtures:
        return mixture_mode(prediction.mixture)
    best = jnp.argmax(prediction.mixture.weights, axis=-1)  # [A, H]
    return jnp.take_along_axis(prediction.mixture.means, best[..., None, None], axis=-2)[..., 0, :]
