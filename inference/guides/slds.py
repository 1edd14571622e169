"""Laplace-EM for :class:`~navsds.models.slds.SLDS`: structured mean field q(z) q(x) with point
parameters, as a CAVI guide (``init`` / ``update`` / ``elbo`` / ``bind`` / ``check_input``).

One sweep, per sequence (all vmapped over the batch):

1. q(x) = N(mode, J^-1) by Newton's method on ``E_q(z)[log p(x, y, z)]``, which is concave in x: the
   negative Hessian J is block tridiagonal (dynamics couple neighbours, the recurrence adds a
   block-diagonal softmax curvature), so each step is a block-tridiagonal Cholesky solve (the shape of
   a Kalman smoother), and each step backtracks from the full step (1, 1/2, 1/4, else none) per
   sequence until the objective does not fall. Warm-started from the last sweep, one step per sweep
   (the default) tracks the mode; J is the negative Hessian that step factorised;
2. q(z) by forward-backward in log space with the expected potentials
   ``E_q(x)[log p(x_t | x_{t-1}, z_t)]`` (exact, from the Gaussian moments of q(x)) and
   ``E_q(x)[log p(z_t | z_{t-1}, x_{t-1})]`` (Monte Carlo over ``num_samples`` draws of q(x): the
   softmax normaliser has no closed-form expectation);
3. closed-form M-step (MAP under the conjugate priors) of the initial state, dynamics, emissions and
   stationary transitions; L-BFGS on the recurrence weights (log_P, R, r, and the input weights W of
   input-driven transitions) with the same draws as step 2.

q(x) comes first so that the Laplace step appears in one compiled program only (``update``'s):
``init`` ends with the ARHMM's q(z) and a q(x) centred on the PCA states, which the first sweep's
Laplace step replaces.

ELBO = E_q[log p(y, x, z | θ)] + H[q(z)] + H[q(x)] + log p(θ), exact except for the expected softmax
normaliser, which is a ``num_samples``-draw Monte Carlo average (unbiased for that term; the draws
change every sweep, so the reported ELBO carries MC noise of that size). The Laplace step maximises
the expected log joint, not the ELBO, so the ELBO is not guaranteed to rise in every sweep (as in
ssm); in practice it rises up to that noise.

With one state and no recurrence the model is a linear-Gaussian chain, the Laplace step is exact and
q(x) equals the Kalman smoother's posterior (tested). The observed-state variant (``emissions=None``)
is the recurrent ARHMM: q(x) is the data, and the sweep is exact EM with the forward algorithm
(:func:`observed_log_likelihood`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
from jax.scipy.linalg import cho_solve

from navsds.inference.hmm import FactoredTransitions, expected_potential, forward_backward, forward_filter
from navsds.inference.kmeans import kmeans
from navsds.inference.lds import (
    BlockCholesky,
    batch_sample,
    block_cholesky,
    block_covariances,
    block_logdet,
    block_solve,
)
from navsds.models.slds import (
    SLDS,
    SLDSParams,
    check_inputs,
    check_sequences,
    dynamics_log_lik,
    emission_log_lik,
    leading_row_normaliser,
    mean_transition_factors,
    polar_factor,
    spd_inverse,
    transition_curvature,
    transition_log_lik,
    transition_log_probs,
)
from navsds.numerics import flat_random
from navsds.numerics.constants import LOG_2PI
from navsds.numerics.lbfgs import minimize_lbfgs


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


def _outer(a: jax.Array, b: jax.Array) -> jax.Array:
    return a[..., :, None] * b[..., None, :]


def _branch(pred, true_fn, false_fn, operand):
    """``true_fn(operand)`` or ``false_fn(operand)``: chosen here for a Python bool, at run time
    (``lax.cond``, both branches compiled) for a traced one."""
    if isinstance(pred, bool):
        return true_fn(operand) if pred else false_fn(operand)
    return jax.lax.cond(pred, true_fn, false_fn, operand)


# --- expected potentials under q(x) ---------------------------------------------------------------


def expected_dynamics_log_lik(params: SLDSParams, mean: jax.Array, cov: jax.Array, cross: jax.Array) -> jax.Array:
    """[T, K] E_q[log N(x_t | A_k x_{t-1} + b_k, Q_k)] (t = 0: the initial N(mu0_k, Q0_k)) for one
    sequence with q(x) moments ``mean`` [T, D], ``cov`` [T, D, D], ``cross`` [T-1, D, D].

    The log density at the mean (:func:`~navsds.models.slds.dynamics_log_lik`) minus half the
    expected quadratic form of the deviations, tr(Q_k^-1 E[e e^T]) with e = (x_t - m_t) - A_k (x_{t-1}
    - m_{t-1}): <Q_k^-1, cov_t> + <A_k^T Q_k^-1 A_k, cov_{t-1}> - 2 <Q_k^-1 A_k, cross_t>, each an
    inner product of flattened D x D blocks, so one plain [T, D^2] x [D^2, K] product per term."""
    d = params.A.shape[-1]
    q_inv = spd_inverse(params.Q)
    flat = lambda a: a.reshape(*a.shape[:-2], d * d)  # noqa: E731
    per_state = lambda blocks, maps: flat(blocks) @ flat(maps).T  # noqa: E731  [T, K]
    first = per_state(cov[0], spd_inverse(params.init_cov))  # [K]
    rest = (
        per_state(cov[1:], q_inv)
        + per_state(cov[:-1], jnp.swapaxes(params.A, -1, -2) @ q_inv @ params.A)
        - 2.0 * per_state(cross, q_inv @ params.A)
    )
    trace = jnp.concatenate([first[None], rest], axis=0)
    return dynamics_log_lik(params, mean) - 0.5 * trace


def expected_emission_log_lik(params: SLDSParams, mean: jax.Array, cov: jax.Array, y: jax.Array) -> jax.Array:
    """[T] E_q[log N(y_t | C x_t + d, diag(obs_var))] for one sequence."""
    resid = y - mean @ params.C.T - params.d
    ccov = jnp.einsum("ni,tij,nj->tn", params.C, cov, params.C)
    return -0.5 * jnp.sum(LOG_2PI + jnp.log(params.obs_var) + (resid**2 + ccov) / params.obs_var, axis=-1)


# --- the guide ------------------------------------------------------------------------------------


def _noise_from_residual_lag(params: SLDSParams, marg: jax.Array, x0: jax.Array, valid: jax.Array,
                             C: jax.Array) -> jax.Array:
    """[N] a moment estimate of the emission noise variance from an ARHMM fitted to noisy states.

    When the states ``x0`` [B, T, D] are the noisy projections ``x + e`` (PCA keeps every direction
    when N = D, so it leaves no residual to read the noise from), the ARHMM's one-step residuals
    ``r_t = x0_t - A x0_{t-1} - b = w_t + e_t - A e_{t-1}`` are correlated at lag one:
    ``E[r_t r_{t-1}^T] = -A S`` (S the noise covariance in the latent frame), whatever the dynamics
    noise w. So ``S = -A^-1 E[r_t r_{t-1}^T]`` with A the marginals' average dynamics matrix, mapped to
    the observations by ``C`` [N, D] and read on the diagonal; negative where there is no such
    signature (then the caller's floor stands). Without it the emission noise starts at its floor, the
    dynamics noise absorbs the observation noise, and Laplace-EM spends tens of sweeps moving it back.
    ``marg`` [B, T, K] the ARHMM's q(z), ``valid`` [B, T]."""
    pred = jnp.einsum("kde,bte->btkd", params.A, x0[:, :-1]) + params.b
    resid = x0[:, 1:] - jnp.einsum("btk,btkd->btd", marg[:, 1:], pred)  # [B, T-1, D], r_t for t >= 1
    pair = (valid[:, 2:] & valid[:, 1:-1] & valid[:, :-2]).astype(x0.dtype)
    lag = jnp.einsum("bt,btd,bte->de", pair, resid[:, 1:], resid[:, :-1]) / jnp.maximum(jnp.sum(pair), 1.0)
    weights = jnp.einsum("btk,bt->k", marg[:, 2:], pair)
    a_mean = jnp.einsum("k,kde->de", weights, params.A) / jnp.maximum(jnp.sum(weights), 1.0)
    s_latent = -jnp.linalg.solve(a_mean, lag)
    s_latent = 0.5 * (s_latent + s_latent.T)
    return jnp.einsum("nd,de,ne->n", C, s_latent, C)


@dataclass(frozen=True)
class SLDSGuide:
    """Laplace-EM CAVI guide of an :class:`SLDS` (see the module docstring).

    Attributes:
        model: the SLDS.
        num_samples: Monte Carlo draws of q(x) per sweep for the recurrence terms.
        newton_steps: Newton steps of the Laplace update per sweep (warm-started; on the shared K = 10
            benchmark a second step changed neither the ELBO nor the held-out ELBO after 25 sweeps at
            the fourth digit, in float64 or float32).
        lbfgs_steps: L-BFGS iterations on the recurrence weights per sweep.
        init_arhmm_iters: EM iterations of the ARHMM fitted to the PCA states at initialisation.
        init_kmeans_iters: Lloyd iterations of the k-means segmentation that starts the ARHMM.
        init_restarts: k-means + ARHMM restarts at initialisation (vmapped, seeds split from the
            ``init`` key); the one with the best exact ARHMM log joint on the PCA states is kept.
        fixed_params: skip the M-step (E-steps only: held-out scoring and prediction at fitted parameters).
        orthogonal_sweeps: majorisation sweeps of the orthonormal C per M-step (orthogonal emissions;
            warm-started from the last C, so a few suffice).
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
        return FactoredTransitions(*mean_transition_factors(params, self.model.transitions.kind, xs, u))

    def _zstep(self, params, mean, cov, cross, xs, valid, u):
        """q(z) for one sequence: (marginals, pairwise, entropy)."""
        dyn = expected_dynamics_log_lik(params, mean, cov, cross)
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

    # --- q(x): Laplace ------------------------------------------------------------------------

    def _objective(self, params, x, y, marg, pair, valid, u):
        """E_q(z)[log p(x, y, z)] up to terms free of x, for one sequence (ghost N(0, I) at padded steps)."""
        w = valid.astype(x.dtype)
        val = jnp.sum(w * emission_log_lik(params, x, y))
        val += jnp.sum(marg * dynamics_log_lik(params, x))  # marg is zero at padded steps
        val += transition_log_lik(params, self.model.transitions.kind, x, pair, u)
        return val - 0.5 * jnp.sum((1.0 - w)[:, None] * x**2)

    def _precision_blocks(self, params, x, marg, pair, valid, u):
        """Negative Hessian of :meth:`_objective` in x: (diag [T, D, D], lower [T-1, D, D])."""
        d = x.shape[-1]
        w = valid.astype(x.dtype)
        q_inv = spd_inverse(params.Q)
        q0_inv = spd_inverse(params.init_cov)
        c_s_c = params.C.T @ (params.C / params.obs_var[:, None])
        k = marg.shape[-1]
        # per-state blocks flattened to [K, D * D] so that each weighting by q(z_t) is one plain matmul
        # (XLA's batched dot of tiny matrices is slow on CPU)
        flat = lambda a: a.reshape(k, d * d)  # noqa: E731
        blocks = lambda w, a: (w @ flat(a)).reshape(*w.shape[:-1], d, d)  # noqa: E731
        at_q_a = jnp.einsum("kji,kjl,klm->kim", params.A, q_inv, params.A)
        diag = w[:, None, None] * c_s_c + (1.0 - w)[:, None, None] * jnp.eye(d)
        diag = diag.at[0].add(blocks(marg[0], q0_inv))
        diag = diag.at[1:].add(blocks(marg[1:], q_inv))
        diag = diag.at[:-1].add(blocks(marg[1:], at_q_a))
        lower = -blocks(marg[1:], q_inv @ params.A)
        if self.model.transitions.kind != "stationary":
            diag = diag.at[:-1].add(transition_curvature(params, self.model.transitions.kind, x, pair, u))
        return diag, lower

    def _xstep(self, params, x, y, marg, pair, valid, u):
        """Laplace q(x) for one sequence: (mode, cov, cross, logdet J)."""
        obj = lambda v: self._objective(params, v, y, marg, pair, valid, u)  # noqa: E731
        value_and_grad = jax.value_and_grad(obj)

        def newton(x):
            """One damped Newton step: (new x, the factor of the precision at x)."""
            value, grad = value_and_grad(x)
            chol = block_cholesky(*self._precision_blocks(params, x, marg, pair, valid, u))
            step = block_solve(chol, grad)
            # backtracking from the full step: one evaluation when it does not lower the objective
            # (nearly every warm-started step), a halving while it does, down to 1/4; then no move.
            # Under vmap the loop runs until the last sequence is done, so "lower" allows the rounding
            # error of the sum (near the mode a full step changes it by less: in float32 half the
            # sequences would otherwise halve twice for nothing).
            # (as a do-while from scale 2: the objective appears once in the program, not twice)
            floor = value - 64.0 * jnp.finfo(x.dtype).eps * (1.0 + jnp.abs(value))
            not_done = lambda c: (c[0] > 0.3) & ~(c[1] >= floor)  # noqa: E731  (NaN: not done)
            halve = lambda c: (0.5 * c[0], obj(x + 0.5 * c[0] * step))  # noqa: E731
            start = (jnp.full((), 2.0, x.dtype), jnp.full((), -jnp.inf, x.dtype))
            scale, new_value = jax.lax.while_loop(not_done, halve, start)
            return jnp.where(new_value >= floor, x + scale * step, x), chol

        # the precision of q(x) is the one the last Newton step factorised (at the point it started
        # from): one factorisation per step serves both, where a fresh one at the new mode cost ~10 % of
        # a sweep. Warm-started, the last step is small and the two agree: on the K = 10 benchmark
        # (float32) the ELBO after 25 sweeps was -0.7549 against -0.7546, held out -0.7440 against
        # -0.7435, inside the 4-draw Monte Carlo noise. With one state and no recurrence the
        # precision does not depend on x, so the Kalman-smoother equality is exact either way.
        chol = None
        for _ in range(self.newton_steps):
            x, chol = newton(x)
        if chol is None:
            chol = block_cholesky(*self._precision_blocks(params, x, marg, pair, valid, u))
        cov, cross = block_covariances(chol)
        return x, cov, cross, block_logdet(chol), chol

    # --- M-step -------------------------------------------------------------------------------

    def _with_emission_m_step(self, new: SLDSParams, state: SLDSState, y: jax.Array, valid: jax.Array) -> SLDSParams:
        """``new`` with the MAP emissions given the moments of q(x) (``state.params`` the current ones)."""
        mean, exx = state.x_mean, state.x_cov + _outer(state.x_mean, state.x_mean)
        C, dd, obs_var = self._emission_m_step(exx, mean, y, valid.astype(y.dtype), state.params)
        return new._replace(C=C, d=dd, obs_var=obs_var)

    # jitted, like _zstep_batch and _transition_m_step: traced once for init's ARHMM and update
    @partial(jax.jit, static_argnums=0)
    def _dynamics_m_step(self, state: SLDSState) -> SLDSParams:
        """MAP initial-state distribution, initial-state probabilities and per-state dynamics given
        q(z) and the moments of q(x) (the rest of the parameters as in ``state``)."""
        m = self.model
        p = state.params
        dyn = m.dynamics
        d = m.latent_dim
        marg = state.marginals
        mean, cov, cross = state.x_mean, state.x_cov, state.x_cross
        exx = cov + _outer(mean, mean)  # [B, T, D, D]
        exx_prev = cross + _outer(mean[:, 1:], mean[:, :-1])  # E[x_t x_{t-1}^T]
        # every sufficient statistic of the dynamics from one weighted sum of the second moments of
        # phi_t = [x_{t-1}, 1, x_t] (one reduction instead of six: each is a kernel XLA compiles)
        ones = jnp.ones((mean.shape[0], mean.shape[1] - 1, 1, 1), mean.dtype)
        m_prev, m_next = mean[:, :-1, :, None], mean[:, 1:, :, None]
        phi2 = jnp.concatenate(
            [
                jnp.concatenate([exx[:, :-1], m_prev, jnp.swapaxes(exx_prev, -1, -2)], axis=-1),
                jnp.concatenate([jnp.swapaxes(m_prev, -1, -2), ones, jnp.swapaxes(m_next, -1, -2)], axis=-1),
                jnp.concatenate([exx_prev, m_next, exx[:, 1:]], axis=-1),
            ],
            axis=-2,
        )  # [B, T-1, 2D+1, 2D+1]
        stats = jnp.einsum("btk,btij->kij", marg[:, 1:], phi2)
        s_pp, s_xp, s_xx = stats[:, : d + 1, : d + 1], stats[:, d + 1 :, : d + 1], stats[:, d + 1 :, d + 1 :]
        n_k = stats[:, d, d]
        m0, v0_inv = dyn.weight_prior(d)
        nu = dyn.prior_dof(d)
        psi0 = nu * dyn.noise_var * jnp.eye(d)
        post_prec = s_pp + v0_inv
        rhs = jnp.swapaxes(s_xp + m0 @ v0_inv, 1, 2)
        weights = cho_solve((jnp.linalg.cholesky(post_prec), True), rhs).swapaxes(1, 2)  # SPD: no pivoted LU
        scatter = psi0 + s_xx + m0 @ v0_inv @ m0.T - weights @ post_prec @ jnp.swapaxes(weights, 1, 2)
        Q = scatter / (nu - d - 1 + (d + 1) + n_k)[:, None, None]
        Q = 0.5 * (Q + jnp.swapaxes(Q, 1, 2))
        A, b = weights[..., :d], weights[..., d]
        # initial state (Normal-Wishart, prior mean 0)
        # likewise from the second moments of [x_0, 1]
        m_first = mean[:, 0, :, None]
        first2 = jnp.concatenate(
            [
                jnp.concatenate([exx[:, 0], m_first], axis=-1),
                jnp.concatenate([jnp.swapaxes(m_first, -1, -2), jnp.ones_like(m_first[:, :1])], axis=-1),
            ],
            axis=-2,
        )  # [B, D+1, D+1]
        stats0 = jnp.einsum("bk,bij->kij", marg[:, 0], first2)
        n0, s0 = stats0[:, d, d], stats0[:, :d, d]
        kap = dyn.init_precision + n0
        init_mean = s0 / kap[:, None]
        init_scatter = (
            nu * dyn.init_var * jnp.eye(d) + stats0[:, :d, :d] - kap[:, None, None] * _outer(init_mean, init_mean)
        )
        init_cov = init_scatter / (nu - d - 1 + 1 + n0)[:, None, None]
        init_cov = 0.5 * (init_cov + jnp.swapaxes(init_cov, 1, 2))
        conc = m.transitions.concentration
        # a state no sequence starts in keeps a weight whose exponential is still a normal number
        # after normalising (~1e-292 in float64, ~1e-31 in float32): at exactly 0 the Dirichlet
        # prior's (concentration - 1) log pi0 is 0 * -inf = NaN
        counts0 = jnp.maximum(n0 + conc - 1.0, 0.0)
        floor = jnp.sum(counts0) * jnp.finfo(n0.dtype).tiny / jnp.finfo(n0.dtype).eps
        log_init = jnp.log(counts0 + floor) - jnp.log(jnp.sum(counts0 + floor))
        return p._replace(log_init=log_init, init_mean=init_mean, init_cov=init_cov, A=A, b=b, Q=Q)

    def _emission_m_step(self, exx, mean, y, w, current: SLDSParams):
        em = self.model.emissions
        d = self.model.latent_dim
        if em.kind == "orthogonal":
            return self._orthogonal_emission_m_step(exx, mean, y, w, current)
        tot = jnp.sum(w)
        s_yy = jnp.einsum("bt,btn->n", w, y**2)
        if em.kind == "general":
            s_pp = jnp.concatenate(
                [
                    jnp.concatenate([jnp.einsum("bt,btij->ij", w, exx), jnp.einsum("bt,bti->i", w, mean)[:, None]], 1),
                    jnp.concatenate([jnp.einsum("bt,bti->i", w, mean), tot[None]])[None, :],
                ],
                0,
            )
            s_yx = jnp.einsum("bt,btn,bti->ni", w, y, mean)
            s_yp = jnp.concatenate([s_yx, jnp.einsum("bt,btn->n", w, y)[:, None]], 1)
            cols = d + 1
        else:
            # identity C: regress y - x on the constant only; E[(y - x)^2] needs E[x^2]
            resid_mean = jnp.einsum("bt,btn->n", w, y - mean)
            s_yy = jnp.einsum("bt,btn->n", w, y**2 - 2 * y * mean) + jnp.einsum("bt,btnn->n", w, exx)
            s_pp = tot[None, None]
            s_yp = resid_mean[:, None]
            cols = 1
        post_prec = s_pp + em.weight_precision * jnp.eye(cols)
        weights = cho_solve((jnp.linalg.cholesky(post_prec), True), s_yp.T).T  # [N, cols]
        psi = s_yy - jnp.einsum("ni,ij,nj->n", weights, post_prec, weights)
        a0, b0 = em.noise_shape, em.noise_shape * em.noise_var
        prec = (a0 - 1.0 + 0.5 * (cols + tot)) / (b0 + 0.5 * psi)
        n = self.model.obs_dim
        C = weights[:, :d] if em.kind == "general" else jnp.eye(n, d)
        return C, weights[:, -1], 1.0 / prec

    def _orthogonal_emission_m_step(self, exx, mean, y, w, current: SLDSParams):
        """Orthonormal C, then d and the noise, raising the expected log joint (coordinate ascent).

        With the noise precisions W = diag(1/s) of ``current`` held, the C-step minimises
        ``f(C) = tr(W C S_xx C^T) - 2 tr(W B C^T)`` (S_xx = sum E[x x^T], B = sum (y - d) E[x]^T) over
        C^T C = I. No closed form exists unless W is isotropic (orthogonal Procrustes); the quadratic
        is majorised by its largest curvature L = max(W) lambda_max(S_xx), whose minimiser on the
        orthonormal matrices is the polar factor of ``L C - W (C S_xx - B)``: each sweep lowers f,
        and d (exact given C) follows it. Then the noise as in the general case."""
        em = self.model.emissions
        tot = jnp.sum(w)
        s_xx = jnp.einsum("bt,btij->ij", w, exx)
        s_x = jnp.einsum("bt,bti->i", w, mean)
        s_y = jnp.einsum("bt,btn->n", w, y)
        s_yx = jnp.einsum("bt,btn,bti->ni", w, y, mean)
        s_yy = jnp.einsum("bt,btn->n", w, y**2)
        noise_prec = 1.0 / current.obs_var
        curvature = jnp.max(noise_prec) * jnp.linalg.eigvalsh(s_xx)[-1]
        prior_prec = em.weight_precision

        def offset(C):
            return (s_y - C @ s_x) / (tot + prior_prec)

        def sweep(C, _):
            b = s_yx - offset(C)[:, None] * s_x[None, :]
            half_gradient = noise_prec[:, None] * (C @ s_xx - b)
            return polar_factor(curvature * C - half_gradient), None

        C, _ = jax.lax.scan(sweep, current.C, None, length=self.orthogonal_sweeps)
        dd = offset(C)
        c_x = C @ s_x
        psi = (
            s_yy
            - 2.0 * jnp.einsum("ni,ni->n", C, s_yx)
            - 2.0 * dd * s_y
            + jnp.einsum("ni,ij,nj->n", C, s_xx, C)
            + 2.0 * dd * c_x
            + (tot + prior_prec) * dd**2
        )
        a0, b0 = em.noise_shape, em.noise_shape * em.noise_var
        prec = (a0 - 1.0 + 0.5 * (1.0 + tot)) / (b0 + 0.5 * psi)
        return C, dd, 1.0 / prec

    @partial(jax.jit, static_argnums=0)
    def _transition_m_step(
        self, params: SLDSParams, pair: jax.Array, xs: jax.Array, u: jax.Array | None
    ) -> SLDSParams:
        tr = self.model.transitions
        if tr.kind == "stationary":
            counts = jnp.sum(pair, axis=(0, 1)) + tr.concentration - 1.0 + tr.stickiness * jnp.eye(pair.shape[-1])
            counts = jnp.maximum(counts, jnp.finfo(counts.dtype).tiny)
            return params._replace(trans_logits=jnp.log(counts / jnp.sum(counts, -1, keepdims=True)))
        k = params.log_init.shape[0]
        total = jnp.maximum(jnp.sum(pair), 1.0)
        num_draws = xs.shape[1]  # xs [B, S, T, D]
        # transition_log_lik with the sufficient statistics of its linear part taken out of the loop:
        # only the normaliser needs every draw and step at each L-BFGS evaluation
        col = jnp.sum(pair, axis=-2)  # [B, T-1, K]
        col_x = jnp.einsum("btk,bstd->kd", col, xs[:, :, :-1]) / num_draws
        col_n = jnp.sum(col, axis=(0, 1))
        counts = jnp.sum(pair, axis=(0, 1))
        col_u = None if u is None else jnp.einsum("btk,btm->km", col, u[:, 1:])
        # every draw and step of the normaliser on one trailing axis, the states leading
        # (:func:`leading_row_normaliser`): [D, N], [K, N], [M, N] with N = B S (T-1)
        rows_shape = (*xs.shape[:2], xs.shape[2] - 1)

        def lead(a):
            """[B or 1, S or 1, T-1, F] -> [F, B S (T-1)]."""
            return jnp.moveaxis(jnp.broadcast_to(a, (*rows_shape, a.shape[-1])), -1, 0).reshape(a.shape[-1], -1)

        x_lead = lead(xs[:, :, :-1])
        row_lead = lead(jnp.sum(pair, axis=-1)[:, None])
        u_lead = None if u is None else lead(u[:, None, 1:])

        def loss(theta):
            log_p, R, r, W = theta
            pp = params._replace(trans_logits=log_p, R=R, r=r, W=W)
            fit = jnp.sum(R * col_x) + jnp.sum(r * col_n)
            if tr.kind == "recurrent":
                fit += jnp.sum(counts * log_p)
            rec = R @ x_lead + r[:, None] + (0.0 if W is None else W @ u_lead)
            fit -= jnp.sum(row_lead * leading_row_normaliser(pp, tr.kind, rec)) / num_draws
            prior = -0.5 * (jnp.sum(R**2) / tr.weight_scale**2 + jnp.sum(r**2) / tr.logit_scale**2)
            if W is not None:
                fit += jnp.sum(W * col_u)
                prior -= 0.5 * jnp.sum(W**2) / tr.weight_scale**2
            if tr.kind == "recurrent":
                prior -= 0.5 * jnp.sum(log_p**2) / tr.logit_scale**2
            # scaled per transition so that L-BFGS's first step has a sensible length
            return -(fit + prior) / total

        theta = (params.trans_logits if tr.kind == "recurrent" else jnp.zeros((k, k)), params.R, params.r, params.W)
        theta = minimize_lbfgs(loss, theta, self.lbfgs_steps).params
        log_p, R, r, W = theta
        return params._replace(trans_logits=log_p, R=R, r=r, W=W)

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
        the step compiles once, in ``update``'s program only (~2 s of XLA compile on the K = 10 benchmark)."""
        key, k_z = flat_random.split(state.rng_key)
        params = state.params
        if not self.model.observed_state:
            mean, cov, cross, logdet, chol = jax.vmap(lambda *a: self._xstep(params, *a))(
                state.x_mean, obs, state.marginals, state.pairwise, valid, u
            )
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
        M-step that both use appear in the program once. XLA does not merge the two copies: on the
        K = 10 benchmark they were 62 of the program's 475 kernels for q(z) alone, and one copy takes
        about a tenth off the program's compile (CPU time, interleaved pairs). The loop covers one
        segmentation restart; with ``init_restarts`` > 1 (vmapped ARHMMs) or ``fixed_params`` this is
        ``init`` then ``update``."""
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

    def _emission_belief(
        self, params: SLDSParams, x0: jax.Array, valid: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, BlockCholesky]:
        """(mean, cov, cross, logdet, chol) of a proper Gaussian q(x) centred on the initial states
        ``x0`` [B, T, D]: independent steps with the emissions' precision C^T S^-1 C (ghost N(0, I)
        at padded steps). The first sweep's Laplace step replaces it; it keeps an initial state a
        belief whose ELBO is a finite bound."""
        d = x0.shape[-1]
        prec = params.C.T @ (params.C / params.obs_var[:, None])
        w = valid[..., None, None]
        eye = jnp.eye(d, dtype=x0.dtype)
        chol_diag = jnp.where(w, jnp.linalg.cholesky(prec), eye)
        cov = jnp.where(w, spd_inverse(prec), eye)
        cross = jnp.zeros((*x0.shape[:2], d, d), x0.dtype)[:, 1:]
        logdet = jnp.sum(valid, axis=1) * jnp.linalg.slogdet(prec)[1]
        return x0, cov, cross, logdet, BlockCholesky(chol_diag, cross)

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
        mean, cov, cross, logdet, chol = self._emission_belief(params, x0, valid)
        return state._replace(x_mean=mean, x_cov=cov, x_cross=cross, x_logdet=logdet, x_chol=chol)

    @property
    def _draws_are_exact(self) -> bool:
        """Whether one "draw", the mean of q(x), stands for q(x): the transitions do not look at x
        (stationary) or x is exact (observed states)."""
        return self.model.observed_state or self.model.transitions.kind == "stationary"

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
            dyn = expected_dynamics_log_lik(params, mean, cov, cross)
            trans = self._trans_terms(params, xs_b, u_b)
            val = expected_potential(marg, pair, params.log_init, trans, jnp.where(v[:, None], dyn, 0.0)) + ent
            if not self.model.observed_state:
                val += jnp.sum(w * expected_emission_log_lik(params, mean, cov, y))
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
        """PCA states -> k-means segmentation of (x_t, x_t - x_{t-1}) -> ARHMM EM on the PCA states
        (the same transitions, exact E-step) -> q(x) centred on the PCA states
        (the emissions' precision per step; the first ``update`` begins with the Laplace step).

        The segmentation is the step that lands in local optima (two true states merged into one
        cluster, which EM then never splits), so it is restarted ``init_restarts`` times side by side
        (vmapped) and the restart with the best exact ARHMM objective (log p(x_PCA | θ) + log p(θ),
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
            key_km, key_sweeps, x0, emissions = self._pca_start(rng_key, obs, valid)
            # the same segmentation, vmapped over its k-means seeds
            states = jax.vmap(
                lambda kk: self._arhmm(self._segmentation_start(kk, key_sweeps, x0, emissions, valid), obs, valid, u)
            )(flat_random.split(key_km, self.init_restarts))
            # exact for the observed-state variant (no Monte Carlo): the ARHMM's log joint of the PCA states
            arhmm = SLDSGuide(SLDS(m.num_states, m.latent_dim, transitions=m.transitions, dynamics=m.dynamics,
                                   emissions=None))
            scores = jax.vmap(lambda s: arhmm.elbo(s, x0, valid, u))(states)
            best = jnp.argmax(jnp.where(jnp.isfinite(scores), scores, -jnp.inf))
            state = jax.tree_util.tree_map(lambda a: a[best], states)
        if self._noise_read_from_arhmm:
            state = self._arhmm_noise(state, valid)
        if m.observed_state:
            return state
        mean, cov, cross, logdet, chol = self._emission_belief(state.params, state.x_mean, valid)
        return state._replace(x_mean=mean, x_cov=cov, x_cross=cross, x_logdet=logdet, x_chol=chol)

    def _pca_start(
        self, rng_key: jax.Array, obs: jax.Array, valid: jax.Array
    ) -> tuple[jax.Array, jax.Array, jax.Array, tuple[jax.Array, jax.Array, jax.Array]]:
        """The keys of the k-means seeds and of the sweeps, the PCA states x0 [B, T, D] (the data for
        the observed-state variant, zero at padded steps) and the emissions (C [N, D], d [N], noise
        variances [N]) they imply."""
        m = self.model
        d = m.latent_dim
        key_km, _, key_sweeps = flat_random.split(rng_key, 3)
        w = valid.astype(obs.dtype)
        if m.observed_state:
            x0, C, dd, obs_var = obs, jnp.eye(d), jnp.zeros(d), jnp.ones(d)
        elif m.emissions.kind == "identity":
            x0, C, dd = obs, jnp.eye(d), jnp.zeros(d)
            obs_var = jnp.full(d, m.emissions.noise_var)
        else:
            tot = jnp.sum(w)
            mu = jnp.einsum("bt,btn->n", w, obs) / tot
            centred = (obs - mu) * w[..., None]
            cov_y = jnp.einsum("btn,btm->nm", centred, centred) / tot
            evals, evecs = jnp.linalg.eigh(cov_y)
            C = evecs[:, ::-1][:, :d]
            # sign convention so that the PCA start is deterministic across platforms
            C = C * jnp.sign(C[jnp.argmax(jnp.abs(C), axis=0), jnp.arange(d)])
            x0 = jnp.einsum("btn,nd->btd", obs - mu, C) * w[..., None]
            resid_var = jnp.maximum(jnp.trace(cov_y) - jnp.sum(evals[::-1][:d]), 0.0) / obs.shape[-1]
            obs_var = jnp.full(obs.shape[-1], jnp.maximum(resid_var, 1e-3 * jnp.trace(cov_y) / obs.shape[-1]))
            dd = mu
        return key_km, key_sweeps, x0, (C, dd, obs_var)

    def _start(self, rng_key: jax.Array, obs: jax.Array, valid: jax.Array) -> SLDSState:
        """The state the initialisation's ARHMM starts from (one segmentation restart, seeded as the
        first of ``init``'s restart seeds)."""
        key_km, key_sweeps, x0, emissions = self._pca_start(rng_key, obs, valid)
        return self._segmentation_start(flat_random.split(key_km, 1)[0], key_sweeps, x0, emissions, valid)

    def _segmentation_start(
        self,
        key_km: jax.Array,
        key_sweeps: jax.Array,
        x0: jax.Array,
        emissions: tuple[jax.Array, jax.Array, jax.Array],
        valid: jax.Array,
    ) -> SLDSState:
        """The ARHMM's start on the PCA states ``x0`` [B, T, D]: q(z) a k-means segmentation of
        (x_t, x_t - x_{t-1}) (segments of similar affine dynamics), q(x) a point mass on x0. The first
        ARHMM iteration is then the hard segmentation's M-step. ``emissions`` (C, d, noise variances)
        and the sweeps' key ``key_sweeps`` are already the state's: the ARHMM reads neither."""
        k, d = self.model.num_states, self.model.latent_dim
        w = valid.astype(x0.dtype)
        vel = jnp.concatenate([jnp.zeros_like(x0[:, :1]), x0[:, 1:] - x0[:, :-1]], axis=1)
        feats = jnp.concatenate([x0, vel], axis=-1).reshape(-1, 2 * d)
        fmask = valid.reshape(-1)
        scale = jnp.sqrt(jnp.sum(fmask[:, None] * feats**2, 0) / jnp.sum(fmask)) + 1e-12
        _, labels = kmeans(key_km, feats / scale, k, fmask, self.init_kmeans_iters)
        marg = jax.nn.one_hot(labels.reshape(valid.shape), k, dtype=x0.dtype) * w[..., None]
        pair = marg[:, :-1, :, None] * marg[:, 1:, None, :]
        b_, t_ = valid.shape
        C, dd, obs_var = emissions
        p0 = SLDSParams(
            log_init=jnp.full(k, -jnp.log(k)),
            trans_logits=jnp.zeros((k, k)),
            R=jnp.zeros((k, d)),
            r=jnp.zeros(k),
            init_mean=jnp.zeros((k, d)),
            init_cov=jnp.broadcast_to(jnp.eye(d), (k, d, d)),
            A=jnp.broadcast_to(jnp.eye(d), (k, d, d)),
            b=jnp.zeros((k, d)),
            Q=jnp.broadcast_to(jnp.eye(d), (k, d, d)),
            C=C,
            d=dd,
            obs_var=obs_var,
            W=jnp.zeros((k, self.model.transitions.input_dim)) if self.model.transitions.input_dim else None,
        )
        # The ARHMM's EM steps are the sweep's own q(z) and parameter steps (:meth:`_em_iteration`) at a
        # q(x) that is a point mass on the PCA states, in the sweep's shapes; the zero covariances are
        # hidden from XLA's constant folding, so that the kernels are the sweep's.
        zeros_cov = jax.lax.optimization_barrier(jnp.zeros((b_, t_, d, d), x0.dtype))
        eye_chol = BlockCholesky(zeros_cov + jnp.eye(d, dtype=x0.dtype), zeros_cov[:, 1:])
        zeros_b = jnp.zeros(b_, x0.dtype)
        return SLDSState(p0, x0, zeros_cov, zeros_cov[:, 1:], zeros_b, eye_chol, marg, pair, zeros_b, key_sweeps)

    def _arhmm(self, state: SLDSState, obs: jax.Array, valid: jax.Array, u: jax.Array | None) -> SLDSState:
        """``init_arhmm_iters`` exact EM iterations of the ARHMM from :meth:`_segmentation_start`:
        the M-step, then (E, M) ``init_arhmm_iters`` times, as one loop of (E unless first, M), so the
        M-step with its L-BFGS is compiled once, not twice (~1 s of compile)."""
        return jax.lax.fori_loop(
            0,
            self.init_arhmm_iters + 1,
            lambda i, s: self._em_iteration(s, obs, valid, u, e_step=i > 0, laplace=False),
            state,
        )

    @property
    def _noise_read_from_arhmm(self) -> bool:
        """Whether the emission noise is read from the ARHMM's residuals (:func:`_noise_from_residual_lag`):
        for latent states seen through PCA, not for observed states or identity emissions."""
        return not self.model.observed_state and self.model.emissions.kind != "identity"

    def _arhmm_noise(self, state: SLDSState, valid: jax.Array) -> SLDSState:
        """The state with the emission noise raised to the moment estimate from the fitted ARHMM."""
        p = state.params
        obs_var = jnp.maximum(p.obs_var, _noise_from_residual_lag(p, state.marginals, state.x_mean, valid, p.C))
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


class GaussianChain(dist.Distribution):
    """Gaussian Markov chains with block-tridiagonal precision J = L L^T, one per sequence: mean
    [B, T, D] and factor ``chol`` (:class:`BlockCholesky` with a leading [B]). Values are [B, T, D], or
    [T, B, D] with ``time_first`` (the layout of a scanned numpyro site). One event: the whole batch."""

    arg_constraints: ClassVar[dict] = {}
    support = dist.constraints.real

    def __init__(self, mean: jax.Array, chol: BlockCholesky, time_first: bool = False):
        # stored as ``loc``: numpyro's Distribution.mean is a read-only property
        self.loc, self.chol, self.time_first = mean, chol, time_first
        shape = (mean.shape[1], mean.shape[0], mean.shape[2]) if time_first else mean.shape
        super().__init__(batch_shape=(), event_shape=shape)

    @property
    def mean(self) -> jax.Array:
        """The mean path in the value layout ([B, T, D], or [T, B, D] with ``time_first``)."""
        return jnp.swapaxes(self.loc, 0, 1) if self.time_first else self.loc

    def sample(self, key, sample_shape=()):
        """Draws ``[*sample_shape, *event_shape]`` (every sequence's whole path), by block-tridiagonal
        back-substitution (:func:`~navsds.inference.lds.batch_sample`)."""
        n = int(jnp.prod(jnp.array(sample_shape))) if sample_shape else 1
        draws = batch_sample(key, self.chol, self.loc, n)  # [B, n, T, D]
        draws = jnp.moveaxis(draws, 1, 0)
        if self.time_first:
            draws = jnp.swapaxes(draws, 1, 2)
        return draws.reshape(*sample_shape, *self.event_shape)

    def log_prob(self, value):
        """log N(value | mean, J^-1) summed over the batch: one event, so a scalar per sample."""
        v = jnp.swapaxes(value, -3, -2) if self.time_first else value
        resid = v - self.loc
        # ||L^T (x - m)||^2 block by block: L_t^T r_t + L_{t+1,t}^T r_{t+1}
        lt_r = jnp.einsum("...btji,...btj->...bti", self.chol.diag, resid)
        lt_r = lt_r.at[..., :-1, :].add(jnp.einsum("...btji,...btj->...bti", self.chol.lower, resid[..., 1:, :]))
        logdet = jax.vmap(block_logdet)(self.chol)
        n = self.loc.size
        return -0.5 * jnp.sum(lt_r**2, axis=(-3, -2, -1)) + 0.5 * jnp.sum(logdet) - 0.5 * n * LOG_2PI


def observed_log_likelihood(
    model: SLDS, params: SLDSParams, x: jax.Array, mask: jax.Array | None = None, inputs: jax.Array | None = None
) -> jax.Array:
    """[B] exact log p(x | params) of the observed-state variant (recurrent ARHMM), z summed out by
    the forward algorithm; ``x`` [B, T, D], ``mask`` [B, T], ``inputs`` [B, T, M] (input-driven
    transitions only)."""
    valid = _mask(x, mask)
    kind = model.transitions.kind
    u = _clean_inputs(inputs, valid)

    def one(xb, v, ub):
        lik = jnp.where(v[:, None], dynamics_log_lik(params, xb), 0.0)
        return forward_filter(params.log_init, transition_log_probs(params, kind, xb, ub), lik, v)[0]

    return jax.vmap(one)(x, valid, u)


def draw_posterior_states(rng_key: jax.Array, guide: SLDSGuide, state: SLDSState) -> jax.Array:
    """[B, S, T, D] draws of q(x) (S = ``guide.num_samples``), e.g. for posterior predictive checks."""
    return batch_sample(rng_key, state.x_chol, state.x_mean, guide.num_samples)


__all__ = [
    "GaussianChain",
    "SLDSGuide",
    "SLDSState",
    "draw_posterior_states",
    "expected_dynamics_log_lik",
    "expected_emission_log_lik",
    "observed_log_likelihood",
]
