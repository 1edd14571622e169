"""Prediction with an :class:`~navsds.models.slds.SLDS` at point parameters: condition on each agent's
first C steps (:func:`context_posterior`: the exact forward filter for the observed state, E-steps of
the Laplace-EM guide otherwise), then roll the model's own step forward (:func:`sample_futures`);
:func:`predict` does both, every agent's futures aligned to the end of the context window. Masks
(leading and trailing padding), inputs of input-driven transitions and the alignment are described
in :doc:`/models/slds`. All checks are host side, before any compilation: pass concrete arrays.
"""

from __future__ import annotations

import dataclasses
import operator
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from navsds.inference.guides.laplace_em import SLDSGuide
from navsds.inference.hmm import forward_filter
from navsds.models.slds import SLDS, check_input_shape, check_inputs, sample_step
from navsds.models.slds_params import SLDSParams
from navsds.numerics import flat_random


class ContextPosterior(NamedTuple):
    """Belief over (z_C, x_C) for A agents (K states, D state dims).

    Attributes:
        z_probs: [A, K] q(z_C) at each agent's last valid context step.
        x_mean: [A, D] mean of q(x_C).
        x_cov: [A, D, D] covariance of q(x_C) (zeros for the observed-state model).
    """

    z_probs: jax.Array
    x_mean: jax.Array
    x_cov: jax.Array


class _Context(NamedTuple):
    """A validated context, each agent's valid steps shifted to the front (host arrays)."""

    obs: np.ndarray  # [A, C, N], zeros at invalid steps
    valid: np.ndarray  # [A, C] bool, a prefix per agent
    last: np.ndarray  # [A] index of the last valid step in ``obs``
    gap: np.ndarray  # [A] window steps after the agent's last valid step: C - 1 - (its last valid index)
    inputs: np.ndarray | None = None  # [A, C, M] shifted as ``obs`` (input-driven transitions), zeros at invalid


# --- checks ---------------------------------------------------------------------------------------


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool):
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    try:
        value = operator.index(value)
    except TypeError:
        raise ValueError(f"{name} must be a positive integer, got {value!r}") from None
    if value < 1:
        raise ValueError(f"{name} must be >= 1, got {value}")
    return value


def _check_params(model: SLDS, params: SLDSParams) -> None:
    k, d, n = model.num_states, model.latent_dim, model.obs_dim
    want = SLDSParams(
        log_init=(k,),
        trans_logits=(k, k),
        R=(k, d),
        r=(k,),
        init_mean=(k, d),
        init_cov=(k, d, d),
        A=(k, d, d),
        b=(k, d),
        Q=(k, d, d),
        C=(n, d),
        d=(n,),
        obs_var=(n,),
        W=(k, model.transitions.input_dim) if model.transitions.input_dim else None,
    )
    for field, shape, value in zip(SLDSParams._fields, want, params, strict=True):
        if shape is None and value is None:
            continue
        if shape is None or value is None or tuple(jnp.shape(value)) != shape:
            raise ValueError(
                f"params.{field} has shape {tuple(jnp.shape(value))}, the model (K={k}, D={d}, N={n}) needs {shape}"
            )


def _is_concrete(*arrays) -> bool:
    return not any(isinstance(a, jax.core.Tracer) for a in arrays)


