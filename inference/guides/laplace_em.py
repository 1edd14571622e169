"""Laplace-EM for :class:`~navsds.models.slds.SLDS` as a CAVI guide: structured mean field q(z) q(x)
with point parameters. A sweep is the Laplace step for q(x) (Newton on a block-tridiagonal
precision), forward-backward for q(z), then each part's own M-step (``m_step`` of the transitions,
dynamics and emissions, from the statistics the part reads off q). The guide branches on no part's
type; the sweep, its ELBO and the initialisation are derived in :doc:`/models/slds`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist

from navsds.inference.hmm import FactoredTransitions, expected_potential, forward_backward
from navsds.inference.laplace_em_start import emission_belief, segmentation, start_params
from navsds.inference.laplace_step import laplace_step
from navsds.inference.lds import BlockCholesky, GaussianChain, batch_sample
from navsds.models.slds import SLDS, check_inputs, check_sequences
from navsds.models.slds_params import SLDSParams
from navsds.numerics import flat_random
from navsds.numerics.constants import LOG_2PI


class SLDSState(NamedTuple):
    """Laplace-EM state for B sequences of T steps.

    Attributes:
        params: point parameters (:class:`SLDSParams`).
        x_mean: [B, T, D] mode of q(x) (the data for the observed-state variant).
        x_cov: [B, T, D, D] marginal covariances of q(x) (zero when observed).
        x_cross: [B, T-1, D, D] Cov_q(x_{t+1}, x_t).
        x_logdet: [B] log det of the precision of q(x) over the valid steps.
        x_chol: block Cholesky factor of the precision of q(x) (diag [B, T, D, D], lower
            [B, T-1, D, D]); padded steps are independent N(0, I) ghosts.
        marginals: [B, T, K] q(z_t). pairwise: [B, T-1, K, K] q(z_t, z_{t+1}).
        z_entropy: [B] H[q(z)] of each chain.
        rng_key: key of the next Monte Carlo draws.
    """

    params: SLDSParams
    x_mean: jax.Array
    x_cov: jax.Array
    x_cross: jax.Array
    x_logdet: jax.Array
    x_chol: BlockCholesky
    marginals: jax.Array
    pairwise: jax.Array
    z_entropy: jax.Array
    rng_key: jax.Array


def _mask(obs: jax.Array, mask: jax.Array | None) -> jax.Array:
    return jnp.ones(obs.shape[:2], bool) if mask is None else jnp.asarray(mask, bool)


def _clean_inputs(inputs: jax.Array | None, valid: jax.Array) -> jax.Array | None:
    """Inputs [B, T, M] with zeros at padded steps (whatever is there must not reach a normaliser)."""
    return None if inputs is None else jnp.where(valid[..., None], inputs, 0.0)


def _branch(pred, true_fn, false_fn, operand):
    """``true_fn(operand)`` or ``false_fn(operand)``: chosen here for a Python bool, at run time
    (``lax.cond``, both branches compiled) for a traced one."""
    if isinstance(pred, bool):
        return true_fn(operand) if pred else false_fn(operand)
    return jax.lax.cond(pred, true_fn, false_fn, operand)


# --- the guide ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SLDSGuide:
    """Laplace-EM CAVI guide of an :class:`SLDS` (see the module docstring).

    Attributes:
        model: the SLDS.
        num_samples: Monte Carlo draws of q(x) per sweep for the recurrence terms.
        newton_steps: Newton steps of the Laplace update per sweep (warm-started: one tracks the mode).
        lbfgs_steps: L-BFGS iterations per sweep of the M-steps that are not closed form (the
            recurrent transitions'; a dynamics part without a closed form of its own).
        init_arhmm_iters: EM iterations of the ARHMM fitted to the start states at initialisation.
        init_kmeans_iters: Lloyd iterations of the k-means segmentation that starts the ARHMM.
        init_restarts: k-means + ARHMM restarts at initialisation (vmapped, seeds split from the
            ``init`` key); the one with the best exact ARHMM log joint on the start states is kept.
        fixed_params: skip the M-step (E-steps only: held-out scoring and prediction at fitted parameters).
        orthogonal_sweeps: iterations of an emissions M-step that is not closed form (the orthogonal
            emissions' majorisation sweeps; warm-started from the last C, so a few suffice).
    """

    model: SLDS
    num_samples: int = 4
    newton_steps: int = 1
    lbfgs_steps: int = 10
    init_arhmm_iters: int = 25
    init_kmeans_iters: int = 20
    init_restarts: int = 1
    fixed_params: bool = False
    orthogonal_sweeps: int = 10

    # --- q(z) ---------------------------------------------------------------------------------

    def _trans_terms(self, params: SLDSParams, xs: jax.Array, u: jax.Array | None) -> FactoredTransitions:
        """The [T-1, K, K] Monte Carlo E_q[log p(z_t | z_{t-1}, x_{t-1}, u_t)] over draws xs [S, T, D]
        (inputs u [T, M] or None), factored: the forward-backward never forms the K x K matrices."""
        return FactoredTransitions(*self.model.transitions.mean_factors(params, xs, u))

    def _zstep(self, params, mean, cov, cross, xs, valid, u):
        """q(z) for one sequence: (marginals, pairwise, entropy)."""
        dyn = self.model.dynamics.expected_log_lik(params, mean, cov, cross)
        trans = self._trans_terms(params, xs, u)
        post = forward_backward(params.log_init, trans, dyn, valid)
        entropy = post.log_normalizer - expected_potential(
            post.marginals, post.pairwise, params.log_init, trans, jnp.where(valid[:, None], dyn, 0.0)
        )
        return post.marginals, post.pairwise, entropy

    @partial(jax.jit, static_argnums=0)
    def _zstep_batch(self, params, mean, cov, cross, xs, valid, u):
        """:meth:`_zstep` of every sequence. Jitted (inlined into the caller's program) so that its
        trace is cached: ``init``'s ARHMM and ``update`` call it with the same shapes, and trace it once."""
        return jax.vmap(lambda *a: self._zstep(params, *a))(mean, cov, cross, xs, valid, u)

    # --- M-step: each part's own, from the statistics it reads off q --------------------------

    def _with_emission_m_step(self, new: SLDSParams, state: SLDSState, y: jax.Array, valid: jax.Array) -> SLDSParams:
        """``new`` with the emissions' M-step given the moments of q(x)."""
        em = self.model.emissions
        stats = em.statistics(state.x_mean, state.x_cov, y, valid.astype(y.dtype))
        return em.m_step(stats, new, self.orthogonal_sweeps)

    # jitted (inlined into the caller's program) so that its trace is cached: init's ARHMM and
    # update call it with the same shapes, and trace it once; likewise _transition_m_step
    @partial(jax.jit, static_argnums=0)
    def _dynamics_m_step(self, state: SLDSState) -> SLDSParams:
        """The dynamics' M-step and pi0's (the transitions part's) given q(z) and the moments of q(x),
        the rest of the parameters as in ``state``."""
        m = self.model
        stats = m.dynamics.statistics(state.marginals, state.x_mean, state.x_cov, state.x_cross)
        new = m.dynamics.m_step(stats, state.params, self.lbfgs_steps)
        return m.transitions.initial_m_step(stats.initial_counts, new)

    @partial(jax.jit, static_argnums=0)
    def _transition_m_step(
        self, params: SLDSParams, pair: jax.Array, xs: jax.Array, u: jax.Array | None
    ) -> SLDSParams:
        """The transitions' M-step given q(z_{t-1}, z_t) ``pair`` and the draws ``xs`` [B, S, T, D]."""
        tr = self.model.transitions
        return tr.m_step(tr.statistics(pair, xs, u), params, self.lbfgs_steps)

    # --- sweep --------------------------------------------------------------------------------

    def update(
        self, state: SLDSState, obs: jax.Array, mask: jax.Array | None = None, inputs: jax.Array | None = None
    ) -> SLDSState:
        """One Laplace-EM sweep: q(x), q(z), then the parameters (``inputs`` [B, T, M]: those of
        input-driven transitions). q(z) and the M-step's recurrence terms share one set of draws
        of the new q(x): one Monte Carlo objective ascended by both steps."""
        valid = _mask(obs, mask)
        return self._em_iteration(state, obs, valid, _clean_inputs(inputs, valid), e_step=True, laplace=True)

    def _em_iteration(
        self,
        state: SLDSState,
        obs: jax.Array,
        valid: jax.Array,
        u: jax.Array | None,
        e_step: bool | jax.Array,
        laplace: bool | jax.Array,
    ) -> SLDSState:
        """One EM iteration. With ``laplace``, a Laplace-EM sweep: q(x), q(z), then the parameters.
        Without, an iteration of the initialisation's ARHMM on the states that q(x) is a point mass on:
        q(z) (unless not ``e_step``), then the dynamics and transitions.

        ``e_step`` and ``laplace`` are Python bools or traced bool scalars; traced, both branches are
        in the program and chosen at run time. :meth:`start_and_sweep` calls this once for both kinds
        of iteration, so the q(z) step and the M-step that they share appear in its program once."""
        state, xs = _branch(laplace, lambda s: self._laplace_step(s, obs, valid, u), self._point_mass_draws, state)
        state = _branch(e_step, lambda s: self._z_step(s, xs, valid, u), lambda s: s, state)
        if self.fixed_params:
            return state
        new = self._dynamics_m_step(state)
        if self.model.emissions is not None:
            new = _branch(laplace, lambda p: self._with_emission_m_step(p, state, obs, valid), lambda p: p, new)
        return state._replace(params=self._transition_m_step(new, state.pairwise, xs, u))

    def _laplace_step(
        self, state: SLDSState, obs: jax.Array, valid: jax.Array, u: jax.Array | None
    ) -> tuple[SLDSState, jax.Array]:
        """q(x) by the Laplace step at the state's parameters and q(z), and the draws of the new q(x)
        [B, S, T, D] for q(z) and the M-step (the state's key moves on).

        q(x) comes first: ``init`` and ``init_from_params`` then need no Laplace step of their own, and
        the step compiles once, in ``update``'s program only."""
        key, k_z = flat_random.split(state.rng_key)
        params = state.params
        if not self.model.observed_state:
            mean, cov, cross, logdet, chol = jax.vmap(
                lambda *a: laplace_step(self.model, params, *a, newton_steps=self.newton_steps)
            )(state.x_mean, obs, state.marginals, state.pairwise, valid, u)
            state = state._replace(x_mean=mean, x_cov=cov, x_cross=cross, x_logdet=logdet, x_chol=chol)
        return state._replace(rng_key=key), self._draws(k_z, state, valid)

    def _point_mass_draws(self, state: SLDSState) -> tuple[SLDSState, jax.Array]:
        """The state and its "draws" when q(x) is a point mass on ``x_mean`` (the ARHMM of the
        initialisation): S copies of the states, in the shape of :meth:`_laplace_step`'s draws."""
        b_, t_, d = state.x_mean.shape
        return state, jnp.broadcast_to(state.x_mean[:, None], (b_, self._num_draws, t_, d))

    def _z_step(self, state: SLDSState, xs: jax.Array, valid: jax.Array, u: jax.Array | None) -> SLDSState:
        """q(z) at the state's parameters and q(x), with the draws ``xs`` [B, S, T, D]."""
        marg, pair, ent = self._zstep_batch(state.params, state.x_mean, state.x_cov, state.x_cross, xs, valid, u)
        return state._replace(marginals=marg, pairwise=pair, z_entropy=ent)

    def start_and_sweep(
        self,
        state: SLDSState,
        first: bool | jax.Array,
        rng_key: jax.Array,
        obs: jax.Array,
        mask: jax.Array | None = None,
        inputs: jax.Array | None = None,
    ) -> tuple[SLDSState, jax.Array]:
        """:class:`~navsds.inference.cavi.CAVI`'s step: ``update`` of ``state`` or, when ``first``, of
        ``init(rng_key, ...)``, and the loss (-ELBO) after it.

        The same state and loss as that sequence of calls (to rounding), but one loop runs the
        initialisation's ARHMM iterations (first call only) and the sweep, so the q(z) step and the
        M-step that both use appear in the program once (XLA does not merge two copies, and each
        costs compile time; bench/README.md). The loop covers one segmentation restart; with
        ``init_restarts`` > 1 (vmapped ARHMMs) or ``fixed_params`` this is ``init`` then ``update``."""
        if self.init_restarts > 1 or self.fixed_params:
            state = jax.lax.cond(first, lambda: self.init(rng_key, obs, mask, inputs), lambda: state)
            state = self.update(state, obs, mask, inputs)
            return state, -self.elbo(state, obs, mask, inputs)
        valid = _mask(obs, mask)
        u = _clean_inputs(inputs, valid)
        arhmm_iters = self.init_arhmm_iters + 1  # iterations 0 .. arhmm_iters - 1; the sweep is the last
        state = jax.lax.cond(first, lambda: self._start(rng_key, obs, valid), lambda: state)

        def iteration(i, s):
            if self._noise_read_from_arhmm:
                s = jax.lax.cond(first & (i == arhmm_iters), lambda s: self._arhmm_noise(s, valid), lambda s: s, s)
            return self._em_iteration(s, obs, valid, u, e_step=i > 0, laplace=i >= arhmm_iters)

        state = jax.lax.fori_loop(jnp.where(first, 0, arhmm_iters), arhmm_iters + 1, iteration, state)
        return state, -self.elbo(state, obs, mask, inputs)

    def init_from_params(
        self,
        rng_key: jax.Array,
        params: SLDSParams,
        obs: jax.Array,
        mask: jax.Array | None = None,
        inputs: jax.Array | None = None,
    ) -> SLDSState:
        """A state at given parameters (e.g. fitted ones, on held-out data): x from the least-squares
        inverse of the emissions, uniform q(z); the first ``update`` (fixed parameters) starts with
        the Laplace step. ``inputs`` is taken for the guide's common signature: the state does not
        depend on it, the updates read the inputs."""
        valid = _mask(obs, mask)
        k, d = self.model.num_states, self.model.latent_dim
        b_, t_ = valid.shape
        w = valid.astype(obs.dtype)
        if self.model.observed_state:
            x0 = obs
        else:
            x0 = jnp.einsum("dn,btn->btd", jnp.linalg.pinv(params.C), obs - params.d) * w[..., None]
        marg = jnp.full((b_, t_, k), 1.0 / k) * w[..., None]
        pair = marg[:, :-1, :, None] * marg[:, 1:, None, :] * w[:, 1:, None, None]
        zeros_cov = jnp.zeros((b_, t_, d, d), obs.dtype)
        chol = BlockCholesky(zeros_cov + jnp.eye(d), zeros_cov[:, 1:])
        state = SLDSState(
            params, x0, zeros_cov, zeros_cov[:, 1:], jnp.zeros(b_), chol, marg, pair, jnp.zeros(b_), rng_key
        )
        if self.model.observed_state:
            return state
        mean, cov, cross, logdet, chol = emission_belief(params, x0, valid)
        return state._replace(x_mean=mean, x_cov=cov, x_cross=cross, x_logdet=logdet, x_chol=chol)

    @property
    def _draws_are_exact(self) -> bool:
        """Whether one "draw", the mean of q(x), stands for q(x): the transitions do not look at x
        or x is exact (observed states)."""
        return self.model.observed_state or not self.model.transitions.depends_on_state

    @property
    def _num_draws(self) -> int:
        """S, the draws of q(x) per sweep."""
        return 1 if self._draws_are_exact else self.num_samples

    def _draws(self, key: jax.Array, state: SLDSState, valid: jax.Array) -> jax.Array:
        """[B, S, T, D] draws of q(x) (S = :attr:`_num_draws`)."""
        if self._draws_are_exact:
            return state.x_mean[:, None]
        return batch_sample(key, state.x_chol, state.x_mean, self.num_samples)

    # --- objective ----------------------------------------------------------------------------

    def elbo(
        self, state: SLDSState, obs: jax.Array, mask: jax.Array | None = None, inputs: jax.Array | None = None
    ) -> jax.Array:
        """The ELBO (nats, summed over sequences) of ``state``; MC over ``num_samples`` draws of q(x)
        for the recurrence normaliser (see the module docstring)."""
        valid = _mask(obs, mask)
        return jnp.sum(self.sequence_elbo(state, obs, valid, inputs)) + self.model.log_prior(state.params)

    def sequence_elbo(
        self, state: SLDSState, obs: jax.Array, mask: jax.Array | None = None, inputs: jax.Array | None = None
    ) -> jax.Array:
        """[B] per-sequence ELBO without the parameter prior."""
        valid = _mask(obs, mask)
        u = _clean_inputs(inputs, valid)
        params = state.params
        d = self.model.latent_dim
        xs = self._draws(jax.random.fold_in(state.rng_key, 1), state, valid)

        def one(mean, cov, cross, logdet, marg, pair, ent, y, xs_b, v, u_b):
            w = v.astype(mean.dtype)
            dyn = self.model.dynamics.expected_log_lik(params, mean, cov, cross)
            trans = self._trans_terms(params, xs_b, u_b)
            val = expected_potential(marg, pair, params.log_init, trans, jnp.where(v[:, None], dyn, 0.0)) + ent
            if not self.model.observed_state:
                val += jnp.sum(w * self.model.emissions.expected_log_lik(params, mean, cov, y))
                val += 0.5 * jnp.sum(w) * d * (1.0 + LOG_2PI) - 0.5 * logdet
            return val

        return jax.vmap(one)(
            state.x_mean,
            state.x_cov,
            state.x_cross,
            state.x_logdet,
            state.marginals,
            state.pairwise,
            state.z_entropy,
            obs,
            xs,
            valid,
            u,
        )

    # --- initialisation -----------------------------------------------------------------------

    def init(
        self, rng_key: jax.Array, obs: jax.Array, mask: jax.Array | None = None, inputs: jax.Array | None = None
    ) -> SLDSState:
        """Start states (the emissions part's ``initial_states``: PCA, or the data) -> k-means
        segmentation of (x_t, x_t - x_{t-1}) -> ARHMM EM on the start states (the same parts' M-steps,
        exact E-step) -> q(x) centred on the start states (the emissions' precision per step; the
        first ``update`` begins with the Laplace step).

        The segmentation is the step that lands in local optima (two true states merged into one
        cluster, which EM then never splits), so it is restarted ``init_restarts`` times side by side
        (vmapped) and the restart with the best exact ARHMM objective (log p(x_start | θ) + log p(θ),
        z summed out) is kept. That costs only observed-state EM, not full Laplace-EM runs. Seeded by
        ``rng_key`` (the k-means seeds and the MC draws), so reproducible; run several keys with
        ``CAVI.run(..., num_restarts=)`` to also restart the Laplace-EM and keep the best ELBO.

        Shapes: ``obs`` [B, T, N], ``mask`` [B, T] (True = valid step), ``inputs`` [B, T, M] (those
        of input-driven transitions; the ARHMM fits their weights too)."""
        m = self.model
        valid = _mask(obs, mask)
        u = _clean_inputs(inputs, valid)
        if self.init_restarts == 1:
            state = self._arhmm(self._start(rng_key, obs, valid), obs, valid, u)
        else:
            key_km, key_sweeps, x0, emissions = self._start_states(rng_key, obs, valid)
            # the same segmentation, vmapped over its k-means seeds
            states = jax.vmap(
                lambda kk: self._arhmm(self._segmentation_start(kk, key_sweeps, x0, emissions, valid), obs, valid, u)
            )(flat_random.split(key_km, self.init_restarts))
            # exact for the observed-state variant (no Monte Carlo): the ARHMM's log joint of the start states
            arhmm = SLDSGuide(SLDS(m.num_states, m.latent_dim, transitions=m.transitions, dynamics=m.dynamics,
                                   emissions=None))
            scores = jax.vmap(lambda s: arhmm.elbo(s, x0, valid, u))(states)
            best = jnp.argmax(jnp.where(jnp.isfinite(scores), scores, -jnp.inf))
            state = jax.tree_util.tree_map(lambda a: a[best], states)
        if self._noise_read_from_arhmm:
            state = self._arhmm_noise(state, valid)
        if m.observed_state:
            return state
        mean, cov, cross, logdet, chol = emission_belief(state.params, state.x_mean, valid)
        return state._replace(x_mean=mean, x_cov=cov, x_cross=cross, x_logdet=logdet, x_chol=chol)

    def _start_states(
        self, rng_key: jax.Array, obs: jax.Array, valid: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array, tuple[jax.Array, jax.Array, jax.Array]]:
        """The keys of the k-means seeds and of the sweeps, the start states x0 [B, T, D] (the data for
        the observed-state variant; the emissions part's otherwise, zero at padded steps) and the
        emissions (C [N, D], d [N], noise variances [N]) they imply."""
        m = self.model
        d = m.latent_dim
        key_km, _, key_sweeps = flat_random.split(rng_key, 3)
        if m.observed_state:
            return key_km, key_sweeps, obs, (jnp.eye(d), jnp.zeros(d), jnp.ones(d))
        x0, emissions = m.emissions.initial_states(obs, valid, d)
        return key_km, key_sweeps, x0, emissions

    def _start(self, rng_key: jax.Array, obs: jax.Array, valid: jax.Array) -> SLDSState:
        """The state the initialisation's ARHMM starts from (one segmentation restart, seeded as the
        first of ``init``'s restart seeds)."""
        key_km, key_sweeps, x0, emissions = self._start_states(rng_key, obs, valid)
        return self._segmentation_start(flat_random.split(key_km, 1)[0], key_sweeps, x0, emissions, valid)

    def _segmentation_start(
        self,
        key_km: jax.Array,
        key_sweeps: jax.Array,
        x0: jax.Array,
        emissions: tuple[jax.Array, jax.Array, jax.Array],
        valid: jax.Array,
    ) -> SLDSState:
        """The ARHMM's start on the start states ``x0`` [B, T, D]: q(z) a k-means segmentation of
        (x_t, x_t - x_{t-1}) (segments of similar affine dynamics), q(x) a point mass on x0. The first
        ARHMM iteration is then the hard segmentation's M-step. ``emissions`` (C, d, noise variances)
        and the sweeps' key ``key_sweeps`` are already the state's: the ARHMM reads neither."""
        k, d = self.model.num_states, self.model.latent_dim
        marg, pair = segmentation(key_km, x0, valid, k, self.init_kmeans_iters)
        b_, t_ = valid.shape
        p0 = start_params(k, d, self.model.transitions.input_dim, emissions)
        # The ARHMM's EM steps are the sweep's own q(z) and parameter steps (:meth:`_em_iteration`) at a
        # q(x) that is a point mass on the start states, in the sweep's shapes; the zero covariances are
        # hidden from XLA's constant folding, so that the kernels are the sweep's.
        zeros_cov = jax.lax.optimization_barrier(jnp.zeros((b_, t_, d, d), x0.dtype))
        eye_chol = BlockCholesky(zeros_cov + jnp.eye(d, dtype=x0.dtype), zeros_cov[:, 1:])
        zeros_b = jnp.zeros(b_, x0.dtype)
        return SLDSState(p0, x0, zeros_cov, zeros_cov[:, 1:], zeros_b, eye_chol, marg, pair, zeros_b, key_sweeps)

    def _arhmm(self, state: SLDSState, obs: jax.Array, valid: jax.Array, u: jax.Array | None) -> SLDSState:
        """``init_arhmm_iters`` exact EM iterations of the ARHMM from :meth:`_segmentation_start`:
        the M-step, then (E, M) ``init_arhmm_iters`` times, as one loop of (E unless first, M), so the
        M-step with its L-BFGS is compiled once, not twice."""
        return jax.lax.fori_loop(
            0,
            self.init_arhmm_iters + 1,
            lambda i, s: self._em_iteration(s, obs, valid, u, e_step=i > 0, laplace=False),
            state,
        )

    @property
    def _noise_read_from_arhmm(self) -> bool:
        """Whether the emission noise is read from the ARHMM's residuals (the emissions part's
        ``noise_from_residuals``; never for observed states)."""
        return not self.model.observed_state and self.model.emissions.noise_from_residuals

    def _arhmm_noise(self, state: SLDSState, valid: jax.Array) -> SLDSState:
        """The state with the emission noise raised to the moment estimate from the fitted ARHMM."""
        p = state.params
        obs_var = self.model.emissions.start_noise(p, state.marginals, state.x_mean, valid)
        return state._replace(params=p._replace(obs_var=obs_var))

    # --- checks and the numpyro guide --------------------------------------------------------

    def check_input(self, obs: jax.Array, mask: jax.Array | None = None, inputs: jax.Array | None = None) -> None:
        """Clear errors before fitting: shape [B, T, N], NaN at valid steps, sequences of < 2 steps;
        inputs of the wrong shape, missing or unexpected, or non-finite at valid steps."""
        name = type(self.model).__name__
        check_sequences(obs, mask, self.model.obs_dim, name, min_length=2)
        check_inputs(inputs, mask, self.model.transitions.input_dim, tuple(obs.shape[:2]), name)

    def site_values(self, state: SLDSState) -> dict[str, jax.Array]:
        """The model's parameter sites (full names, e.g. ``slds/dynamics/precision``) at the state's
        point parameters: the fit as a point estimate, as the comparison runner and
        ``handlers.substitute`` take it (the sites :meth:`bind` puts its Deltas on)."""
        return self.model.site_values(state.params)

    def bind(self, state: SLDSState):
        """A numpyro guide with the model's signature: Delta at the point parameters and, for the
        latent-state model, the whole path ``x`` [T, B, D] (the model's scanned site, time first) drawn
        from q(x) with its exact log density (:class:`GaussianChain`). z is left to the model: drawn
        from its prior given x by ``Predictive``, or given explicitly to ``handlers.substitute``
        (tested: with one state every draw scores exactly the guide's ELBO). Summing z out under
        ``numpyro.contrib.funsor.enum`` works for the observed-state model, but with a substituted
        latent path numpyro 0.22's scan refuses the enumerated shapes ("nested scan ... not
        supported"). Not ``numpyro.infer.TraceEnum_ELBO`` either: it has no elimination of the markov
        time dimension of a ``scan``-enumerated site and silently returns a wrong value (a 3-step HMM:
        -27.74 against the exact -23.96, which ``log_density`` matches)."""
        model = self.model
        sites = model.site_values(state.params)

        def guide(obs=None, mask=None, num_sequences=None, num_steps=None, inputs=None):
            for name, value in sites.items():
                numpyro.sample(name, dist.Delta(value, event_dim=jnp.ndim(value)))
            if not model.observed_state:
                numpyro.sample(f"{model.name}/x", GaussianChain(state.x_mean, state.x_chol, time_first=True))

        return guide


def draw_posterior_states(rng_key: jax.Array, guide: SLDSGuide, state: SLDSState) -> jax.Array:
    """[B, S, T, D] draws of q(x) (S = ``guide.num_samples``), e.g. for posterior predictive checks."""
    return batch_sample(rng_key, state.x_chol, state.x_mean, guide.num_samples)


__all__ = ["SLDSGuide", "SLDSState", "draw_posterior_states"]
