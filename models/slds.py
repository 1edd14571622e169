"""Switching linear dynamical systems as NumPyro models: SLDS, recurrent SLDS (rSLDS) and the
recurrent-only rSLDS, whose transitions, dynamics and emissions are parts passed in
(:mod:`~navsds.models.slds_transitions`, :mod:`~navsds.models.slds_linear_dynamics`,
:mod:`~navsds.models.slds_emissions`); ``emissions=None`` is the observed-state variant, a recurrent
autoregressive HMM. Ragged batches are masked; z is enumerated in a scan. The model, its sites and
its priors are written out in :doc:`/models/slds`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro import handlers
from numpyro.contrib.control_flow import scan

from navsds.models.slds_emissions import GaussianEmissions, GeneralEmissions, LinearGaussianEmissions  # noqa: F401
from navsds.models.slds_linear_dynamics import AffineGaussianDynamics, LinearGaussianDynamics
from navsds.models.slds_params import SLDSParams, log_density_at
from navsds.models.slds_transitions import RecurrentTransitions, SLDSTransitions, Transitions  # noqa: F401
from navsds.numerics import flat_random


@dataclass(frozen=True)
class SLDS:
    """Switching linear dynamical system over ragged batches of sequences (see the module docstring).

    Sites under ``name``: ``pi0``, transition parameters (``P`` | ``log_P``, ``R``, ``r``),
    ``dynamics/...``, ``emissions/...``, and per step (scanned, leading time axis) ``z``
    (enumerated), ``x`` [T, B, D] and ``y`` [T, B, N] (observed). In the observed-state variant
    (``emissions=None``) the site ``x`` is the data and there is no ``y``.

    Attributes:
        num_states: K >= 1. latent_dim: D >= 1. obs_dim: N >= 1 (= D for the observed-state variant).
        transitions, dynamics, emissions: the parts; ``emissions=None`` for the observed state.
        name: scope prefix.
    """

    num_states: int
    latent_dim: int
    obs_dim: int | None = None
    transitions: SLDSTransitions = field(default_factory=RecurrentTransitions)
    dynamics: LinearGaussianDynamics = field(default_factory=AffineGaussianDynamics)
    emissions: LinearGaussianEmissions | None = field(default_factory=GeneralEmissions)
    name: str = "slds"

    def __post_init__(self) -> None:
        if int(self.num_states) < 1:
            raise ValueError(f"num_states (K) must be >= 1, got {self.num_states}")
        if int(self.latent_dim) < 1:
            raise ValueError(f"latent_dim (D) must be >= 1, got {self.latent_dim}")
        if self.obs_dim is None:
            object.__setattr__(self, "obs_dim", self.latent_dim)
        if int(self.obs_dim) < 1:
            raise ValueError(f"obs_dim (N) must be >= 1, got {self.obs_dim}")
        if self.emissions is None and self.obs_dim != self.latent_dim:
            raise ValueError("the observed-state variant (emissions=None) needs obs_dim == latent_dim")
        parts = (
            ("transitions", self.transitions, SLDSTransitions, "StationaryTransitions, RecurrentTransitions, ..."),
            ("dynamics", self.dynamics, LinearGaussianDynamics, "AffineGaussianDynamics, ..."),
            ("emissions", self.emissions, (LinearGaussianEmissions, type(None)), "GeneralEmissions, ..., or None"),
        )
        for name, part, base, examples in parts:
            if not isinstance(part, base):
                raise ValueError(f"SLDS.{name} must be one of the {name} parts ({examples}), got {part!r}")
        if self.emissions is not None:
            self.emissions.check_dims(self.obs_dim, self.latent_dim)

    @property
    def observed_state(self) -> bool:
        return self.emissions is None

    def sample_params(self) -> SLDSParams:
        """Sample every parameter site (call inside the model's scope) and assemble them."""
        k, d, n = self.num_states, self.latent_dim, self.obs_dim
        log_init, trans_logits, R, r, W = self.transitions.sample(k, d)
        with handlers.scope(prefix="dynamics", divider="/"):
            init_mean, init_cov, A, b, Q = self.dynamics.sample(k, d)
        if self.emissions is None:
            C, dd, obs_var = jnp.eye(d), jnp.zeros(d), jnp.ones(d)
        else:
            with handlers.scope(prefix="emissions", divider="/"):
                C, dd, obs_var = self.emissions.sample(n, d)
        return SLDSParams(log_init, trans_logits, R, r, init_mean, init_cov, A, b, Q, C, dd, obs_var, W)

    def site_values(self, params: SLDSParams) -> dict[str, jax.Array]:
        """The parameter sites (full names) at point parameters, e.g. for ``handlers.substitute``."""
        sites = self.transitions.site_values(params)
        sites.update({f"dynamics/{k}": v for k, v in self.dynamics.site_values(params).items()})
        if self.emissions is not None:
            sites.update({f"emissions/{k}": v for k, v in self.emissions.site_values(params).items()})
        return {f"{self.name}/{k}": v for k, v in sites.items()}

    def log_prior(self, params: SLDSParams) -> jax.Array:
        """log p(params) in the site parameterisation (precisions, weights), exactly as the model."""

        def prior():
            with handlers.scope(prefix=self.name, divider="/"):
                self.sample_params()

        return log_density_at(prior, self.site_values(params))[1]

    def __call__(
        self,
        obs: jax.Array | None = None,
        mask: jax.Array | None = None,
        num_sequences: int | None = None,
        num_steps: int | None = None,
        inputs: jax.Array | None = None,
    ) -> None:
        """The generative model. ``obs`` [B, T, N] (y, or x for the observed-state variant) or None
        with ``num_sequences`` and ``num_steps`` to sample; ``mask`` [B, T] bool marks valid steps;
        ``inputs`` [B, T, M] the exogenous inputs of input-driven transitions (the transitions'
        ``input_dim`` = M; their values at padded steps are ignored)."""
        if obs is not None:
            num_sequences, num_steps = obs.shape[0], obs.shape[1]
        if num_sequences is None or num_steps is None:
            raise ValueError("SLDS needs obs, or num_sequences and num_steps to sample")
        check_input_shape(inputs, self.transitions.input_dim, (num_sequences, num_steps), type(self).__name__)
        with handlers.scope(prefix=self.name, divider="/"):
            p = self.sample_params()
        # the scanned sites carry the prefix in their names: numpyro's enumerated scan looks up
        # "_PREV_<name>" and does not see a scope handler's prefix
        site = f"{self.name}/"
        valid = jnp.ones((num_sequences, num_steps), bool) if mask is None else jnp.asarray(mask, bool)
        obs_t = None if obs is None else jnp.swapaxes(obs, 0, 1)
        q_chol, init_chol = jnp.linalg.cholesky(p.Q), jnp.linalg.cholesky(p.init_cov)
        d = self.latent_dim

        def step(carry, step_data):
            z_prev, x_prev = carry
            t, valid_t, obs_now, u_now = step_data
            if u_now is not None:
                u_now = jnp.where(valid_t[:, None], u_now, 0.0)
            with numpyro.plate("sequences", num_sequences, dim=-1):
                logits = self.transitions.logits(p, z_prev, x_prev, u_now)
                logits = jnp.where(t == 0, p.log_init, logits)
                z = numpyro.sample(site + "z", dist.Categorical(logits=logits), infer={"enumerate": "parallel"})
                loc = jnp.where(
                    t == 0, p.init_mean[z], jnp.einsum("...ij,...j->...i", p.A[z], x_prev) + p.b[z]
                )
                tril = jnp.where(t == 0, init_chol[z], q_chol[z])
                with handlers.mask(mask=valid_t):
                    x = numpyro.sample(
                        site + "x",
                        dist.MultivariateNormal(loc, scale_tril=tril),
                        obs=obs_now if self.observed_state else None,
                    )
                    if not self.observed_state:
                        numpyro.sample(
                            site + "y",
                            dist.Normal(jnp.einsum("ij,...j->...i", p.C, x) + p.d, jnp.sqrt(p.obs_var)).to_event(1),
                            obs=obs_now,
                        )
            return (z, x), None

        init = (jnp.zeros(num_sequences, jnp.result_type(int)), jnp.zeros((num_sequences, d)))
        xs = (jnp.arange(num_steps), valid.T, obs_t, None if inputs is None else jnp.swapaxes(inputs, 0, 1))
        scan(step, init, xs, length=num_steps)


def sample_step(
    rng_key: jax.Array,
    params: SLDSParams,
    transitions: SLDSTransitions,
    z_prev: jax.Array,
    x_prev: jax.Array,
    u_now: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """One step t >= 1 of the generative model at point parameters, for any batch shape:
    ``z_t ~ Cat(softmax(logits(z_{t-1}, x_{t-1}, u_t)))`` and ``x_t ~ N(A_z x_{t-1} + b_z, Q_z)``.
    ``z_prev`` [...] int, ``x_prev`` [..., D], ``u_now`` [..., M] (input-driven transitions only)
    -> (z [...], x [..., D]); no emission."""
    k_z, k_x = jax.random.split(rng_key)
    # inverse CDF of the unnormalised probabilities: one uniform per draw (Gumbel-max needs K, and
    # dominates a long rollout's cost); the running sum as a triangular matmul (faster than cumsum
    # on CPU); the draws flat then reshaped (threefry compiles several times faster for 1-d shapes)
    logits = transitions.logits(params, z_prev, x_prev, u_now)
    k = logits.shape[-1]
    weights = jnp.exp(logits - jnp.max(logits, axis=-1, keepdims=True))
    cdf = jnp.matmul(weights, jnp.triu(jnp.ones((k, k), weights.dtype)), precision=jax.lax.Precision.HIGHEST)
    u = flat_random.uniform(k_z, (*cdf.shape[:-1], 1), cdf.dtype) * cdf[..., -1:]
    z = jnp.minimum(jnp.sum(cdf <= u, axis=-1), k - 1)  # min: u * total rounded up to the total
    loc = jnp.einsum("...ij,...j->...i", params.A[z], x_prev) + params.b[z]
    eps = flat_random.normal(k_x, x_prev.shape, x_prev.dtype)
    return z, loc + jnp.einsum("...ij,...j->...i", jnp.linalg.cholesky(params.Q)[z], eps)


def check_sequences(obs: jax.Array, mask: jax.Array | None, dim: int, name: str, min_length: int = 1) -> None:
    """Clear errors for data the model cannot take (host-side, outside jit): shape [B, T, dim],
    non-finite values at valid steps, and sequences with fewer than ``min_length`` valid steps."""
    obs = np.asarray(obs)
    if obs.ndim != 3:
        raise ValueError(f"{name}: obs must be [sequences, steps, {dim}], got shape {obs.shape}")
    if obs.shape[2] != dim:
        raise ValueError(f"{name}: obs has {obs.shape[2]} features per step, the model {dim}")
    if 0 in obs.shape[:2]:
        raise ValueError(f"{name}: obs has no sequences or no steps (shape {obs.shape})")
    valid = np.ones(obs.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    if valid.shape != obs.shape[:2]:
        raise ValueError(f"{name}: mask must be {obs.shape[:2]}, got {valid.shape}")
    bad = ~np.isfinite(obs) & valid[..., None]
    if bad.any():
        b, t, _ = np.argwhere(bad)[0]
        raise ValueError(f"{name}: obs has a non-finite value in sequence {b} at step {t} (mask it or clean it)")
    lengths = valid.sum(1)
    if (lengths < min_length).any():
        b = int(np.flatnonzero(lengths < min_length)[0])
        raise ValueError(f"{name}: sequence {b} has {lengths[b]} valid steps, fewer than the {min_length} needed")


def check_input_shape(inputs: jax.Array | None, input_dim: int, shape: tuple[int, int], name: str) -> None:
    """Shape errors for exogenous inputs (static, so also under jit): None exactly when ``input_dim``
    is 0, else [B, T, input_dim] with (B, T) = ``shape``, the data's."""
    if inputs is None:
        if input_dim:
            raise ValueError(f"{name}: the transitions take {input_dim} inputs per step (pass inputs [B, T, M])")
        return
    if not input_dim:
        raise ValueError(f"{name}: inputs were given but the transitions take none (input_dim = 0)")
    if tuple(inputs.shape) != (*shape, input_dim):
        want = (*shape, input_dim)
        raise ValueError(f"{name}: inputs must be [sequences, steps, inputs] = {want}, got {tuple(inputs.shape)}")


def check_inputs(inputs: jax.Array | None, mask: jax.Array | None, input_dim: int, shape: tuple[int, int],
                 name: str) -> None:
    """:func:`check_input_shape`, and (host-side) no non-finite input at a valid step."""
    check_input_shape(inputs, input_dim, shape, name)
    if inputs is None:
        return
    u = np.asarray(inputs)
    valid = np.ones(shape, bool) if mask is None else np.asarray(mask, bool)
    bad = ~np.isfinite(u) & valid[..., None]
    if bad.any():
        b, t, _ = np.argwhere(bad)[0]
        raise ValueError(f"{name}: inputs have a non-finite value in sequence {b} at step {t} (mask it or clean it)")