def _prepare_context(model: SLDS, context, mask, inputs=None) -> _Context:
    """Checks ``context`` [A, C, N], ``mask`` [A, C] and ``inputs`` [A, C, M] (input-driven transitions);
    shifts each agent's valid run to the front."""
    if any(isinstance(a, jax.core.Tracer) for a in (context, mask, inputs)):
        raise ValueError("context_posterior checks its inputs on the host: pass concrete arrays, not tracers")
    obs = np.asarray(context)
    n = model.obs_dim
    if obs.ndim != 3:
        raise ValueError(f"context must be [agents, steps, {n}], got shape {obs.shape}")
    num_agents, num_steps, dim = obs.shape
    if num_steps < 1:
        raise ValueError(f"context has {num_steps} steps: C must be >= 1")
    if num_agents < 1:
        raise ValueError("context has no agents")
    if dim != n:
        raise ValueError(f"context has {dim} values per step, the model's observations have {n} (obs_dim)")
    valid = np.ones((num_agents, num_steps), bool) if mask is None else np.asarray(mask).astype(bool)
    if valid.shape != (num_agents, num_steps):
        raise ValueError(f"mask must be [agents, steps] = {(num_agents, num_steps)}, got {valid.shape}")
    lengths = valid.sum(1)
    if (lengths == 0).any():
        a = int(np.flatnonzero(lengths == 0)[0])
        raise ValueError(f"mask: agent {a} has no valid context step")
    first = np.argmax(valid, axis=1)
    last = num_steps - 1 - np.argmax(valid[:, ::-1], axis=1)
    holes = (last - first + 1) != lengths
    if holes.any():
        a = int(np.flatnonzero(holes)[0])
        t = int(first[a] + np.argmin(valid[a, first[a] :]))
        raise ValueError(
            f"mask: agent {a} has a gap at step {t} inside its valid context steps; only leading and trailing "
            "padding can be conditioned on (truncate the context to the last contiguous run, or fill the gap)"
        )
    bad = ~np.isfinite(obs) & valid[..., None]
    if bad.any():
        a, t, _ = np.argwhere(bad)[0]
        raise ValueError(f"context has a non-finite value for agent {a} at step {t} (mask the step or clean it)")
    # shift each agent's run to the front; everything after it is padding (zeros, masked)
    steps = np.arange(num_steps)
    src = np.minimum(steps[None, :] + first[:, None], num_steps - 1)
    shifted_valid = steps[None, :] < lengths[:, None]
    shifted = np.take_along_axis(obs, src[..., None], axis=1)
    shifted = np.where(shifted_valid[..., None], shifted, 0.0).astype(obs.dtype if obs.dtype.kind == "f" else float)
    check_inputs(inputs, valid, model.transitions.input_dim, (num_agents, num_steps), "context")
    shifted_inputs = None
    if inputs is not None:
        shifted_inputs = np.take_along_axis(np.asarray(inputs, dtype=float), src[..., None], axis=1)
        shifted_inputs = np.where(shifted_valid[..., None], shifted_inputs, 0.0)
    if num_steps == 1:
        # the model's densities of a one-step sequence have zero-size transition arrays that numpyro
        # cannot take; a masked trailing step changes nothing (masked steps are skipped exactly)
        shifted = np.concatenate([shifted, np.zeros_like(shifted)], axis=1)
        shifted_valid = np.concatenate([shifted_valid, np.zeros_like(shifted_valid)], axis=1)
        if shifted_inputs is not None:
            shifted_inputs = np.concatenate([shifted_inputs, np.zeros_like(shifted_inputs)], axis=1)
    return _Context(shifted, shifted_valid, lengths - 1, num_steps - 1 - last, shifted_inputs)


# --- the posterior at the end of the context ------------------------------------------------------


@partial(jax.jit, static_argnames=("model",))
def _observed_posterior(model: SLDS, params: SLDSParams, x: jax.Array, valid: jax.Array, last: jax.Array, u=None):
    def one(xa, va, la, ua):
        lik = jnp.where(va[:, None], model.dynamics.log_lik(params, xa), 0.0)
        # trailing padding: the filter carries its belief unchanged, so the last row is at the last valid step
        _, log_filtered = forward_filter(params.log_init, model.transitions.log_probs(params, xa, ua), lik, va)
        return jnp.exp(log_filtered[-1]), xa[la]

    z_probs, x_last = jax.vmap(one)(x, valid, last, u)
    d = model.latent_dim
    return ContextPosterior(z_probs, x_last, jnp.zeros((*x_last.shape, d), x_last.dtype))


