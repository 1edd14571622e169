"""The discrete transitions of an SLDS as parts: stationary, recurrent and recurrent-only, the
recurrent ones optionally input-driven. Each part owns its sample sites and priors (pi0 included),
its log-density terms, the statistics its M-step reads from q(z) and q(x), and that M-step.

The maths (the factored normaliser, the curvature, the M-steps) is in :doc:`/models/slds`.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from jax.scipy.special import logsumexp

from navsds.models.slds_params import SLDSParams
from navsds.numerics.lbfgs import minimize_lbfgs


class RecurrenceStats(NamedTuple):
    """What the recurrent transitions' M-step reads from q(z) and the draws of q(x) (B sequences,
    S draws, T steps, K states, D dims, M inputs; F = B S (T-1) transitions of all draws).

    Attributes:
        total: the number of transitions (at least 1), the loss's scale.
        num_draws: S.
        col_x: [K, D] sum over t of q(z_t = k) x_{t-1}, averaged over the draws.
        col_n: [K] sum over t of q(z_t = k).
        counts: [K, K] sum over t of q(z_{t-1} = i, z_t = j).
        col_u: [K, M] sum over t of q(z_t = k) u_t, or None without inputs.
        x_lead: [D, F] every draw's x_{t-1}, the states' axis leading.
        row_lead: [K, F] q(z_{t-1} = i) at every draw's step.
        u_lead: [M, F] u_t at every draw's step, or None.
    """

    total: jax.Array
    num_draws: int
    col_x: jax.Array
    col_n: jax.Array
    counts: jax.Array
    col_u: jax.Array | None
    x_lead: jax.Array
    row_lead: jax.Array
    u_lead: jax.Array | None


def stationary_distribution(trans: jax.Array) -> jax.Array:
    """[..., K] the stationary distribution ``rho`` of row-stochastic ``trans`` [..., K, K]
    (``rho trans = rho``, ``sum rho = 1``), by one linear solve ``rho (I - trans + 1 1^T) = 1^T``
    (nonsingular iff the distribution is unique, e.g. whenever every entry is positive)."""
    k = trans.shape[-1]
    system = jnp.swapaxes(jnp.eye(k, dtype=trans.dtype) - trans + 1.0, -1, -2)
    rho = jnp.linalg.solve(system, jnp.ones((*trans.shape[:-1], 1), trans.dtype))[..., 0]
    rho = jnp.maximum(rho, 0.0)  # rounding can leave -1e-17 on a mode of probability ~0
    return rho / jnp.sum(rho, axis=-1, keepdims=True)


class SLDSTransitions(ABC):
    """The transitions part of an :class:`~navsds.models.slds.SLDS`: p(z_0) = Cat(pi0) and
    p(z_t | z_{t-1}, x_{t-1}, u_t) = Cat(softmax(logits)).

    Every method takes point parameters :class:`~navsds.models.slds_params.SLDSParams` (the
    ``log_init``, ``trans_logits``, ``R``, ``r``, ``W`` fields). Shapes: x [..., T, D], inputs
    [..., T, M] (the input of step t drives the switch into z_t), weights [..., T-1, K, K] (e.g.
    q(z_{t-1}, z_t)); batch dimensions broadcast. Subclasses are frozen dataclasses with a
    ``concentration`` field (the Dirichlet concentration of pi0).
    """

    #: Whether the logits depend on x_{t-1}: when not, the E-step's Monte Carlo over q(x) is exact
    #: with one draw (the mean), and the transitions add no curvature to the Laplace step.
    depends_on_state: ClassVar[bool] = True

    @property
    def input_dim(self) -> int:
        """M >= 0, the exogenous inputs per step."""
        return 0

    # --- sites ------------------------------------------------------------------------------------

    def _sample_initial(self, num_states: int) -> jax.Array:
        """Site ``pi0`` ~ Dirichlet(concentration); returns log pi0 [K]."""
        return jnp.log(numpyro.sample("pi0", dist.Dirichlet(jnp.full(num_states, self.concentration))))

    @abstractmethod
    def sample(self, num_states: int, latent_dim: int) -> tuple[jax.Array, ...]:
        """Sample sites ``pi0`` and the transition parameters; returns (log_init, trans_logits, R, r,
        W), W None without inputs."""

    @abstractmethod
    def site_values(self, params: SLDSParams) -> dict[str, jax.Array]:
        """The part's sites (short names) at point parameters."""

    def posterior_mean_sites(self, initial_counts: jax.Array, pair_counts: jax.Array) -> dict[str, jax.Array]:
        """The simplex sites at their Dirichlet posterior means given expected counts of z_0
        ``initial_counts`` [K] and of transitions ``pair_counts`` [K, K]: a start inside the simplex
        (the posterior mode of a state never visited is 0, a point of zero density in numpyro's
        unconstrained space)."""
        n0 = initial_counts + self.concentration
        return {"pi0": n0 / jnp.sum(n0)}

    def with_recurrence_prior(self, scale: float) -> SLDSTransitions:
        """This part with prior standard deviation ``scale`` on its recurrence weights and logits
        (itself when it has none)."""
        return self

    # --- log densities ----------------------------------------------------------------------------

    @abstractmethod
    def logits(
        self, params: SLDSParams, z_prev: jax.Array, x_prev: jax.Array, u_now: jax.Array | None = None
    ) -> jax.Array:
        """[..., K] the logits of z_t given z_{t-1} (any batch shape), x_{t-1} [..., D] and, for
        input-driven transitions, the input u_t [..., M]."""

    @abstractmethod
    def log_probs(self, params: SLDSParams, x: jax.Array, inputs: jax.Array | None = None) -> jax.Array:
        """[..., T-1, K, K] log p(z_t = j | z_{t-1} = i, x_{t-1}, u_t) (rows normalised)."""

    @abstractmethod
    def normaliser(self, params: SLDSParams, x: jax.Array, inputs: jax.Array | None = None) -> jax.Array:
        """[..., T-1, K] log sum_j exp(logits[i, j]) of every row i at every step t >= 1:
        log p(z_t = j | z_{t-1} = i, ...) = logits[i, j] - normaliser[i]."""

    @abstractmethod
    def mean_factors(
        self, params: SLDSParams, xs: jax.Array, inputs: jax.Array | None = None
    ) -> tuple[jax.Array, jax.Array, jax.Array]:
        """The average over draws ``xs`` [..., S, T, D] of :meth:`log_probs` (inputs [..., T, M]
        shared by the draws) in factored form (shared [K, K], col [..., T-1, K], row [..., T-1, K]),
        average[t, i, j] = shared[i, j] + col[t, j] + row[t, i], without an [S, T-1, K, K] array."""

    @abstractmethod
    def log_lik(
        self, params: SLDSParams, x: jax.Array, weights: jax.Array, inputs: jax.Array | None = None
    ) -> jax.Array:
        """[...] sum over t, i, j of weights[..., t, i, j] log p(z_t = j | z_{t-1} = i, x_{t-1}, u_t),
        without forming the [T-1, K, K] log probabilities."""

    @abstractmethod
    def curvature(
        self, params: SLDSParams, x: jax.Array, weights: jax.Array, inputs: jax.Array | None = None
    ) -> jax.Array:
        """[..., T-1, D, D] the negative Hessian of :meth:`log_lik` in x_{t-1}, per step (block
        diagonal: the term is a sum of functions of single steps)."""

    @abstractmethod
    def mode_probabilities(self, params: SLDSParams, u: jax.Array) -> jax.Array:
        """[..., K] the next mode's probabilities at state ``u`` [..., D] with the previous mode drawn
        from the stationary distribution of the chain frozen at ``u`` (the slot dynamics' rule,
        :mod:`navsds.models.slds_slot_dynamics`)."""

    def check_mode_logits(self, trans_logits: np.ndarray, where: str) -> None:
        """Host-side: ``trans_logits`` [K, K] are usable by :meth:`mode_probabilities` (finite),
        else a ValueError naming ``where``."""
        if not np.all(np.isfinite(trans_logits)):
            raise ValueError(f"{where} has a non-finite value")

    # --- the M-step -------------------------------------------------------------------------------

    def initial_m_step(self, initial_counts: jax.Array, params: SLDSParams) -> SLDSParams:
        """``params`` with log pi0 at its MAP (Dirichlet) given the expected counts of z_0
        ``initial_counts`` [K]."""
        # a state no sequence starts in keeps a weight whose exponential is still a normal number
        # after normalising (~1e-292 in float64, ~1e-31 in float32): at exactly 0 the Dirichlet
        # prior's (concentration - 1) log pi0 is 0 * -inf = NaN
        counts0 = jnp.maximum(initial_counts + self.concentration - 1.0, 0.0)
        floor = jnp.sum(counts0) * jnp.finfo(initial_counts.dtype).tiny / jnp.finfo(initial_counts.dtype).eps
        log_init = jnp.log(counts0 + floor) - jnp.log(jnp.sum(counts0 + floor))
        return params._replace(log_init=log_init)

    @abstractmethod
    def statistics(self, pairwise: jax.Array, draws: jax.Array, inputs: jax.Array | None = None):
        """What :meth:`m_step` reads, from q(z_{t-1}, z_t) ``pairwise`` [B, T-1, K, K], draws of
        q(x) ``draws`` [B, S, T, D] and the inputs [B, T, M] (zero at padded steps)."""

    @abstractmethod
    def m_step(self, stats, params: SLDSParams, lbfgs_steps: int) -> SLDSParams:
        """``params`` with the transition parameters raised towards the maximum of the expected
        log joint plus their log prior, given :meth:`statistics` (``lbfgs_steps`` iterations where it
        is not closed form)."""


