"""The recurrent ARHMM in the inference comparison (issue 8): ``navsds compare --model rslds``.

The model is the observed-state rSLDS (:class:`~navsds.models.slds.SLDS` with ``emissions=None``): the
agent's kinematic state x_t (position and velocity, scaled) is the data, the intent z_t switches the
affine dynamics and, with recurrent transitions, depends on z_{t-1} and x_{t-1}. Its parameters are
the SLDS's own sample sites (``rslds/pi0``, ``rslds/R``, ``rslds/r``, ``rslds/log_P``,
``rslds/dynamics/{init_precision, init_mean, precision, weights}``) with the SLDS's priors.

z is summed out exactly by the forward algorithm
(:func:`~navsds.inference.guides.slds.observed_log_likelihood`) inside the model,
one factor log p(x | θ) (:class:`MarginalARHMM`): its log joint is the SLDS's log p(x, θ) with z
enumerated — tested against numpyro's funsor enumeration of the SLDS itself. Why a factor rather
than the enumerated SLDS with :func:`~navsds.evaluation.compare.collapsed_model`: the same number,
but numpyro's ``TraceEnum_ELBO`` is wrong for enumerated sites inside ``scan`` (models/slds.py),
and funsor's enumeration of the scanned chain cost 16 s of compilation for the value and 26 s for
its gradient (40 sequences, K = 3, on 2 busy CPU cores), per algorithm; the forward algorithm
compiles in a fraction of that and runs as fast (~1 ms per gradient). With no discrete site left,
every algorithm of the runner scores the same log joint: SVI's ``Trace_ELBO``, NUTS's potential,
MAP-EM's -log p(x, θ̂).

Algorithms (:data:`ALGORITHMS`):

- ``map_em``: :class:`~navsds.inference.guides.slds.SLDSGuide` on the observed state, which is
  exact EM (q(z) by forward-backward; closed-form MAP M-steps of the initial state and dynamics,
  L-BFGS on the recurrence weights), i.e. MAP-EM. There is no ``cavi`` row: SLDSGuide keeps point
  parameters (Laplace-EM), it has no variational Bayes over θ.
- ``svi_delta`` (MAP), ``svi_normal``, ``svi_lowrank``: numpyro autoguides over the continuous
  parameter sites (z already summed out), ``Trace_ELBO``.
- ``nuts``: NUTS over the same sites, when the model's size (valid steps x K x (D^2 + K), the terms
  of one log-density evaluation) is under the runner's ``nuts_max_size``.

Every fit starts from the same kind of point: SLDSGuide's initialisation (k-means segmentation of
(x_t, x_t - x_{t-1}), then the hard-segmentation M-step; no EM sweeps), for MAP-EM its own start,
for SVI and NUTS :attr:`~navsds.evaluation.compare.ModelSpec.init_values` (with pi0, and P for
stationary transitions, at their Dirichlet posterior mean rather than the mode, which is 0 for a
state no sequence starts in: a point of zero density in numpyro's unconstrained space).

Scores specific to this model: the pointwise log-likelihood is per sequence, log p(x_b | θ) by the
forward algorithm (nats per sequence; ``heldout_ll`` is the mean over held-out sequences of the
posterior predictive log density). The task metric ``ade`` (metres): for each held-out sequence,
the first ``context`` steps condition the model (exact forward filter for q(z_{C-1})), then futures
are sampled from the model (:func:`~navsds.models.slds.sample_step`) over the rest of the
sequence, pooled over the posterior draws (at least ``forecast_samples`` futures in all, one or
more per draw); the ADE is the Euclidean distance between the pooled predictive's median path (per
step and coordinate) and the true positions, in metres (the state's first two dimensions times
``state_scale``), averaged over each sequence's valid future steps, then over sequences. The
median, not the mean: a broad posterior (NUTS or AutoNormal on a few sequences) holds some
explosive draws (A_k with a spectral radius above 1), whose futures grow geometrically and move a
mean by metres — measured on 8 training pedestrians, the ADE of the NUTS mean path was 9.4 m with
one set of forecast keys and 0.77 m with another.

:func:`comparison_data` turns scenes into the CLI's data: the fully valid tracks of one agent type
(Table 1's seeded 0.7 / 0.3 split; at most 16 / 8 of them), their kinematic state every 10th step
(1 s: 10 steps of 9.1 s tracks), divided by the training RMS of positions and of velocities.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from navsds.evaluation.compare import ModelSpec, register_model
from navsds.evaluation.experiments.table1 import Table1Config, split_agents
from navsds.evaluation.predictors import TrajectorySet, kinematic_state
from navsds.inference.collapsed import CollapsedSLDS
from navsds.inference.guides.slds import SLDSGuide
from navsds.inference.hmm import forward_filter
from navsds.models.slds import (
    SLDS,
    AffineGaussianDynamics,
    SLDSParams,
    TransitionKind,
    Transitions,
    check_sequences,
    dynamics_log_lik,
    sample_step,
    transition_log_probs,
)
from navsds.numerics import flat_random

log = logging.getLogger(__name__)

#: The rows ``rslds`` supports, in the default order (no "cavi": SLDSGuide has point parameters only).
ALGORITHMS = ("map_em", "svi_delta", "svi_normal", "svi_lowrank", "nuts")

#: The scope prefix of the model's sites.
NAME = "rslds"


@dataclass(frozen=True)
class MarginalARHMM(CollapsedSLDS):
    """The observed-state SLDS ``slds`` with z summed out (:class:`~navsds.inference.collapsed.CollapsedSLDS`
    of an ARHMM): its parameter sites (the SLDS's own names and priors), then one factor
    ``<name>/log_lik`` = Σ_b log p(x_b | θ) by the forward algorithm.

    Called as ``model(obs, mask)``: ``obs`` [B, T, D] the states, ``mask`` [B, T] bool (True = valid;
    trailing padding only) or None. Its log joint equals the SLDS's log p(x, θ) with z enumerated.
    """

    def __post_init__(self) -> None:
        if not isinstance(self.slds, SLDS) or not self.slds.observed_state:
            raise ValueError("slds must be an observed-state SLDS (emissions=None): the ARHMM over the measured state")


def _sequences(data: Any, what: str, dim: int | None) -> tuple[jax.Array, jax.Array]:
    """``data`` ([B, T, D] or (obs [B, T, D], mask [B, T])) as (obs zero at padded steps, mask bool),
    checked on the host: shapes, non-finite values at valid steps, >= 2 valid steps, trailing padding."""
    if isinstance(data, tuple | list):
        if len(data) != 2:
            raise ValueError(f"rslds: {what} must be obs [B, T, D] or (obs, mask), got a sequence of {len(data)}")
        obs, mask = data
    else:
        obs, mask = data, None
    obs = np.asarray(obs, dtype=float)
    if obs.ndim != 3:
        raise ValueError(f"rslds: {what} must be [sequences, steps, dims], got shape {obs.shape}")
    dim = obs.shape[2] if dim is None else dim
    check_sequences(obs, mask, dim, f"rslds: {what}", min_length=2)
    valid = np.ones(obs.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    lengths = valid.sum(1)
    if not (valid == (np.arange(obs.shape[1]) < lengths[:, None])).all():
        b = int(np.flatnonzero((valid != (np.arange(obs.shape[1]) < lengths[:, None])).any(1))[0])
        raise ValueError(
            f"rslds: {what} mask of sequence {b} is not a prefix (valid steps first, then padding): "
            "the forward algorithm would jump over the gap with one transition"
        )
    # zeros at padded steps: the forward algorithm discards them, but a NaN there would still reach
    # the gradients through jnp.where
    obs = np.where(valid[..., None], obs, 0.0)
    return jnp.asarray(obs), jnp.asarray(valid)


@partial(jax.jit, static_argnames=("model", "context", "num_samples"))
def _predictive_median(
    model: MarginalARHMM,
    draws: dict[str, jax.Array],
    obs: jax.Array,
    rng_key: jax.Array,
    context: int,
    num_samples: int,
) -> jax.Array:
    """[A, H, D] the per-step, per-coordinate median of ``num_samples`` sampled futures (steps
    ``context..T-1``) per posterior draw (site -> [S, ...]), pooled over the draws: the median path
    of the posterior predictive, each sequence conditioned on its first ``context`` steps of ``obs``
    [A, T, D]."""
    kind = model.slds.transitions.kind
    params = jax.vmap(model.params)(draws)  # leading axis S
    ctx = obs[:, :context]
    num_draws, num_agents = params.log_init.shape[0], ctx.shape[0]
    k_z, k_steps = jax.random.split(rng_key)

    def filtered(p: SLDSParams) -> jax.Array:
        # [A, K] log p(z_{C-1} | x_{0..C-1}), the exact forward filter on the context
        last = lambda lik, trans: forward_filter(p.log_init, trans, lik)[1][-1]  # noqa: E731
        return jax.vmap(last)(jax.vmap(lambda c: dynamics_log_lik(p, c))(ctx), transition_log_probs(p, kind, ctx))

    log_z = jax.vmap(filtered)(params)  # [S, A, K]
    z = flat_random.categorical(k_z, log_z[:, None], axis=-1, shape=(num_draws, num_samples, num_agents))
    x = jnp.broadcast_to(ctx[:, -1], (num_draws, num_samples, *ctx[:, -1].shape))  # [S, n, A, D]

    def step(carry: tuple[jax.Array, jax.Array], key: jax.Array) -> tuple[tuple[jax.Array, jax.Array], jax.Array]:
        # the model's own step for every draw and sample; only the median over them is kept, so
        # memory is one step of S x n x A states, whatever the horizon
        keys = jax.random.split(key, num_draws)
        carry = jax.vmap(lambda k, p, zz, xx: sample_step(k, p, kind, zz, xx))(keys, params, *carry)
        return carry, jnp.median(carry[1].reshape(-1, *carry[1].shape[2:]), axis=0)

    _, means = jax.lax.scan(step, (z, x), jax.random.split(k_steps, obs.shape[1] - context))  # [H, A, D]
    return jnp.swapaxes(means, 0, 1)


def forecast_ade(
    model: MarginalARHMM,
    draws: Mapping[str, jax.Array],
    obs: jax.Array,
    mask: jax.Array,
    context: int,
    state_scale: jax.Array,
    forecast_samples: int = 512,
    rng_key: jax.Array | None = None,
) -> float:
    """ADE (metres) of the pooled posterior predictive median path (see the module docstring).

    Args:
        model: the model whose sites ``draws`` holds.
        draws: site -> [S, ...] posterior draws (S = 1 for a point estimate).
        obs: [A, T, D] held-out states (scaled; positions are the first two dimensions).
        mask: [A, T] bool, a prefix of at least ``context + 1`` valid steps per sequence.
        context: C >= 1 conditioning steps; steps C..T-1 are predicted and scored where valid.
        state_scale: [D] metres (or metres per second) per unit of the scaled state.
        forecast_samples: futures in all, split over the draws (at least one per draw).
        rng_key: of the futures (default PRNGKey(0), so every algorithm's row uses the same key).
    """
    obs, mask = jnp.asarray(obs), jnp.asarray(mask, bool)
    if obs.ndim != 3 or obs.shape[2] != model.slds.latent_dim or obs.shape[2] < 2:
        raise ValueError(f"obs must be [A, T, {model.slds.latent_dim}] with positions first, got {obs.shape}")
    if mask.shape != obs.shape[:2]:
        raise ValueError(f"mask must be {obs.shape[:2]}, got {mask.shape}")
    if isinstance(context, bool) or not isinstance(context, int | np.integer) or not 1 <= context < obs.shape[1]:
        raise ValueError(f"context must be an integer in [1, {obs.shape[1] - 1}], got {context!r}")
    if not bool(jnp.all(mask[:, : context + 1])):
        raise ValueError(f"mask: every sequence needs its first context + 1 = {context + 1} steps valid")
    if isinstance(forecast_samples, bool) or not isinstance(forecast_samples, int | np.integer) or forecast_samples < 1:
        raise ValueError(f"forecast_samples must be a positive integer, got {forecast_samples!r}")
    num_draws = int(next(iter(draws.values())).shape[0])
    per_draw = max(1, math.ceil(forecast_samples / num_draws))
    key = jax.random.PRNGKey(0) if rng_key is None else rng_key
    path = _predictive_median(model, dict(draws), obs, key, int(context), per_draw)  # [A, H, D]
    scale = jnp.asarray(state_scale)[:2]
    error = jnp.linalg.norm((path[..., :2] - obs[:, context:, :2]) * scale, axis=-1)  # [A, H]
    valid = mask[:, context:]
    per_sequence = jnp.sum(jnp.where(valid, error, 0.0), 1) / jnp.sum(valid, 1)
    return float(jnp.mean(per_sequence))


def rslds_spec(
    train: Any,
    test: Any = None,
    *,
    num_states: int = 3,
    transitions: TransitionKind | Transitions = "recurrent",
    dynamics: AffineGaussianDynamics | None = None,
    recurrence_scale: float | None = None,
    state_scale: Sequence[float] | None = None,
    context: int | None = None,
    forecast_samples: int = 512,
    init_restarts: int = 2,
    lbfgs_steps: int = 10,
    task_metric: Callable[[dict[str, jax.Array], tuple], float] | None = None,
) -> ModelSpec:
    """The observed-state recurrent ARHMM (:class:`MarginalARHMM`) of ``train`` as a comparison spec.

    Args:
        train, test: obs [B, T, D] (the state per step, e.g. scaled (x, y, vx, vy)) or (obs, mask
            [B, T] bool, valid steps first); ``test`` held out, or None.
        num_states: K >= 1 intents.
        transitions: "stationary", "recurrent" (default) or "recurrent_only", or a
            :class:`~navsds.models.slds.Transitions` (with its prior).
        dynamics: the dynamics' prior (default :class:`~navsds.models.slds.AffineGaussianDynamics`,
            noise variance 0.01 per step: meant for a state scaled to unit RMS).
        recurrence_scale: prior standard deviation of the recurrence weights R (logits per unit of
            the state) and of the logits log_P and r, in place of the Transitions' own (10).
        state_scale: [D] units per model unit (metres, metres per second) for the ADE; default ones.
        context: conditioning steps of the ADE (default a quarter of the test length, at least 1).
        forecast_samples: sampled futures of the ADE, split over the posterior draws.
        init_restarts: k-means restarts of SLDSGuide's initialisation (every algorithm's start).
        lbfgs_steps: L-BFGS steps on the recurrence weights per MAP-EM sweep.
        task_metric: in place of the ADE, ``(draws, test_args) -> float``.

    Raises:
        ValueError: bad data (named ``train`` / ``test``) or a bad option (named).
    """
    if isinstance(num_states, bool) or not isinstance(num_states, int | np.integer) or num_states < 1:
        raise ValueError(f"rslds: num_states must be a positive integer, got {num_states!r}")
    if isinstance(transitions, str):
        transitions = Transitions(transitions)
    if not isinstance(transitions, Transitions):
        raise ValueError(f"rslds: transitions must be a kind or a Transitions, got {transitions!r}")
    if recurrence_scale is not None:
        number = isinstance(recurrence_scale, int | float | np.number) and not isinstance(recurrence_scale, bool)
        if not (number and math.isfinite(recurrence_scale) and recurrence_scale > 0):
            raise ValueError(f"rslds: recurrence_scale must be a positive number, got {recurrence_scale!r}")
        scale_ = float(recurrence_scale)
        transitions = dataclasses.replace(transitions, logit_scale=scale_, weight_scale=scale_)
    dynamics = AffineGaussianDynamics() if dynamics is None else dynamics
    for name, value in (("forecast_samples", forecast_samples), ("init_restarts", init_restarts)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"rslds: {name} must be a positive integer, got {value!r}")
    if isinstance(lbfgs_steps, bool) or not isinstance(lbfgs_steps, int | np.integer) or lbfgs_steps < 0:
        raise ValueError(f"rslds: lbfgs_steps must be a non-negative integer, got {lbfgs_steps!r}")
    obs, mask = _sequences(train, "train", None)
    d = int(obs.shape[2])
    test_args = None if test is None else _sequences(test, "test", d)
    scale = np.ones(d) if state_scale is None else np.asarray(state_scale, dtype=float)
    if scale.shape != (d,) or not (np.isfinite(scale).all() and (scale > 0).all()):
        raise ValueError(f"rslds: state_scale must be {d} positive numbers, got {state_scale!r}")
    slds = SLDS(int(num_states), d, transitions=transitions, dynamics=dynamics, emissions=None, name=NAME)
    model = MarginalARHMM(slds)
    k = slds.num_states
    guide = SLDSGuide(slds, lbfgs_steps=int(lbfgs_steps), init_arhmm_iters=0, init_restarts=int(init_restarts))

    def pointwise(values: Mapping[str, jax.Array], args: tuple) -> jax.Array:
        return model.log_likelihood(model.params(values), *args)

    def init_values(key: jax.Array) -> dict[str, jax.Array]:
        # SLDSGuide's start (k-means segmentation, hard M-step), the start of MAP-EM as well: the
        # ARHMM is multimodal, and a prior-median start gives every state the same dynamics
        state = guide.init(key, obs, mask)
        sites = slds.site_values(state.params)
        # but the simplex sites at the Dirichlet posterior mean, not its mode: with concentration 1 the
        # mode of a state no sequence starts in is pi0_k = 0 (1e-300), -690 in numpyro's unconstrained
        # space, where NUTS and AutoNormal start at a point of zero density and Adam takes thousands of
        # steps to leave
        tr = slds.transitions
        n0 = jnp.sum(state.marginals[:, 0], 0) + tr.concentration
        sites[f"{NAME}/pi0"] = n0 / jnp.sum(n0)
        if tr.kind == "stationary":
            counts = jnp.sum(state.pairwise, (0, 1)) + tr.concentration + tr.stickiness * jnp.eye(k)
            sites[f"{NAME}/P"] = counts / jnp.sum(counts, -1, keepdims=True)
        return sites

    def cavi_guide(point_estimate: bool) -> SLDSGuide:
        if not point_estimate:
            raise ValueError(
                "rslds: SLDSGuide keeps point parameters (Laplace-EM); there is no variational-Bayes 'cavi'"
            )
        return guide

    metric, metric_name = task_metric, "task_metric"
    if metric is None and test_args is not None and d >= 2:
        lengths = np.asarray(test_args[1]).sum(1)
        ctx = max(1, int(np.asarray(test_args[0]).shape[1]) // 4) if context is None else context
        if isinstance(ctx, bool) or not isinstance(ctx, int | np.integer) or ctx < 1:
            raise ValueError(f"rslds: context must be a positive integer, got {context!r}")
        if int(lengths.min()) < ctx + 1:
            raise ValueError(
                f"rslds: context={ctx} leaves nothing to predict for a test sequence of "
                f"{int(lengths.min())} valid steps"
            )
        ctx = int(ctx)

        def metric(draws: dict[str, jax.Array], args: tuple) -> float:
            return forecast_ade(model, draws, args[0], args[1], ctx, scale, forecast_samples)

        metric_name = "ade"
    return ModelSpec(
        name="rslds",
        model=model,
        train_args=(obs, mask),
        test_args=test_args,
        pointwise_log_likelihood=pointwise,
        discrete_sites=(),
        algorithms=ALGORITHMS,
        cavi_guide=cavi_guide,
        init_values=init_values,
        task_metric=metric,
        task_metric_name=metric_name,
        size=int(np.asarray(mask).sum()) * k * (d * d + k),
    )


register_model("rslds", rslds_spec)


def comparison_data(
    scenes: Sequence[Any],
    *,
    seed: int,
    agent_type: str,
    stride: int = 10,
    max_train: int | None = 16,
    max_test: int | None = 8,
    num_states: int = 3,
) -> tuple[tuple[jax.Array, jax.Array], tuple[jax.Array, jax.Array], dict[str, Any]]:
    """(train, test, builder options) of ``navsds compare --model rslds``.

    The fully valid tracks of ``agent_type`` in ``scenes``, split by Table 1's seeded 0.7 / 0.3
    :func:`~navsds.evaluation.experiments.table1.split_agents`, each in its own frame at step 0;
    at most ``max_train`` / ``max_test`` of them (a subset seeded by ``seed``; None keeps all, the
    counts are logged); the kinematic state (x, y, vx, vy) every ``stride``-th step (10: 1 s at
    10 Hz, 10 steps of a 9.1 s track), divided by the training RMS of positions and of velocities
    (as :class:`~navsds.evaluation.predictors.SLDSPredictor`): the dynamics prior's noise variance
    0.01 then means about 10 % of the state's spread.

    Why the default sizes: NUTS. One leapfrog step costs ~1 ms on a CPU whatever the data (the
    prior's Wishart and matrix-normal densities and their inverses dominate, not the forward
    algorithm) and ~2.5 ms for 42 sequences of 10 steps; with 63 steps per iteration its 2 x 1000
    iterations take minutes, so the data are kept to what a couple of minutes allow.

    The options: K = ``num_states``, recurrent transitions with recurrence priors of standard
    deviation 2 (logits per unit RMS of the state: still room for near-certain switches), the ADE's
    context a quarter of the steps. Why not the SLDS's default 10: the softmax is unchanged by a
    shift of each row of log_P (and of r), so those directions are known only through the prior;
    10 wide, NUTS needed 255 leapfrog steps per iteration on the 12 default scenes' pedestrians, at
    2 it needs 63 (measured, 500 warm-up steps), a quarter of the time.

    Returns:
        train (obs [B, T', 4], mask [B, T']), test the same, and the options of :func:`rslds_spec`
        (num_states, transitions, recurrence_scale, state_scale [4] in metres and metres per second,
        context).
    """
    for name, value in (("stride", stride), ("max_train", max_train), ("max_test", max_test)):
        if value is None and name != "stride":
            continue
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    split = split_agents(scenes, agent_type, Table1Config(seed=seed))
    rng = np.random.default_rng(seed)

    def subset(tracks: TrajectorySet, limit: int | None, what: str) -> np.ndarray:
        state = kinematic_state(tracks)[:, ::stride]
        if limit is None or state.shape[0] <= limit:
            return state
        keep = np.sort(rng.choice(state.shape[0], limit, replace=False))
        log.info("rslds comparison: %d of %d %s %s tracks kept (max_%s)", limit, state.shape[0], what, agent_type, what)
        return state[keep]

    train, test = subset(split.train, max_train, "train"), subset(split.test, max_test, "test")
    pos_rms = float(np.sqrt(np.mean(train[..., :2] ** 2))) + 1e-6
    vel_rms = float(np.sqrt(np.mean(train[..., 2:] ** 2))) + 1e-6
    scale = np.array([pos_rms, pos_rms, vel_rms, vel_rms])

    def arrays(state: np.ndarray) -> tuple[jax.Array, jax.Array]:
        return jnp.asarray(state / scale), jnp.ones(state.shape[:2], bool)

    options = {
        "num_states": num_states,
        "transitions": "recurrent",
        "recurrence_scale": 2.0,
        "state_scale": tuple(scale.tolist()),
        "context": max(1, train.shape[1] // 4),
    }
    return arrays(train), arrays(test), options


__all__ = [
    "ALGORITHMS",
    "MarginalARHMM",
    "comparison_data",
    "forecast_ade",
    "rslds_spec",
]
