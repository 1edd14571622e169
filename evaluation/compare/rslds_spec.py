"""The recurrent ARHMM in the inference comparison (issue 8): ``navsds compare --model rslds``.

The observed-state rSLDS with z summed out by the forward algorithm
(:class:`~navsds.inference.collapsed.MarginalARHMM`), so that every algorithm scores one log joint:
MAP-EM (the Laplace-EM guide, exact EM on the observed state), numpyro autoguides and NUTS, all
started from the guide's initialisation. The task metric is the ADE (metres) of the pooled posterior
predictive median path. The protocol and its reasons are in :doc:`/models/slds`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping, Sequence
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from navsds.evaluation.compare.registry import ModelSpec, register_model
from navsds.evaluation.trajectory_splits import SplitConfig, TrajectorySet, split_agents
from navsds.inference.collapsed import MarginalARHMM
from navsds.inference.guides.laplace_em import SLDSGuide
from navsds.inference.hmm import forward_filter
from navsds.inference.slds_fit import kinematic_scale, kinematic_state
from navsds.models.slds import SLDS, check_sequences, sample_step
from navsds.models.slds_linear_dynamics import AffineGaussianDynamics, LinearGaussianDynamics
from navsds.models.slds_params import SLDSParams
from navsds.models.slds_transitions import RecurrentTransitions, SLDSTransitions, Transitions
from navsds.numerics import flat_random

log = logging.getLogger(__name__)

#: The rows ``rslds`` supports, in the default order (no "cavi": SLDSGuide has point parameters only).
ALGORITHMS = ("map_em", "svi_delta", "svi_normal", "svi_lowrank", "nuts")

#: The scope prefix of the model's sites.
NAME = "rslds"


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
    transitions = model.slds.transitions
    params = jax.vmap(model.params)(draws)  # leading axis S
    ctx = obs[:, :context]
    num_draws, num_agents = params.log_init.shape[0], ctx.shape[0]
    k_z, k_steps = jax.random.split(rng_key)

    def filtered(p: SLDSParams) -> jax.Array:
        # [A, K] log p(z_{C-1} | x_{0..C-1}), the exact forward filter on the context
        last = lambda lik, trans: forward_filter(p.log_init, trans, lik)[1][-1]  # noqa: E731
        dyn = jax.vmap(lambda c: model.slds.dynamics.log_lik(p, c))(ctx)
        return jax.vmap(last)(dyn, transitions.log_probs(p, ctx))

    log_z = jax.vmap(filtered)(params)  # [S, A, K]
    z = flat_random.categorical(k_z, log_z[:, None], axis=-1, shape=(num_draws, num_samples, num_agents))
    x = jnp.broadcast_to(ctx[:, -1], (num_draws, num_samples, *ctx[:, -1].shape))  # [S, n, A, D]

    def step(carry: tuple[jax.Array, jax.Array], key: jax.Array) -> tuple[tuple[jax.Array, jax.Array], jax.Array]:
        # the model's own step for every draw and sample; only the median over them is kept, so
        # memory is one step of S x n x A states, whatever the horizon
        keys = jax.random.split(key, num_draws)
        carry = jax.vmap(lambda k, p, zz, xx: sample_step(k, p, transitions, zz, xx))(keys, params, *carry)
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
    transitions: SLDSTransitions | str | None = None,
    dynamics: LinearGaussianDynamics | None = None,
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
        transitions: the transitions part (default
            :class:`~navsds.models.slds_transitions.RecurrentTransitions`; a kind string is the
            deprecated spelling of :func:`~navsds.models.slds_transitions.Transitions`).
        dynamics: the dynamics part (default
            :class:`~navsds.models.slds_linear_dynamics.AffineGaussianDynamics`, noise variance 0.01
            per step: meant for a state scaled to unit RMS).
        recurrence_scale: prior standard deviation of the recurrence weights R (logits per unit of
            the state) and of the logits log_P and r, in place of the transitions part's own (10).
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
    if transitions is None:
        transitions = RecurrentTransitions()
    elif isinstance(transitions, str):
        transitions = Transitions(transitions)
    if not isinstance(transitions, SLDSTransitions):
        raise ValueError(f"rslds: transitions must be a transitions part, got {transitions!r}")
    if recurrence_scale is not None:
        number = isinstance(recurrence_scale, int | float | np.number) and not isinstance(recurrence_scale, bool)
        if not (number and math.isfinite(recurrence_scale) and recurrence_scale > 0):
            raise ValueError(f"rslds: recurrence_scale must be a positive number, got {recurrence_scale!r}")
        transitions = transitions.with_recurrence_prior(float(recurrence_scale))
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
        simplex = slds.transitions.posterior_mean_sites(
            jnp.sum(state.marginals[:, 0], 0), jnp.sum(state.pairwise, (0, 1))
        )
        sites.update({f"{NAME}/{name}": value for name, value in simplex.items()})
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
    :func:`~navsds.evaluation.trajectory_splits.split_agents`, each in its own frame at step 0;
    at most ``max_train`` / ``max_test`` of them (a subset seeded by ``seed``; None keeps all, the
    counts are logged); the kinematic state (x, y, vx, vy) every ``stride``-th step (10: 1 s at
    10 Hz, 10 steps of a 9.1 s track), divided by the training RMS of positions and of velocities
    (:func:`~navsds.inference.slds_fit.kinematic_scale`): the dynamics prior's noise variance
    0.01 then means about 10 % of the state's spread.

    Why the default sizes: NUTS, whose cost per leapfrog step is dominated by the prior's densities
    and inverses, not the data; the data are kept to what a couple of minutes of NUTS allow.

    The options: K = ``num_states``, recurrent transitions with recurrence priors of standard
    deviation 2 (logits per unit RMS of the state: still room for near-certain switches), the ADE's
    context a quarter of the steps. Why not the SLDS's default 10: the softmax is unchanged by a
    shift of each row of log_P (and of r), so those directions are known only through the prior, and
    a wide prior there makes NUTS take several times more leapfrog steps (bench/README.md).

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
    split = split_agents(scenes, agent_type, SplitConfig(seed=seed))
    rng = np.random.default_rng(seed)

    def subset(tracks: TrajectorySet, limit: int | None, what: str) -> np.ndarray:
        state = kinematic_state(tracks)[:, ::stride]
        if limit is None or state.shape[0] <= limit:
            return state
        keep = np.sort(rng.choice(state.shape[0], limit, replace=False))
        log.info("rslds comparison: %d of %d %s %s tracks kept (max_%s)", limit, state.shape[0], what, agent_type, what)
        return state[keep]

    train, test = subset(split.train, max_train, "train"), subset(split.test, max_test, "test")
    scale = kinematic_scale(train)

    def arrays(state: np.ndarray) -> tuple[jax.Array, jax.Array]:
        return jnp.asarray(state / scale), jnp.ones(state.shape[:2], bool)

    options = {
        "num_states": num_states,
        "transitions": RecurrentTransitions(),
        "recurrence_scale": 2.0,
        "state_scale": tuple(scale.tolist()),
        "context": max(1, train.shape[1] // 4),
    }
    return arrays(train), arrays(test), options


__all__ = [
    "ALGORITHMS",
    "comparison_data",
    "forecast_ade",
    "rslds_spec",
]