@dataclass(frozen=True)
class StationaryTransitions(SLDSTransitions):
    """``z_t | z_{t-1} ~ Cat(P[z_{t-1}])``, rows ``P_i ~ Dirichlet(concentration + stickiness e_i)``;
    ``pi0 ~ Dirichlet(concentration)``. The M-step is closed form; takes no inputs.

    Attributes:
        concentration: Dirichlet concentration of pi0 and of the rows (>= 1 keeps the MAP interior).
        stickiness: extra Dirichlet mass on the diagonal of the rows.
    """

    concentration: float = 1.0
    stickiness: float = 0.0

    depends_on_state = False

    def __post_init__(self) -> None:
        if not self.concentration > 0:
            raise ValueError(f"StationaryTransitions.concentration must be positive, got {self.concentration}")
        if not self.stickiness >= 0:
            raise ValueError(f"StationaryTransitions.stickiness must be >= 0, got {self.stickiness}")

    def _row_prior(self, num_states: int) -> jax.Array:
        return jnp.full((num_states, num_states), self.concentration) + self.stickiness * jnp.eye(num_states)

    def sample(self, num_states: int, latent_dim: int) -> tuple[jax.Array, ...]:
        k, d = num_states, latent_dim
        log_init = self._sample_initial(k)
        P = numpyro.sample("P", dist.Dirichlet(self._row_prior(k)).to_event(1))
        return log_init, jnp.log(P), jnp.zeros((k, d)), jnp.zeros(k), None

    def site_values(self, params: SLDSParams) -> dict[str, jax.Array]:
        return {"pi0": jnp.exp(params.log_init), "P": jnp.exp(params.trans_logits)}

    def posterior_mean_sites(self, initial_counts: jax.Array, pair_counts: jax.Array) -> dict[str, jax.Array]:
        sites = super().posterior_mean_sites(initial_counts, pair_counts)
        counts = pair_counts + self._row_prior(pair_counts.shape[-1])
        sites["P"] = counts / jnp.sum(counts, -1, keepdims=True)
        return sites

    def logits(self, params, z_prev, x_prev, u_now=None):
        return params.trans_logits[z_prev]

    def log_probs(self, params, x, inputs=None):
        k = params.log_init.shape[-1]
        _step_drive(params, inputs)  # refuses inputs, as the recurrent parts' terms do
        lp = jax.nn.log_softmax(params.trans_logits, axis=-1)
        return jnp.broadcast_to(lp, (*x[..., :-1, :].shape[:-1], k, k))

    def normaliser(self, params, x, inputs=None):
        k = params.log_init.shape[-1]
        _step_drive(params, inputs)
        return jnp.broadcast_to(logsumexp(params.trans_logits, axis=-1), (*x[..., :-1, :].shape[:-1], k))

    def mean_factors(self, params, xs, inputs=None):
        k = params.log_init.shape[-1]
        _step_drive(params, inputs)
        zeros = jnp.zeros((*xs.shape[:-3], xs.shape[-2] - 1, k), xs.dtype)
        return jax.nn.log_softmax(params.trans_logits, axis=-1), zeros, zeros

    def log_lik(self, params, x, weights, inputs=None):
        _step_drive(params, inputs)
        return jnp.sum(weights * jax.nn.log_softmax(params.trans_logits, axis=-1), axis=(-3, -2, -1))

    def curvature(self, params, x, weights, inputs=None):
        d = x.shape[-1]
        shape = (*jnp.broadcast_shapes(x.shape[:-2], weights.shape[:-3]), x.shape[-2] - 1, d, d)
        _step_drive(params, inputs)
        return jnp.zeros(shape, x.dtype)

    def mode_probabilities(self, params, u):
        rho = stationary_distribution(jax.nn.softmax(params.trans_logits, axis=-1))
        return jnp.broadcast_to(rho, (*u.shape[:-1], rho.shape[-1]))

    def check_mode_logits(self, trans_logits: np.ndarray, where: str) -> None:
        """Finite or -inf (a transition of probability 0), and a chain with a unique stationary
        distribution (else :func:`stationary_distribution`'s system is singular)."""
        if not np.all(np.isfinite(trans_logits) | (trans_logits == -np.inf)):
            raise ValueError(f"{where} has a non-finite value")
        k = trans_logits.shape[0]
        trans = np.exp(trans_logits - np.max(trans_logits, axis=1, keepdims=True))
        trans /= trans.sum(axis=1, keepdims=True)
        if not np.linalg.cond((np.eye(k) - trans + 1.0).T) < 1e12:
            raise ValueError(f"{where}: the mode chain has no unique stationary distribution")

    def statistics(self, pairwise, draws, inputs=None) -> jax.Array:
        """[K, K] the expected transition counts."""
        return jnp.sum(pairwise, axis=(0, 1))

    def m_step(self, stats, params, lbfgs_steps=0):
        """The Dirichlet MAP of the rows (closed form; ``lbfgs_steps`` unused)."""
        counts = stats + self.concentration - 1.0 + self.stickiness * jnp.eye(stats.shape[-1])
        counts = jnp.maximum(counts, jnp.finfo(counts.dtype).tiny)
        return params._replace(trans_logits=jnp.log(counts / jnp.sum(counts, -1, keepdims=True)))


