"""Switching linear dynamical systems as NumPyro models: SLDS, recurrent SLDS (rSLDS) and the
recurrent-only rSLDS, with swappable transitions, dynamics and emissions.

Per sequence, discrete intent z_t in {0..K-1}, continuous state x_t in R^D, observation y_t in R^N:

- ``z_0 ~ Cat(pi0)``, ``z_t | z_{t-1}, x_{t-1} ~ Cat(softmax(logits))`` with logits by
  :class:`Transitions`: ``stationary`` log P[z_{t-1}], ``recurrent`` log_P[z_{t-1}] + R x_{t-1} + r,
  ``recurrent_only`` R x_{t-1} + r; either recurrent kind optionally with exogenous inputs u_t in R^M
  (``Transitions(input_dim=M)``), which add W u_t to the logits of z_t (``inputs`` [B, T, M]: the
  input at step t drives the switch into z_t, as in ssm's input-driven transitions);
- ``x_0 | z_0 = k ~ N(mu0_k, Q0_k)``, ``x_t | z_t = k ~ N(A_k x_{t-1} + b_k, Q_k)``
  (:class:`AffineGaussianDynamics`);
- ``y_t | x_t ~ N(C x_t + d, diag(s))`` (:class:`GaussianEmissions`; C general or the identity), or
  no emissions at all: the observed-state variant, where x is the data and the model is a recurrent
  autoregressive HMM (ARHMM).

Every parameter is a sample site with a conjugate prior where the M-step is closed form: pi0 and the
stationary rows ~ Dirichlet; per state, precision Q_k^-1 ~ Wishart and [A_k b_k] | Q_k ~ matrix
normal; (mu0_k, Q0_k^-1) ~ Normal-Wishart; per output, precision 1/s_n ~ Gamma and [C_n d_n] | s_n
~ Normal; the recurrence weights (log_P, R, r, W) ~ Normal (their M-step is Newton / L-BFGS).

Ragged batches: ``obs`` [B, T, N] padded with ``mask`` [B, T] bool. Padded steps mask the x and y
sites; z keeps its (normalised) transition there, so it sums out to exactly 1 and a padded sequence
has exactly the likelihood of the unpadded one. Time runs in ``numpyro.contrib.control_flow.scan``
and z carries ``infer={"enumerate": "parallel"}``. Sum z out with ``numpyro.contrib.funsor.log_density``
under ``enum`` (tested against brute force): numpyro 0.22's ``TraceEnum_ELBO`` silently returns a
wrong value for enumerated sites inside ``scan`` (it never eliminates the Markov time dimension;
-27.74 against the exact -23.96 on a 3-step HMM), so SVI runs on the same joint with z summed out by
the forward algorithm instead (:class:`~navsds.inference.collapsed.CollapsedSLDS`).

The pure functions :func:`transition_log_probs`, :func:`dynamics_log_lik` and
:func:`emission_log_lik` give the model's log densities of one sequence at point parameters
(:class:`SLDSParams`); inference builds on them, and on the weighted forms the Laplace-EM sweep needs
without forming [T-1, K, K] arrays: :func:`transition_log_lik` (sum of weighted transition log
probabilities), :func:`transition_normaliser` (one log normaliser per row and step) and
:func:`transition_curvature` (its negative Hessian in x). :func:`sample_step` draws one step of the model
(z_t, x_t given z_{t-1}, x_{t-1}) at point parameters, for forecasting.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from jax.scipy.linalg import solve_triangular
from jax.scipy.special import logsumexp
from numpyro import handlers
from numpyro.contrib.control_flow import scan

from navsds.numerics import flat_random, small_linalg
from navsds.numerics.constants import LOG_2PI

TransitionKind = Literal["stationary", "recurrent", "recurrent_only"]
EmissionKind = Literal["general", "identity", "orthogonal"]



class SLDSParams(NamedTuple):
    """Point parameters of an SLDS (K states, D latent dims, N outputs).

    Attributes:
        log_init: [K] log pi0 (normalised).
        trans_logits: [K, K] stationary: log P (rows normalised); recurrent: the z_{t-1} logits
            log_P (unnormalised); recurrent_only: zeros (unused).
        R: [K, D] recurrence weights on x_{t-1} (zeros for stationary).
        r: [K] recurrence biases (zeros for stationary).
        init_mean: [K, D]. init_cov: [K, D, D].
        A: [K, D, D]. b: [K, D]. Q: [K, D, D] dynamics noise covariance.
        C: [N, D]. d: [N]. obs_var: [N] diagonal emission noise variance (the observed-state
            variant carries C = I, d = 0, obs_var = 1, unused).
        W: [K, M] input weights of input-driven transitions, or None (no inputs; the default, so
            that models without inputs carry nothing for them).
    """

    log_init: jax.Array
    trans_logits: jax.Array
    R: jax.Array
    r: jax.Array
    init_mean: jax.Array
    init_cov: jax.Array
    A: jax.Array
    b: jax.Array
    Q: jax.Array
    C: jax.Array
    d: jax.Array
    obs_var: jax.Array
    W: jax.Array | None = None


# --- swappable parts ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Transitions:
    """The discrete transition model and its prior.

    Attributes:
        kind: "stationary" (P[z_{t-1}, z_t]), "recurrent" (log_P[z_{t-1}] + R x_{t-1} + r) or
            "recurrent_only" (R x_{t-1} + r: z_t ignores z_{t-1}).
        concentration: Dirichlet concentration of pi0 and of the stationary rows (>= 1 keeps the MAP
            interior).
        stickiness: extra Dirichlet mass on the diagonal of the stationary rows.
        logit_scale: prior standard deviation of log_P and r.
        weight_scale: prior standard deviation of R (logits per unit of x) and of W (logits per unit
            of input).
        input_dim: M >= 0 exogenous inputs per step driving the recurrent kinds' switches (W u_t in
            the logits of z_t); 0, the default, for none.
    """

    kind: TransitionKind = "recurrent"
    concentration: float = 1.0
    stickiness: float = 0.0
    logit_scale: float = 10.0
    weight_scale: float = 10.0
    input_dim: int = 0

    def __post_init__(self) -> None:
        if self.kind not in ("stationary", "recurrent", "recurrent_only"):
            raise ValueError(f"transitions kind must be stationary, recurrent or recurrent_only, got {self.kind!r}")
        if self.concentration <= 0 or self.logit_scale <= 0 or self.weight_scale <= 0:
            raise ValueError("Transitions: concentration, logit_scale and weight_scale must be positive")
        if int(self.input_dim) != self.input_dim or self.input_dim < 0:
            raise ValueError(f"Transitions: input_dim must be a whole number >= 0, got {self.input_dim}")
        if self.input_dim and self.kind == "stationary":
            raise ValueError(
                "Transitions: inputs drive the recurrent kinds only (stationary transitions have a closed-form "
                "Dirichlet M-step that inputs would break); use kind='recurrent' with input_dim"
            )

    def sample(self, num_states: int, latent_dim: int) -> tuple[jax.Array, ...]:
        """Sample sites ``pi0`` and the transition parameters; returns (log_init, trans_logits, R, r, W),
        W None without inputs."""
        k, d = num_states, latent_dim
        pi0 = numpyro.sample("pi0", dist.Dirichlet(jnp.full(k, self.concentration)))
        zeros_r = jnp.zeros((k, d))
        if self.kind == "stationary":
            conc = jnp.full((k, k), self.concentration) + self.stickiness * jnp.eye(k)
            P = numpyro.sample("P", dist.Dirichlet(conc).to_event(1))
            return jnp.log(pi0), jnp.log(P), zeros_r, jnp.zeros(k), None
        R = numpyro.sample("R", dist.Normal(0.0, self.weight_scale).expand([k, d]).to_event(2))
        r = numpyro.sample("r", dist.Normal(0.0, self.logit_scale).expand([k]).to_event(1))
        W = None
        if self.input_dim:
            W = numpyro.sample("W", dist.Normal(0.0, self.weight_scale).expand([k, self.input_dim]).to_event(2))
        if self.kind == "recurrent":
            log_P = numpyro.sample("log_P", dist.Normal(0.0, self.logit_scale).expand([k, k]).to_event(2))
        else:
            log_P = jnp.zeros((k, k))
        return jnp.log(pi0), log_P, R, r, W

    def site_values(self, params: SLDSParams) -> dict[str, jax.Array]:
        sites = {"pi0": jnp.exp(params.log_init)}
        if self.kind == "stationary":
            sites["P"] = jnp.exp(params.trans_logits)
            return sites
        sites.update(R=params.R, r=params.r)
        if self.input_dim:
            sites["W"] = params.W
        if self.kind == "recurrent":
            sites["log_P"] = params.trans_logits
        return sites


@dataclass(frozen=True)
class AffineGaussianDynamics:
    """Per-state affine Gaussian dynamics ``x_t = A_k x_{t-1} + b_k + N(0, Q_k)`` and the initial
    state ``x_0 ~ N(mu0_k, Q0_k)``, with matrix-normal-Wishart priors.

    Prior: ``Q_k^-1 ~ Wishart(dof, scale = (dof noise_var I)^-1)`` (dof pseudo-steps of variance
    ``noise_var``); ``[A_k b_k] | Q_k ~ MN([weight_mean I, 0], Q_k, diag(1/weight_precision,
    1/bias_precision))``. Initial state: ``Q0_k^-1 ~ Wishart(dof, (dof init_var I)^-1)``,
    ``mu0_k | Q0_k ~ N(0, Q0_k / init_precision)``.

    Attributes (units of x, per step): noise_var, dof (default D + 2 when None), weight_mean,
    weight_precision, bias_precision, init_var, init_precision.
    """

    noise_var: float = 0.01
    dof: float | None = None
    weight_mean: float = 1.0
    weight_precision: float = 1.0
    bias_precision: float = 1.0
    init_var: float = 1.0
    init_precision: float = 1e-2

    def __post_init__(self) -> None:
        for name in ("noise_var", "weight_precision", "bias_precision", "init_var", "init_precision"):
            if getattr(self, name) <= 0:
                raise ValueError(f"AffineGaussianDynamics.{name} must be positive, got {getattr(self, name)}")

    def prior_dof(self, latent_dim: int) -> float:
        return float(latent_dim + 2 if self.dof is None else self.dof)

    def weight_prior(self, latent_dim: int) -> tuple[jax.Array, jax.Array]:
        """(M0 [D, D+1], column precision V0^-1 [D+1, D+1]) of the matrix-normal prior on [A b]."""
        d = latent_dim
        m0 = jnp.concatenate([self.weight_mean * jnp.eye(d), jnp.zeros((d, 1))], axis=1)
        v0_inv = jnp.diag(jnp.concatenate([jnp.full(d, self.weight_precision), jnp.array([self.bias_precision])]))
        return m0, v0_inv

    def sample(self, num_states: int, latent_dim: int):
        """Sample sites; returns (init_mean, init_cov, A, b, Q)."""
        k, d = num_states, latent_dim
        nu = self.prior_dof(d)
        m0, v0_inv = self.weight_prior(d)
        with numpyro.plate("states", k):
            init_scale = jnp.eye(d) / (nu * self.init_var)
            init_prec = numpyro.sample("init_precision", dist.Wishart(nu, scale_matrix=init_scale))
            init_mean = numpyro.sample(
                "init_mean", dist.MultivariateNormal(jnp.zeros(d), precision_matrix=self.init_precision * init_prec)
            )
            prec = numpyro.sample("precision", dist.Wishart(nu, scale_matrix=jnp.eye(d) / (nu * self.noise_var)))
            Q = spd_inverse(prec)
            weights = numpyro.sample(
                "weights",
                dist.MatrixNormal(m0, jnp.linalg.cholesky(Q), jnp.linalg.cholesky(spd_inverse(v0_inv))),
            )
        return init_mean, spd_inverse(init_prec), weights[..., :d], weights[..., d], Q

    def site_values(self, params: SLDSParams) -> dict[str, jax.Array]:
        return {
            "init_precision": spd_inverse(params.init_cov),
            "init_mean": params.init_mean,
            "precision": spd_inverse(params.Q),
            "weights": jnp.concatenate([params.A, params.b[..., None]], axis=-1),
        }


@dataclass(frozen=True)
class GaussianEmissions:
    """``y_t = C x_t + d + N(0, diag(s))``; ``kind`` "general" (C [N, D] learned), "identity"
    (C = I, needs N = D, d learned) or "orthogonal" (C [N, D] with orthonormal columns, C^T C = I,
    needs N >= D: the latent state keeps the observations' units and scale, and is identifiable up to
    a rotation only, not up to any invertible map).

    Prior: per output ``1/s_n ~ Gamma(noise_shape, noise_shape * noise_var)`` (mean 1/noise_var) and
    ``[C_n d_n] | s_n ~ N(0, s_n / weight_precision I)`` (general; identity and orthogonal: ``d_n`` alone).
    Orthogonal: C is uniform (Haar) on the orthonormal N x D matrices, as the polar factor
    ``C = M (M^T M)^-1/2`` of a site ``frame`` M [N, D] of independent standard normals; at point
    parameters the site's value is C itself (its own polar factor).
    """

    kind: EmissionKind = "general"
    noise_var: float = 0.1
    noise_shape: float = 1.0
    weight_precision: float = 1e-2

    def __post_init__(self) -> None:
        if self.kind not in ("general", "identity", "orthogonal"):
            raise ValueError(f"emissions kind must be 'general', 'identity' or 'orthogonal', got {self.kind!r}")
        if self.noise_var <= 0 or self.noise_shape <= 0 or self.weight_precision <= 0:
            raise ValueError("GaussianEmissions: noise_var, noise_shape and weight_precision must be positive")

    def sample(self, obs_dim: int, latent_dim: int):
        """Sample sites; returns (C, d, obs_var)."""
        n, d = obs_dim, latent_dim
        with numpyro.plate("outputs", n):
            prec = numpyro.sample("precision", dist.Gamma(self.noise_shape, self.noise_shape * self.noise_var))
            cols = d + 1 if self.kind == "general" else 1
            scale = jax.lax.rsqrt(self.weight_precision * prec)[:, None] * jnp.ones(cols)
            w = numpyro.sample("weights", dist.Normal(0.0, scale).to_event(1))
        if self.kind == "general":
            C = w[..., :d]
        elif self.kind == "orthogonal":
            frame = numpyro.sample("frame", dist.Normal(jnp.zeros((n, d)), 1.0).to_event(2))
            C = polar_factor(frame)
        else:
            C = jnp.broadcast_to(jnp.eye(n, d), (*w.shape[:-1], n, d))
        return C, w[..., -1], 1.0 / prec

    def site_values(self, params: SLDSParams) -> dict[str, jax.Array]:
        w = jnp.concatenate([params.C, params.d[:, None]], 1) if self.kind == "general" else params.d[:, None]
        sites = {"precision": 1.0 / params.obs_var, "weights": w}
        if self.kind == "orthogonal":
            sites["frame"] = params.C
        return sites


def polar_factor(m: jax.Array) -> jax.Array:
    """[..., N, D] the orthonormal polar factor ``U V^T`` of ``m`` [..., N, D] (SVD ``m = U S V^T``, N >= D):
    the orthonormal matrix closest to ``m`` in Frobenius norm."""
    u, _, vt = jnp.linalg.svd(m, full_matrices=False)
    return u @ vt


# --- the model ------------------------------------------------------------------------------------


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
    transitions: Transitions = field(default_factory=Transitions)
    dynamics: AffineGaussianDynamics = field(default_factory=AffineGaussianDynamics)
    emissions: GaussianEmissions | None = field(default_factory=GaussianEmissions)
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
        if self.emissions is not None and self.emissions.kind == "identity" and self.obs_dim != self.latent_dim:
            raise ValueError("identity emissions need obs_dim == latent_dim")
        if self.emissions is not None and self.emissions.kind == "orthogonal" and self.obs_dim < self.latent_dim:
            raise ValueError(
                f"orthogonal emissions need obs_dim >= latent_dim (orthonormal columns), got N = {self.obs_dim}, "
                f"D = {self.latent_dim}"
            )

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

        # no argument validation: the hyperparameters were checked when the parts were built
        # (``__post_init__``), and numpyro's checks run eagerly, op by op, at every trace (~1 s the
        # first time, as every check op compiles; the substituted values are tracers under jit anyway)
        with numpyro.validation_enabled(False):
            tr = handlers.trace(handlers.substitute(handlers.seed(prior, 0), data=self.site_values(params))).get_trace()
        return sum(jnp.sum(s["fn"].log_prob(s["value"])) for s in tr.values() if s["type"] == "sample")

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
        ``inputs`` [B, T, M] the exogenous inputs of input-driven transitions (``Transitions.input_dim``
        = M; their values at padded steps are ignored)."""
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
        kind = self.transitions.kind

        def step(carry, step_data):
            z_prev, x_prev = carry
            t, valid_t, obs_now, u_now = step_data
            if u_now is not None:
                u_now = jnp.where(valid_t[:, None], u_now, 0.0)
            with numpyro.plate("sequences", num_sequences, dim=-1):
                logits = _logits(p, kind, z_prev, x_prev, u_now)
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