@partial(jax.jit, static_argnames=("guide", "num_sweeps"))
def _latent_posterior(guide: SLDSGuide, params, y, valid, last, rng_key, num_sweeps: int, u=None):
    state = guide.init_from_params(rng_key, params, y, valid, u)
    state = jax.lax.fori_loop(0, num_sweeps, lambda _, s: guide.update(s, y, valid, u), state)
    agents = jnp.arange(y.shape[0])
    return ContextPosterior(state.marginals[agents, last], state.x_mean[agents, last], state.x_cov[agents, last])


def _posterior(guide: SLDSGuide, params: SLDSParams, ctx: _Context, rng_key, num_sweeps: int) -> ContextPosterior:
    model = guide.model
    obs, valid, last = jnp.asarray(ctx.obs), jnp.asarray(ctx.valid), jnp.asarray(ctx.last)
    u = None if ctx.inputs is None else jnp.asarray(ctx.inputs, obs.dtype)
    if model.observed_state:
        return _observed_posterior(model, params, obs, valid, last, u)
    if rng_key is None:
        rng_key = jax.random.PRNGKey(0)
    # E-steps only: prediction never refits the parameters on the context
    e_steps = guide if guide.fixed_params else dataclasses.replace(guide, fixed_params=True)
    return _latent_posterior(e_steps, params, obs, valid, last, rng_key, num_sweeps, u)


def context_posterior(
    guide: SLDSGuide,
    params: SLDSParams,
    context: jax.Array,
    mask: jax.Array | None = None,
    rng_key: jax.Array | None = None,
    num_sweeps: int = 5,
    inputs: jax.Array | None = None,
) -> ContextPosterior:
    """The belief over (z_C, x_C) after each agent's context (see the module docstring).

    Args:
        guide: the :class:`SLDSGuide` of the model (its ``model`` is used; for the latent model it runs
            with ``fixed_params=True`` whatever its own setting).
        params: point parameters (e.g. fitted).
        context: [A, C, N] observations of the first C steps (N = obs_dim; = D for the observed-state model).
        mask: [A, C] valid flags (default all valid); the posterior is at each agent's last valid step.
        rng_key: key of the guide's Monte Carlo draws (latent recurrent models; default PRNGKey(0)).
        num_sweeps: E-step sweeps of the guide (latent model; the observed-state filter is exact).
        inputs: [A, C, M] the context steps' inputs (input-driven transitions only).

    Returns:
        :class:`ContextPosterior` with z_probs [A, K], x_mean [A, D], x_cov [A, D, D].
    """
    model = guide.model
    num_sweeps = _positive_int(num_sweeps, "num_sweeps")
    _check_params(model, params)
    return _posterior(guide, params, _prepare_context(model, context, mask, inputs), rng_key, num_sweeps)


# --- futures --------------------------------------------------------------------------------------