@dataclass(frozen=True)
class _Recurrence(SLDSTransitions):
    """What the recurrent parts share: the recurrence logits ``R x_{t-1} + r (+ W u_t)`` with
    Normal priors, their statistics and their L-BFGS M-step.

    Attributes:
        concentration: Dirichlet concentration of pi0.
        logit_scale: prior standard deviation of r (and of log_P, where there is one).
        weight_scale: prior standard deviation of R (logits per unit of x) and of W (logits per unit
            of input).
        input_dim: M >= 0 exogenous inputs per step driving the switches (W u_t in the logits of
            z_t); 0, the default, for none.
    """

    concentration: float = 1.0
    logit_scale: float = 10.0
    weight_scale: float = 10.0
    input_dim: int = 0

    def __post_init__(self) -> None:
        name = type(self).__name__
        for field_name in ("concentration", "logit_scale", "weight_scale"):
            if not getattr(self, field_name) > 0:
                raise ValueError(f"{name}.{field_name} must be positive, got {getattr(self, field_name)}")
        if int(self.input_dim) != self.input_dim or self.input_dim < 0:
            raise ValueError(f"{name}.input_dim must be a whole number >= 0, got {self.input_dim}")

    def with_recurrence_prior(self, scale: float) -> SLDSTransitions:
        return dataclasses.replace(self, logit_scale=scale, weight_scale=scale)

    # the parts differ in the logits of z_{t-1}: log_P (recurrent) or none (recurrent-only)

    def _shared(self, params: SLDSParams) -> jax.Array | None:
        """The free logits of z_{t-1} the M-step fits, or None."""
        return None

    def _with_shared(self, params: SLDSParams, shared: jax.Array | None) -> SLDSParams:
        return params

    def _shared_fit(self, shared: jax.Array | None, counts: jax.Array) -> jax.Array | None:
        """The expected log joint's term linear in the shared logits, or None."""
        return None

    def _shared_penalty(self, shared: jax.Array | None) -> jax.Array | None:
        """Minus the shared logits' log prior (up to a constant), or None."""
        return None

    @abstractmethod
    def leading_normaliser(self, params: SLDSParams, rec: jax.Array) -> jax.Array:
        """[K, ...] the normaliser of every row i given the recurrence logits ``rec`` [K, ...]
        (R x_{t-1} + r + W u_t) with the states on the *leading* axis: :meth:`normaliser` in the
        layout of the L-BFGS M-step, which puts every draw and step on one long trailing axis."""

    def _sample_recurrence(self, num_states: int, latent_dim: int) -> tuple[jax.Array, jax.Array, jax.Array | None]:
        k, d = num_states, latent_dim
        R = numpyro.sample("R", dist.Normal(0.0, self.weight_scale).expand([k, d]).to_event(2))
        r = numpyro.sample("r", dist.Normal(0.0, self.logit_scale).expand([k]).to_event(1))
        W = None
        if self.input_dim:
            W = numpyro.sample("W", dist.Normal(0.0, self.weight_scale).expand([k, self.input_dim]).to_event(2))
        return R, r, W

    def site_values(self, params: SLDSParams) -> dict[str, jax.Array]:
        sites = {"pi0": jnp.exp(params.log_init), "R": params.R, "r": params.r}
        if self.input_dim:
            sites["W"] = params.W
        return sites

    def mean_factors(self, params, xs, inputs=None):
        k = params.log_init.shape[-1]
        u = None if inputs is None else inputs[..., None, :, :]
        col = jnp.mean(_recurrence(params, xs[..., :-1, :], _step_drive(params, u)), axis=-3)  # [..., T-1, K]
        row = -jnp.mean(self.normaliser(params, xs, u), axis=-3)  # [..., T-1, K]
        shared = self._shared(params)
        return (jnp.zeros((k, k), col.dtype) if shared is None else shared), col, row

    def log_lik(self, params, x, weights, inputs=None):
        drive = _step_drive(params, inputs)
        linear = jnp.sum(jnp.sum(weights, axis=-2) * _recurrence(params, x[..., :-1, :], drive), axis=(-2, -1))
        shared = self._shared(params)
        if shared is not None:
            linear = linear + jnp.sum(weights * shared, axis=(-3, -2, -1))
        normaliser = self.normaliser(params, x, inputs)
        return linear - jnp.sum(jnp.sum(weights, axis=-1) * normaliser, axis=(-2, -1))

    def statistics(self, pairwise, draws, inputs=None) -> RecurrenceStats:
        """The linear part's sums, taken out of the L-BFGS loop, and every draw and step of the
        normaliser on one trailing axis with the states leading (:meth:`leading_normaliser`)."""
        pair, xs, u = pairwise, draws, inputs
        total = jnp.maximum(jnp.sum(pair), 1.0)
        num_draws = xs.shape[1]
        col = jnp.sum(pair, axis=-2)  # [B, T-1, K]
        col_x = jnp.einsum("btk,bstd->kd", col, xs[:, :, :-1]) / num_draws
        col_n = jnp.sum(col, axis=(0, 1))
        counts = jnp.sum(pair, axis=(0, 1))
        col_u = None if u is None else jnp.einsum("btk,btm->km", col, u[:, 1:])
        rows_shape = (*xs.shape[:2], xs.shape[2] - 1)

        def lead(a):
            """[B or 1, S or 1, T-1, F] -> [F, B S (T-1)]."""
            return jnp.moveaxis(jnp.broadcast_to(a, (*rows_shape, a.shape[-1])), -1, 0).reshape(a.shape[-1], -1)

        x_lead = lead(xs[:, :, :-1])
        row_lead = lead(jnp.sum(pair, axis=-1)[:, None])
        u_lead = None if u is None else lead(u[:, None, 1:])
        return RecurrenceStats(total, num_draws, col_x, col_n, counts, col_u, x_lead, row_lead, u_lead)

    def m_step(self, stats: RecurrenceStats, params: SLDSParams, lbfgs_steps: int) -> SLDSParams:
        """``lbfgs_steps`` L-BFGS steps from the current weights on the expected log joint plus the
        Normal priors (concave: a log-sum-exp of linear functions and a quadratic)."""
        s = stats

        def loss(theta):
            shared, R, r, W = theta
            pp = self._with_shared(params._replace(R=R, r=r, W=W), shared)
            fit = jnp.sum(R * s.col_x) + jnp.sum(r * s.col_n)
            shared_fit = self._shared_fit(shared, s.counts)
            if shared_fit is not None:
                fit += shared_fit
            rec = R @ s.x_lead + r[:, None] + (0.0 if W is None else W @ s.u_lead)
            fit -= jnp.sum(s.row_lead * self.leading_normaliser(pp, rec)) / s.num_draws
            prior = -0.5 * (jnp.sum(R**2) / self.weight_scale**2 + jnp.sum(r**2) / self.logit_scale**2)
            if W is not None:
                fit += jnp.sum(W * s.col_u)
                prior -= 0.5 * jnp.sum(W**2) / self.weight_scale**2
            penalty = self._shared_penalty(shared)
            if penalty is not None:
                prior -= penalty
            # scaled per transition so that L-BFGS's first step has a sensible length
            return -(fit + prior) / s.total

        theta = (self._shared(params), params.R, params.r, params.W)
        shared, R, r, W = minimize_lbfgs(loss, theta, lbfgs_steps).params
        return self._with_shared(params._replace(R=R, r=r, W=W), shared)