def _logits(
    p: SLDSParams, kind: TransitionKind, z_prev: jax.Array, x_prev: jax.Array, u_now: jax.Array | None = None
) -> jax.Array:
    """[..., K] transition logits of z_t given z_{t-1} (any batch shape), x_{t-1} [..., D] and, for
    input-driven transitions, the input u_t [..., M]."""
    if kind == "stationary":
        return p.trans_logits[z_prev]
    rec = _recurrence(p, x_prev, _drive(p, u_now))
    if kind == "recurrent_only":
        return rec
    return p.trans_logits[z_prev] + rec


def sample_step(
    rng_key: jax.Array,
    params: SLDSParams,
    kind: TransitionKind,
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
    logits = _logits(params, kind, z_prev, x_prev, u_now)
    k = logits.shape[-1]
    weights = jnp.exp(logits - jnp.max(logits, axis=-1, keepdims=True))
    cdf = jnp.matmul(weights, jnp.triu(jnp.ones((k, k), weights.dtype)), precision=jax.lax.Precision.HIGHEST)
    u = flat_random.uniform(k_z, (*cdf.shape[:-1], 1), cdf.dtype) * cdf[..., -1:]
    z = jnp.minimum(jnp.sum(cdf <= u, axis=-1), k - 1)  # min: u * total rounded up to the total
    loc = jnp.einsum("...ij,...j->...i", params.A[z], x_prev) + params.b[z]
    eps = flat_random.normal(k_x, x_prev.shape, x_prev.dtype)
    return z, loc + jnp.einsum("...ij,...j->...i", jnp.linalg.cholesky(params.Q)[z], eps)


# --- log densities of one sequence at point parameters -------------------------------------------


def _drive(params: SLDSParams, u: jax.Array | None) -> jax.Array | None:
    """[..., K] the input logits W u for inputs u [..., M]; None without inputs. Inputs given to a
    model without input weights, or input weights without inputs, are refused: either is a caller's
    mistake that would otherwise be silently ignored."""
    if (u is None) != (params.W is None):
        raise ValueError(
            "input-driven transitions: inputs were given but the parameters have no input weights W"
            if params.W is None
            else "input-driven transitions need inputs [..., T, M] (the parameters carry input weights W)"
        )
    return None if u is None else jnp.einsum("km,...m->...k", params.W, u)


def _step_drive(params: SLDSParams, inputs: jax.Array | None) -> jax.Array | None:
    """[..., T-1, K] W u_t for the transitions into steps t = 1..T-1, from inputs [..., T, M]."""
    return _drive(params, None if inputs is None else inputs[..., 1:, :])


def _recurrence(params: SLDSParams, x_prev: jax.Array, drive: jax.Array | None = None) -> jax.Array:
    """[..., K] the x-dependent logits R x_{t-1} + r (+ W u_t, ``drive``) for x_prev [..., D]."""
    rec = jnp.einsum("kd,...d->...k", params.R, x_prev) + params.r
    return rec if drive is None else rec + drive


def _mix(e_logits: jax.Array, e: jax.Array, axis: int) -> jax.Array:
    """sum_j e_logits[i, j] e[..., j, ...] along the states axis (0 or -1) of ``e``."""
    return jnp.tensordot(e_logits, e, axes=(1, 0)) if axis == 0 else e @ e_logits.T


def _shifted_exponentials(trans_logits: jax.Array, rec: jax.Array, axis: int = -1) -> tuple[jax.Array, ...]:
    """The recurrent transitions' exponentials, each shifted by its maximum: ``e_rec`` [..., K] =
    exp(rec - m), ``e_logits`` [K, K] = exp(trans_logits - c), their row sums ``s`` [..., K] =
    e_rec @ e_logits^T, and the shifts m [..., 1], c [K] (``axis`` = 0: the states on the leading
    axis of ``rec`` [K, ...] instead, and c [K, 1, ...]). Then p(j | i) = e_logits[i, j] e_rec[j] / s[i]
    and the row normaliser is log s + m + c: K exponentials per step instead of K^2. Exact up to
    rounding unless, for some row i, every j is at least ~700 nats (float64; ~87 in float32) below
    the row's best logit or the step's best recurrence term: no fitted model comes near that."""
    m = jax.lax.stop_gradient(jnp.max(rec, axis=axis, keepdims=True))
    c = jax.lax.stop_gradient(jnp.max(trans_logits, axis=-1))
    e_rec, e_logits = jnp.exp(rec - m), jnp.exp(trans_logits - c[:, None])
    if axis == 0:
        c = c.reshape(-1, *([1] * (rec.ndim - 1)))
    return e_rec, e_logits, _mix(e_logits, e_rec, axis), m, c


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _row_normaliser(trans_logits: jax.Array, rec: jax.Array, axis: int = -1) -> jax.Array:
    """[..., K] log sum_j exp(trans_logits[i, j] + rec[..., j]) for every row i (trans_logits
    [K, K]; :func:`_shifted_exponentials`; ``axis`` = 0 for ``rec`` [K, ...] with the states leading,
    the layout of the L-BFGS M-step: with the long axis last, its exponentials and matmuls ran ~2x
    faster on CPU). Its gradient is written out (below): with g the cotangent and
    p_ij = e_logits[i, j] e_rec[j] / s_i, d rec_j = sum_i g_i p_ij = e_rec_j ((g / s) @ e_logits)_j and
    d trans_logits_ij = sum over steps of g_i p_ij, two matmuls, where JAX's own reverse pass through
    the shifted exponentials and the matmul measured ~4x the value."""
    _, _, s, m, c = _shifted_exponentials(trans_logits, rec, axis)
    return jnp.log(s) + m + c


def _row_normaliser_fwd(trans_logits: jax.Array, rec: jax.Array, axis: int = -1):
    e_rec, e_logits, s, m, c = _shifted_exponentials(trans_logits, rec, axis)
    return jnp.log(s) + m + c, (e_rec, e_logits, s)


def _row_normaliser_bwd(axis: int, residuals, g: jax.Array):
    e_rec, e_logits, s = residuals
    g_s = g / s  # [..., K]
    d_rec = e_rec * _mix(e_logits.T, g_s, axis)
    if axis == 0:
        rest = tuple(range(1, g_s.ndim))
        d_logits = e_logits * jnp.tensordot(g_s, e_rec, axes=(rest, rest))
    else:
        d_logits = e_logits * jnp.einsum("...i,...j->ij", g_s, e_rec)
    return d_logits, d_rec


_row_normaliser.defvjp(_row_normaliser_fwd, _row_normaliser_bwd)


def transition_log_probs(
    params: SLDSParams, kind: TransitionKind, x: jax.Array, inputs: jax.Array | None = None
) -> jax.Array:
    """[..., T-1, K, K] log p(z_t = j | z_{t-1} = i, x_{t-1}, u_t) for x [..., T, D] and, for
    input-driven transitions, inputs [..., T, M] (rows normalised; batch dimensions broadcast)."""
    k = params.log_init.shape[-1]
    x_prev = x[..., :-1, :]
    drive = _step_drive(params, inputs)
    if kind == "stationary":
        lp = jax.nn.log_softmax(params.trans_logits, axis=-1)
        return jnp.broadcast_to(lp, (*x_prev.shape[:-1], k, k))
    rec = _recurrence(params, x_prev, drive)  # [..., T-1, K]
    if kind == "recurrent_only":
        return jnp.broadcast_to(jax.nn.log_softmax(rec, axis=-1)[..., None, :], (*rec.shape[:-1], k, k))
    return params.trans_logits + rec[..., None, :] - _row_normaliser(params.trans_logits, rec)[..., :, None]


def mean_transition_factors(
    params: SLDSParams, kind: TransitionKind, xs: jax.Array, inputs: jax.Array | None = None
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The average over draws ``xs`` [..., S, T, D] of :func:`transition_log_probs` (inputs
    [..., T, M] shared by the draws) in factored form, (shared [K, K], col [..., T-1, K], row
    [..., T-1, K]) with average[t, i, j] = shared[i, j] + col[t, j] + row[t, i]: the log probability
    is linear in the draw's recurrence logits (col) and row normaliser (row), so their averages give
    the average exactly, without an [S, T-1, K, K] array."""
    k = params.log_init.shape[-1]
    if kind == "stationary":
        _step_drive(params, inputs)  # refuses inputs, as the other kinds' terms do
        zeros = jnp.zeros((*xs.shape[:-3], xs.shape[-2] - 1, k), xs.dtype)
        return jax.nn.log_softmax(params.trans_logits, axis=-1), zeros, zeros
    u = None if inputs is None else inputs[..., None, :, :]
    col = jnp.mean(_recurrence(params, xs[..., :-1, :], _step_drive(params, u)), axis=-3)  # [..., T-1, K]
    row = -jnp.mean(transition_normaliser(params, kind, xs, u), axis=-3)  # [..., T-1, K]
    shared = jnp.zeros((k, k), col.dtype) if kind == "recurrent_only" else params.trans_logits
    return shared, col, row


def transition_normaliser(
    params: SLDSParams, kind: TransitionKind, x: jax.Array, inputs: jax.Array | None = None
) -> jax.Array:
    """[..., T-1, K] log sum_j exp(logits[i, j]) of the transition logits of every row i at every step
    t >= 1, for x [..., T, D] (and inputs [..., T, M]): log p(z_t = j | z_{t-1} = i, x_{t-1}, u_t) =
    logits[i, j] - normaliser[i]."""
    k = params.log_init.shape[-1]
    x_prev = x[..., :-1, :]
    drive = _step_drive(params, inputs)
    if kind == "stationary":
        return jnp.broadcast_to(logsumexp(params.trans_logits, axis=-1), (*x_prev.shape[:-1], k))
    rec = _recurrence(params, x_prev, drive)
    if kind == "recurrent_only":
        return jnp.broadcast_to(logsumexp(rec, axis=-1, keepdims=True), rec.shape)
    return _row_normaliser(params.trans_logits, rec)


def leading_row_normaliser(params: SLDSParams, kind: TransitionKind, rec: jax.Array) -> jax.Array:
    """[K, ...] the normaliser of every row i of the recurrent kinds' transitions, given the
    recurrence logits ``rec`` [K, ...] (R x_{t-1} + r + W u_t) with the states on the *leading* axis
    and any trailing shape: :func:`transition_normaliser` in the layout of the L-BFGS M-step, which
    flattens every draw and step into one long trailing axis."""
    if kind == "recurrent_only":
        return jnp.broadcast_to(logsumexp(rec, axis=0, keepdims=True), rec.shape)
    if kind != "recurrent":
        raise ValueError(f"leading_row_normaliser: recurrent kinds only, got {kind!r}")
    return _row_normaliser(params.trans_logits, rec, 0)


def transition_log_lik(
    params: SLDSParams, kind: TransitionKind, x: jax.Array, weights: jax.Array, inputs: jax.Array | None = None
) -> jax.Array:
    """[...] sum over t, i, j of ``weights[..., t, i, j]`` log p(z_t = j | z_{t-1} = i, x_{t-1}, u_t) for
    x [..., T, D], weights [..., T-1, K, K] (batch dimensions broadcast; e.g. q(z_{t-1}, z_t)) and, for
    input-driven transitions, inputs [..., T, M].

    Equal to ``sum(weights * transition_log_probs(...))`` but never forms the [T-1, K, K] log
    probabilities: the linear part needs only the row and column sums of the weights, and the
    normaliser is one value per row (:func:`transition_normaliser`). This is the cost of the recurrence in
    the Laplace step and the L-BFGS M-step."""
    drive = _step_drive(params, inputs)
    if kind == "stationary":
        return jnp.sum(weights * jax.nn.log_softmax(params.trans_logits, axis=-1), axis=(-3, -2, -1))
    linear = jnp.sum(jnp.sum(weights, axis=-2) * _recurrence(params, x[..., :-1, :], drive), axis=(-2, -1))
    if kind == "recurrent":
        linear = linear + jnp.sum(weights * params.trans_logits, axis=(-3, -2, -1))
    normaliser = transition_normaliser(params, kind, x, inputs)
    return linear - jnp.sum(jnp.sum(weights, axis=-1) * normaliser, axis=(-2, -1))


def transition_curvature(
    params: SLDSParams, kind: TransitionKind, x: jax.Array, weights: jax.Array, inputs: jax.Array | None = None
) -> jax.Array:
    """[..., T-1, D, D] the negative Hessian of :func:`transition_log_lik` in x_{t-1}, per step (the
    term is a sum of functions of single steps, so its Hessian is block diagonal; zero for
    stationary transitions). With q_i = sum_j weights[t, i, j] and p_i the softmax row i at step t:
    sum_i q_i R^T (diag(p_i) - p_i p_i^T) R, formed as sum_j (sum_i q_i p_ij) R_j R_j^T minus
    sum_i q_i (R^T p_i)(R^T p_i)^T without a [T-1, K, K] array (O(K^2 D) work per step)."""
    d = x.shape[-1]
    k = params.log_init.shape[-1]
    shape = (*jnp.broadcast_shapes(x.shape[:-2], weights.shape[:-3]), x.shape[-2] - 1, d, d)
    drive = _step_drive(params, inputs)
    if kind == "stationary":
        return jnp.zeros(shape, x.dtype)
    rec = _recurrence(params, x[..., :-1, :], drive)  # [..., T-1, K]
    row = jnp.sum(weights, axis=-1)  # [..., T-1, K]
    r_outer = jnp.einsum("jd,je->jde", params.R, params.R).reshape(k, d * d)
    if kind == "recurrent_only":
        p = jax.nn.softmax(rec, axis=-1)
        a = p @ params.R  # [..., T-1, D]
        curv = (p @ r_outer).reshape(*p.shape[:-1], d, d) - a[..., :, None] * a[..., None, :]
        return jnp.broadcast_to(jnp.sum(row, -1)[..., None, None] * curv, shape)
    # the states on the leading axis, so that every sum over states is one matmul over the long
    # trailing axis of steps (with the states last, the [K, K] mixing was a batch of tiny matrix
    # products per step: 3x slower on the K = 10 benchmark)
    e_rec, e_logits, s, _, _ = _shifted_exponentials(params.trans_logits, jnp.moveaxis(rec, -1, 0), axis=0)
    q_l = jnp.moveaxis(row, -1, 0)  # [K, ..., T-1]
    mass = e_rec * _mix(e_logits.T, q_l / s, axis=0)  # sum_i q_i p_ij
    # R^T p_i = sum_j e_logits[i, j] e_rec[j] R_j / s_i: [K, D, ..., T-1]
    lift = lambda a: a.reshape(*a.shape, *([1] * (rec.ndim - 1)))  # noqa: E731  [K, D] -> [K, D, 1...]
    a = _mix(e_logits, lift(params.R) * e_rec[:, None], axis=0) / s[:, None]
    spread = jnp.sum((q_l[:, None] * a)[:, :, None] * a[:, None, :], axis=0)  # [D, D, ..., T-1]
    first = _mix(r_outer.T, mass, axis=0).reshape(d, d, *mass.shape[1:])
    return jnp.broadcast_to(jnp.moveaxis(first - spread, (0, 1), (-2, -1)), shape)


def spd_inverse(a: jax.Array) -> jax.Array:
    """[..., D, D] inverse of symmetric positive-definite ``a`` from its Cholesky factor: a fraction
    of the compiled kernels of ``jnp.linalg.inv``'s pivoted LU (the log prior, which inverted five
    times, compiled in 0.45 s instead of 1.3 s), exactly symmetric
    (:func:`~navsds.numerics.small_linalg.cholesky_inverse`: in float32 an asymmetric one had put a
    fitted precision outside its site's support, and the log prior at -inf)."""
    return small_linalg.cholesky_inverse(jnp.linalg.cholesky(a))


def _whitening(cov: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(W [K, D, D], log det [K]) of covariances [K, D, D]: W = L^-1 for cov = L L^T, so that
    ||W e||^2 = e^T cov^-1 e. One Cholesky per state, shared by every step."""
    chol = jnp.linalg.cholesky(cov)
    eye = jnp.broadcast_to(jnp.eye(cov.shape[-1], dtype=cov.dtype), cov.shape)
    inv = solve_triangular(chol, eye, lower=True)
    return inv, 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)


def dynamics_log_lik(params: SLDSParams, x: jax.Array) -> jax.Array:
    """[T, K] log N(x_t | A_k x_{t-1} + b_k, Q_k) (and the initial N(mu0_k, Q0_k) at t = 0) for x [T, D].

    In whitened form, W_k x_t - (W_k A_k) x_{t-1} - W_k b_k with W_k = chol(Q_k)^-1: the
    per-step work is two small matmuls, and its gradient in x (the Laplace step's) is as cheap."""
    d = x.shape[-1]
    w0, logdet0 = _whitening(params.init_cov)
    white0 = jnp.einsum("kij,kj->ki", w0, x[0] - params.init_mean)
    first = -0.5 * (d * LOG_2PI + logdet0 + jnp.sum(white0**2, axis=-1))  # [K]
    w, logdet = _whitening(params.Q)
    white = (
        jnp.einsum("kij,tj->tki", w, x[1:])
        - jnp.einsum("kij,tj->tki", w @ params.A, x[:-1])
        - jnp.einsum("kij,kj->ki", w, params.b)
    )  # [T-1, K, D]
    rest = -0.5 * (d * LOG_2PI + logdet + jnp.sum(white**2, axis=-1))
    return jnp.concatenate([first[None], rest], axis=0)


def emission_log_lik(params: SLDSParams, x: jax.Array, y: jax.Array) -> jax.Array:
    """[T] log N(y_t | C x_t + d, diag(obs_var)) for x [T, D], y [T, N]."""
    resid = y - x @ params.C.T - params.d
    return -0.5 * jnp.sum(LOG_2PI + jnp.log(params.obs_var) + resid**2 / params.obs_var, axis=-1)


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
        raise ValueError(f"{name}: inputs were given but the transitions take none (Transitions(input_dim=0))")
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