@partial(jax.jit, static_argnames=("model", "horizon", "num_samples", "observation_noise", "max_gap"))
def _sample(
    rng_key,
    model: SLDS,
    params,
    z_probs,
    x_mean,
    x_cov,
    gap,
    horizon: int,
    num_samples,
    observation_noise,
    max_gap,
    inputs=None,
):
    # every draw is batched over [A, S] from one key per step (a vmap over per-agent keys gives the
    # same distribution, but a vmapped threefry compiles for seconds per call site), and flat
    # (threefry compiles several times faster for 1-d shapes)
    num_agents, d = x_mean.shape
    batch = (num_agents, num_samples)
    # a square root that also takes singular (e.g. zero, observed) covariances
    evals, evecs = jnp.linalg.eigh(0.5 * (x_cov + jnp.swapaxes(x_cov, -1, -2)))
    roots = evecs * jnp.sqrt(jnp.clip(evals, 0.0))[..., None, :]
    k_z, k_x, k_steps = jax.random.split(rng_key, 3)
    # z_C by inverse CDF, one uniform per draw
    cdf = jnp.cumsum(z_probs / jnp.sum(z_probs, -1, keepdims=True), axis=-1)  # [A, K]
    u = flat_random.uniform(k_z, batch, cdf.dtype) * cdf[:, -1:]
    z0 = jnp.minimum(jnp.sum(cdf[:, None, :] <= u[..., None], axis=-1), cdf.shape[-1] - 1)
    x0 = x_mean[:, None, :] + jnp.einsum(
        "aij,asj->asi", roots, flat_random.normal(k_x, (*batch, d), x_mean.dtype)
    )
    obs_sd = jnp.sqrt(params.obs_var)

    def step(carry, step_data):
        key_t, u_t = step_data  # u_t [A, M] or None: every sample of an agent sees its input
        k_dyn, k_obs = jax.random.split(key_t)
        z, x = sample_step(k_dyn, params, model.transitions, *carry, None if u_t is None else u_t[:, None, :])
        if model.observed_state:
            y = x
        else:
            y = x @ params.C.T + params.d
            if observation_noise:
                y = y + obs_sd * flat_random.normal(k_obs, y.shape, y.dtype)
        return (z, x), y

    u_steps = None if inputs is None else jnp.swapaxes(inputs, 0, 1)  # [G + H, A, M]
    _, ys = jax.lax.scan(step, (z0, x0), (jax.random.split(k_steps, max_gap + horizon), u_steps))  # [G + H, A, S, N]
    if max_gap:
        # agent a's future starts gap[a] steps into the rollout
        idx = gap[None, :] + jnp.arange(horizon)[:, None]  # [H, A]
        ys = jnp.take_along_axis(ys, idx[:, :, None, None], axis=0)
    return jnp.transpose(ys, (1, 2, 0, 3))


def sample_futures(
    rng_key: jax.Array,
    model: SLDS,
    params: SLDSParams,
    posterior: ContextPosterior,
    horizon: int,
    num_samples: int = 300,
    observation_noise: bool = True,
    gap: jax.Array | None = None,
    inputs: jax.Array | None = None,
) -> jax.Array:
    """Futures from the model given the context belief (see the module docstring).

    Args:
        rng_key: PRNG key; the same key gives the same samples.
        model: the SLDS. params: its point parameters.
        posterior: :class:`ContextPosterior` of A agents.
        horizon: H >= 1 future steps. num_samples: S >= 1 trajectories per agent.
        observation_noise: add the emission noise N(0, diag(obs_var)) to y (latent model; the
            observed-state model returns the states x themselves).
        gap: [A] int >= 0 (default 0): steps between the posterior's step and the start of the returned
            future, propagated through the model but not returned (an agent whose context ends early):
            ``C - 1 - (the agent's last valid context step)`` aligns every agent's futures with window
            steps C..C+H-1, as :func:`predict` does. Its maximum is a static length: one compile per value.
        inputs: [A, max(gap) + H, M] (input-driven transitions only): row j holds agent a's input at the
            j-th step after its posterior's step, the step whose switch it drives (rows past
            ``gap[a] + H`` are propagated but not returned).

    Returns:
        [A, S, H, N] sampled y_{C+1..C+H} (x for the observed-state model).
    """
    horizon = _positive_int(horizon, "horizon")
    num_samples = _positive_int(num_samples, "num_samples")
    _check_params(model, params)
    k, d = model.num_states, model.latent_dim
    z_probs, x_mean, x_cov = (jnp.asarray(a) for a in posterior)
    if z_probs.ndim != 2 or z_probs.shape[1] != k or z_probs.shape[0] < 1:
        raise ValueError(f"posterior.z_probs must be [agents, K={k}], got shape {z_probs.shape}")
    num_agents = z_probs.shape[0]
    if x_mean.shape != (num_agents, d):
        raise ValueError(f"posterior.x_mean must be {(num_agents, d)} (agents, D), got {x_mean.shape}")
    if x_cov.shape != (num_agents, d, d):
        raise ValueError(f"posterior.x_cov must be {(num_agents, d, d)} (agents, D, D), got {x_cov.shape}")
    if _is_concrete(z_probs, x_mean, x_cov):
        for name, value in zip(ContextPosterior._fields, (z_probs, x_mean, x_cov), strict=True):
            finite = np.isfinite(np.asarray(value)).reshape(num_agents, -1).all(1)
            if not finite.all():
                raise ValueError(f"posterior.{name} is not finite for agent {int(np.flatnonzero(~finite)[0])}")
        zp = np.asarray(z_probs)
        bad = (zp < 0).any(1) | (zp.sum(1) <= 0)
        if bad.any():
            raise ValueError(f"posterior.z_probs of agent {int(np.flatnonzero(bad)[0])} is not a distribution")
    if gap is None:
        gap_arr, max_gap = jnp.zeros(num_agents, int), 0
    else:
        if isinstance(gap, jax.core.Tracer):
            raise ValueError("gap must be concrete (its maximum sets the length of the compiled scan)")
        g = np.asarray(gap)
        if g.shape != (num_agents,) or g.dtype.kind not in "iu" or (g < 0).any():
            raise ValueError(f"gap must be [agents] = ({num_agents},) non-negative ints, got {g.shape} {g.dtype}")
        gap_arr, max_gap = jnp.asarray(g), int(g.max())
    u = None
    if inputs is not None or model.transitions.input_dim:
        if isinstance(inputs, jax.core.Tracer):
            raise ValueError("sample_futures checks the inputs on the host: pass concrete arrays, not tracers")
        check_inputs(inputs, None, model.transitions.input_dim, (num_agents, max_gap + horizon), "future")
        u = jnp.asarray(inputs, x_mean.dtype)
    return _sample(
        rng_key,
        model,
        params,
        z_probs,
        x_mean,
        x_cov,
        gap_arr,
        horizon,
        num_samples,
        bool(observation_noise),
        max_gap,
        u,
    )