@dataclass(frozen=True)
class RecurrentTransitions(_Recurrence):
    """``logits = log_P[z_{t-1}] + R x_{t-1} + r (+ W u_t)`` (the paper's rSLDS): ``log_P`` [K, K],
    ``r`` [K] ~ N(0, logit_scale^2), ``R`` [K, D] and ``W`` [K, M] ~ N(0, weight_scale^2);
    ``pi0 ~ Dirichlet(concentration)``. Fields: see the recurrent parts' shared attributes
    (``concentration``, ``logit_scale``, ``weight_scale``, ``input_dim``)."""

    def sample(self, num_states: int, latent_dim: int) -> tuple[jax.Array, ...]:
        k = num_states
        log_init = self._sample_initial(k)
        R, r, W = self._sample_recurrence(k, latent_dim)
        log_P = numpyro.sample("log_P", dist.Normal(0.0, self.logit_scale).expand([k, k]).to_event(2))
        return log_init, log_P, R, r, W

    def site_values(self, params: SLDSParams) -> dict[str, jax.Array]:
        sites = super().site_values(params)
        sites["log_P"] = params.trans_logits
        return sites

    def _shared(self, params):
        return params.trans_logits

    def _with_shared(self, params, shared):
        return params._replace(trans_logits=shared)

    def _shared_fit(self, shared, counts):
        return jnp.sum(counts * shared)

    def _shared_penalty(self, shared):
        return 0.5 * jnp.sum(shared**2) / self.logit_scale**2

    def logits(self, params, z_prev, x_prev, u_now=None):
        return params.trans_logits[z_prev] + _recurrence(params, x_prev, _drive(params, u_now))

    def log_probs(self, params, x, inputs=None):
        rec = _recurrence(params, x[..., :-1, :], _step_drive(params, inputs))  # [..., T-1, K]
        return params.trans_logits + rec[..., None, :] - _row_normaliser(params.trans_logits, rec)[..., :, None]

    def normaliser(self, params, x, inputs=None):
        rec = _recurrence(params, x[..., :-1, :], _step_drive(params, inputs))
        return _row_normaliser(params.trans_logits, rec)

    def leading_normaliser(self, params, rec):
        return _row_normaliser(params.trans_logits, rec, 0)

    def curvature(self, params, x, weights, inputs=None):
        """sum_i q_i R^T (diag(p_i) - p_i p_i^T) R (q_i = sum_j weights[t, i, j], p_i the softmax row i
        at step t), as sum_j (sum_i q_i p_ij) R_j R_j^T minus sum_i q_i (R^T p_i)(R^T p_i)^T without a
        [T-1, K, K] array."""
        d = x.shape[-1]
        k = params.log_init.shape[-1]
        shape = (*jnp.broadcast_shapes(x.shape[:-2], weights.shape[:-3]), x.shape[-2] - 1, d, d)
        rec = _recurrence(params, x[..., :-1, :], _step_drive(params, inputs))  # [..., T-1, K]
        row = jnp.sum(weights, axis=-1)  # [..., T-1, K]
        r_outer = jnp.einsum("jd,je->jde", params.R, params.R).reshape(k, d * d)
        # the states on the leading axis, so that every sum over states is one matmul over the long
        # trailing axis of steps (with the states last, the [K, K] mixing is a batch of tiny matrix
        # products per step, several times slower on CPU)
        e_rec, e_logits, s, _, _ = _shifted_exponentials(params.trans_logits, jnp.moveaxis(rec, -1, 0), axis=0)
        q_l = jnp.moveaxis(row, -1, 0)  # [K, ..., T-1]
        mass = e_rec * _mix(e_logits.T, q_l / s, axis=0)  # sum_i q_i p_ij
        # R^T p_i = sum_j e_logits[i, j] e_rec[j] R_j / s_i: [K, D, ..., T-1]
        lift = lambda a: a.reshape(*a.shape, *([1] * (rec.ndim - 1)))  # noqa: E731  [K, D] -> [K, D, 1...]
        a = _mix(e_logits, lift(params.R) * e_rec[:, None], axis=0) / s[:, None]
        spread = jnp.sum((q_l[:, None] * a)[:, :, None] * a[:, None, :], axis=0)  # [D, D, ..., T-1]
        first = _mix(r_outer.T, mass, axis=0).reshape(d, d, *mass.shape[1:])
        return jnp.broadcast_to(jnp.moveaxis(first - spread, (0, 1), (-2, -1)), shape)

    def mode_probabilities(self, params, u):
        rec = u @ params.R.T + params.r  # [..., K]
        return stationary_distribution(jax.nn.softmax(params.trans_logits + rec[..., None, :], axis=-1))


