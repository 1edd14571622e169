"""Fitting an (r)SLDS and forecasting with the fit, for tracks or any [B, T, D] array: the data are
divided by a per-dimension scale, the Laplace-EM guide is run by CAVI, and the fit
(:class:`SLDSFitted`) maps its forecasts back to the data's units. The kinematic state of tracks
(position and velocity) is the Table 1 predictors' and the slot dynamics' input.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from navsds.inference.cavi import CAVI
from navsds.inference.forecast import predict
from navsds.inference.guides.laplace_em import SLDSGuide
from navsds.models.slds import SLDS
from navsds.models.slds_emissions import LinearGaussianEmissions
from navsds.models.slds_params import SLDSParams
from navsds.models.slds_transitions import RecurrentTransitions, SLDSTransitions


class SLDSFitted(NamedTuple):
    """A fitted SLDS.

    Attributes:
        guide: the Laplace-EM guide it was fitted with (its ``model`` is the SLDS).
        params: the point parameters, in the scaled units the model saw.
        scale: [N] the per-dimension scale the data were divided by (data units per model unit).
    """

    guide: SLDSGuide
    params: SLDSParams
    scale: np.ndarray

    @property
    def model(self) -> SLDS:
        return self.guide.model

    def forecast(
        self,
        rng_key: jax.Array,
        context: Any,
        horizon: int,
        num_samples: int = 300,
        mask: Any = None,
        num_sweeps: int = 5,
        inputs: Any = None,
    ) -> jax.Array:
        """[A, S, H, N] sampled futures in the data's units, each agent conditioned on its ``context``
        [A, C, N] (data units; ``mask`` [A, C]; ``inputs`` [A, C + H, M] for input-driven transitions):
        :func:`~navsds.inference.forecast.predict` on the scaled context, mapped back."""
        scaled = jnp.asarray(np.asarray(context) / self.scale)
        futures = predict(rng_key, self.guide, self.params, scaled, horizon, num_samples, mask, num_sweeps, inputs)
        return futures * jnp.asarray(self.scale)


def kinematic_state(tracks: Any) -> np.ndarray:
    """[A, T, 4] (x, y, vx, vy) per step of ``tracks``: anything with ``positions`` and
    ``velocities`` [A, T, 2] (metres, m/s), e.g. :class:`~navsds.datasets.types.AgentTracks`."""
    return np.concatenate([np.asarray(tracks.positions), np.asarray(tracks.velocities)], axis=-1)


def kinematic_scale(state: np.ndarray) -> np.ndarray:
    """[4] the scale of a kinematic state [A, T, 4]: the RMS of the positions (both axes pooled,
    metres) and of the velocities (m/s), so that one prior scale fits both and a rotation of the
    frame changes nothing."""
    state = np.asarray(state)
    pos_rms = np.sqrt(np.mean(state[..., :2] ** 2)) + 1e-6
    vel_rms = np.sqrt(np.mean(state[..., 2:] ** 2)) + 1e-6
    return np.array([pos_rms, pos_rms, vel_rms, vel_rms])


def fit_slds(
    rng_key: jax.Array,
    guide: SLDSGuide,
    obs: Any,
    scale: Any = None,
    *,
    num_sweeps: int = 25,
    mask: Any = None,
    inputs: Any = None,
    num_restarts: int = 1,
    progress_bar: bool = True,
) -> SLDSFitted:
    """Fit ``guide.model`` to ``obs`` [B, T, N] (data units) divided by ``scale`` [N] (default ones):
    ``num_sweeps`` Laplace-EM sweeps by :class:`~navsds.inference.cavi.CAVI` from ``num_restarts``
    initialisations (the best final ELBO kept). ``mask`` [B, T] marks valid steps, ``inputs``
    [B, T, M] drive input-driven transitions.

    Raises:
        ValueError: a scale that is not [N] positive finite numbers, or data the guide refuses (named).
    """
    obs = np.asarray(obs)
    n = obs.shape[-1] if obs.ndim else 0
    scale = np.ones(n) if scale is None else np.asarray(scale, dtype=float)
    if scale.shape != (n,) or not (np.isfinite(scale).all() and (scale > 0).all()):
        raise ValueError(f"scale must be {n} positive finite numbers (one per data dimension), got {scale!r}")
    args = (jnp.asarray(obs / scale),) if mask is None else (jnp.asarray(obs / scale), jnp.asarray(mask, bool))
    kwargs = {} if inputs is None else {"inputs": jnp.asarray(inputs)}
    run = CAVI(guide.model, guide).run(
        rng_key, num_sweeps, *args, num_restarts=num_restarts, progress_bar=progress_bar, **kwargs
    )
    return SLDSFitted(guide, run.state.params, scale)


def fit_kinematic_slds(
    rng_key: jax.Array,
    tracks: Any,
    *,
    num_states: int = 10,
    transitions: SLDSTransitions | None = None,
    emissions: LinearGaussianEmissions | None = None,
    num_sweeps: int = 25,
    lbfgs_steps: int = 3,
    init_arhmm_iters: int = 10,
    init_restarts: int = 2,
    progress_bar: bool = True,
) -> SLDSFitted:
    """An rSLDS over the kinematic state of ``tracks`` (:func:`kinematic_state`, each track in its own
    frame), divided by :func:`kinematic_scale`: K = ``num_states`` intents, ``transitions`` (default
    :class:`~navsds.models.slds_transitions.RecurrentTransitions`), ``emissions`` None (the observed
    state: exact EM) or a part (e.g. ``IdentityEmissions`` for noisy tracks: Laplace-EM), fitted by
    :func:`fit_slds` with the guide's ``lbfgs_steps``, ``init_arhmm_iters`` and ``init_restarts``."""
    state = kinematic_state(tracks)
    transitions = RecurrentTransitions() if transitions is None else transitions
    model = SLDS(num_states, 4, 4, transitions=transitions, emissions=emissions)
    guide = SLDSGuide(model, lbfgs_steps=lbfgs_steps, init_arhmm_iters=init_arhmm_iters, init_restarts=init_restarts)
    return fit_slds(rng_key, guide, state, kinematic_scale(state), num_sweeps=num_sweeps, progress_bar=progress_bar)


__all__ = ["SLDSFitted", "fit_kinematic_slds", "fit_slds", "kinematic_scale", "kinematic_state"]