def predict(
    rng_key: jax.Array,
    guide: SLDSGuide,
    params: SLDSParams,
    context: jax.Array,
    horizon: int,
    num_samples: int = 300,
    mask: jax.Array | None = None,
    num_sweeps: int = 5,
    inputs: jax.Array | None = None,
) -> jax.Array:
    """:func:`context_posterior` then :func:`sample_futures`: [A, S, H, N] sampled y (x for the
    observed-state model) at window steps C..C+H-1 (0-based; y_{C+1..C+H} in 1-based steps) for
    every agent, including those whose valid context ends before step C - 1 (propagated through
    the rest of the window). ``inputs`` [A, C + H, M] (input-driven transitions only): the inputs of
    the window's steps, the context's and the future's (known in advance: planned actions, signals)."""
    horizon = _positive_int(horizon, "horizon")
    num_samples = _positive_int(num_samples, "num_samples")
    num_sweeps = _positive_int(num_sweeps, "num_sweeps")
    model = guide.model
    _check_params(model, params)
    context_steps = np.shape(context)[1] if np.ndim(context) == 3 else 0
    window = None
    if inputs is not None:
        if isinstance(inputs, jax.core.Tracer):
            raise ValueError("predict checks the inputs on the host: pass concrete arrays, not tracers")
        window = np.asarray(inputs, dtype=float)
        # [agents, C + H, M]: the context's steps, then the future's
        window_shape = (np.shape(context)[0], context_steps + horizon)
        check_input_shape(window, model.transitions.input_dim, window_shape, "predict")
    ctx = _prepare_context(model, context, mask, None if window is None else window[:, :context_steps])
    k_post, k_future = jax.random.split(rng_key)
    posterior = _posterior(guide, params, ctx, k_post, num_sweeps)
    future = None
    if window is not None:
        # agent a's posterior is at window step C - 1 - gap[a]; rollout step j drives window step
        # C - gap[a] + j (steps past the window are propagated, never returned: any input will do)
        steps = context_steps - ctx.gap[:, None] + np.arange(int(ctx.gap.max()) + horizon)[None, :]
        future = np.take_along_axis(window, np.minimum(steps, window.shape[1] - 1)[..., None], axis=1)
    return sample_futures(k_future, model, params, posterior, horizon, num_samples, gap=ctx.gap, inputs=future)


__all__ = ["ContextPosterior", "context_posterior", "predict", "sample_futures"]