@dataclass(frozen=True)
class RecurrentOnlyTransitions(_Recurrence):
    """``logits = R x_{t-1} + r (+ W u_t)``: z_t ignores z_{t-1} (the paper's rSLDS-ro). ``r`` [K] ~
    N(0, logit_scale^2), ``R`` [K, D] and ``W`` [K, M] ~ N(0, weight_scale^2); ``pi0 ~
    Dirichlet(concentration)``; ``trans_logits`` are zeros. Fields: see the recurrent parts' shared
    attributes (``concentration``, ``logit_scale``, ``weight_scale``, ``input_dim``)."""

    def sample(self, num_states: int, latent_dim: int) -> tuple[jax.Array, ...]:
        k = num_states
        log_init = self._sample_initial(k)
        R, r, W = self._sample_recurrence(k, latent_dim)
        return log_init, jnp.zeros((k, k)), R, r, W

    def logits(self, params, z_prev, x_prev, u_now=None):
        return _recurrence(params, x_prev, _drive(params, u_now))

    def log_probs(self, params, x, inputs=None):
        k = params.log_init.shape[-1]
        rec = _recurrence(params, x[..., :-1, :], _step_drive(params, inputs))  # [..., T-1, K]
        return jnp.broadcast_to(jax.nn.log_softmax(rec, axis=-1)[..., None, :], (*rec.shape[:-1], k, k))

    def normaliser(self, params, x, inputs=None):
        rec = _recurrence(params, x[..., :-1, :], _step_drive(params, inputs))
        return jnp.broadcast_to(logsumexp(rec, axis=-1, keepdims=True), rec.shape)

    def leading_normaliser(self, params, rec):
        return jnp.broadcast_to(logsumexp(rec, axis=0, keepdims=True), rec.shape)

    def curvature(self, params, x, weights, inputs=None):
        """(sum_i q_i) R^T (diag(p) - p p^T) R: every row has the same softmax p."""
        d = x.shape[-1]
        k = params.log_init.shape[-1]
        shape = (*jnp.broadcast_shapes(x.shape[:-2], weights.shape[:-3]), x.shape[-2] - 1, d, d)
        rec = _recurrence(params, x[..., :-1, :], _step_drive(params, inputs))  # [..., T-1, K]
        row = jnp.sum(weights, axis=-1)  # [..., T-1, K]
        r_outer = jnp.einsum("jd,je->jde", params.R, params.R).reshape(k, d * d)
        p = jax.nn.softmax(rec, axis=-1)
        a = p @ params.R  # [..., T-1, D]
        curv = (p @ r_outer).reshape(*p.shape[:-1], d, d) - a[..., :, None] * a[..., None, :]
        return jnp.broadcast_to(jnp.sum(row, -1)[..., None, None] * curv, shape)

    def mode_probabilities(self, params, u):
        """Exact: the rows of the frozen chain are equal, so pi(u) = softmax(R u + r)."""
        return jax.nn.softmax(u @ params.R.T + params.r, axis=-1)


# --- the deprecated spelling ------------------------------------------------------------------------

_BY_KIND: dict[str, type[SLDSTransitions]] = {
    "stationary": StationaryTransitions,
    "recurrent": RecurrentTransitions,
    "recurrent_only": RecurrentOnlyTransitions,
}


def Transitions(kind: str = "recurrent", **kwargs) -> SLDSTransitions:
    """Deprecated: the transitions part of ``kind`` — ``Transitions("stationary", ...)`` is
    :class:`StationaryTransitions`, ``"recurrent"`` :class:`RecurrentTransitions`, ``"recurrent_only"``
    :class:`RecurrentOnlyTransitions`. Keyword arguments the part does not take (the old class
    accepted every field for every kind and ignored the others) are dropped, as they were ignored.
    Kept for one release; build the parts themselves."""
    warnings.warn(
        "Transitions(kind, ...) is deprecated: use StationaryTransitions, RecurrentTransitions or "
        "RecurrentOnlyTransitions (navsds.models.slds_transitions)",
        DeprecationWarning,
        stacklevel=2,
    )
    if kind not in _BY_KIND:
        raise ValueError(f"transitions kind must be stationary, recurrent or recurrent_only, got {kind!r}")
    cls = _BY_KIND[kind]
    if kind == "stationary" and kwargs.get("input_dim"):
        raise ValueError(
            "Transitions: inputs drive the recurrent transitions only (stationary transitions have a closed-form "
            "Dirichlet M-step that inputs would break); use RecurrentTransitions(input_dim=M)"
        )
    fields = {f.name for f in dataclasses.fields(cls)}
    return cls(**{name: value for name, value in kwargs.items() if name in fields})


# --- the recurrence and its normaliser (pure functions of the point parameters) --------------------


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
    the layout of the L-BFGS M-step, whose exponentials and matmuls run faster with the long axis
    last on CPU). Its gradient is written out (below): with g the cotangent and
    p_ij = e_logits[i, j] e_rec[j] / s_i, d rec_j = sum_i g_i p_ij = e_rec_j ((g / s) @ e_logits)_j and
    d trans_logits_ij = sum over steps of g_i p_ij, two matmuls, where JAX's own reverse pass through
    the shifted exponentials and the matmul costs several times the value."""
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


__all__ = [
    "RecurrenceStats",
    "RecurrentOnlyTransitions",
    "RecurrentTransitions",
    "SLDSTransitions",
    "StationaryTransitions",
    "Transitions",
    "stationary_distribution",
]
