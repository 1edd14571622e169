"""The Laplace step of q(x) in Laplace-EM for an :class:`~navsds.models.slds.SLDS`: given q(z), damped
Newton steps on the expected log joint E_q(z)[log p(x, y, z)] (concave in x), whose negative Hessian
is block tridiagonal, so each step is a block-tridiagonal Cholesky solve (the shape of a Kalman
smoother); q(x) = N(mode, J^-1). Pure functions of one sequence; the parts give the terms.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from navsds.inference.lds import BlockCholesky, block_cholesky, block_covariances, block_logdet, block_solve
from navsds.models.slds import SLDS
from navsds.models.slds_params import SLDSParams, spd_inverse


def expected_log_joint(
    model: SLDS,
    params: SLDSParams,
    x: jax.Array,
    y: jax.Array,
    marg: jax.Array,
    pair: jax.Array,
    valid: jax.Array,
    u: jax.Array | None,
) -> jax.Array:
    """E_q(z)[log p(x, y, z)] up to terms free of x, for one sequence: x [T, D], y [T, N], q(z_t)
    ``marg`` [T, K] (zero at padded steps), q(z_{t-1}, z_t) ``pair`` [T-1, K, K], ``valid`` [T],
    inputs ``u`` [T, M] or None; a ghost N(0, I) at padded steps."""
    m = model
    w = valid.astype(x.dtype)
    val = jnp.sum(w * m.emissions.log_lik(params, x, y))
    val += jnp.sum(marg * m.dynamics.log_lik(params, x))  # marg is zero at padded steps
    val += m.transitions.log_lik(params, x, pair, u)
    return val - 0.5 * jnp.sum((1.0 - w)[:, None] * x**2)


def precision_blocks(
    model: SLDS,
    params: SLDSParams,
    x: jax.Array,
    marg: jax.Array,
    pair: jax.Array,
    valid: jax.Array,
    u: jax.Array | None,
) -> tuple[jax.Array, jax.Array]:
    """The negative Hessian of :func:`expected_log_joint` in x: (diag [T, D, D], lower [T-1, D, D])."""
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
    if model.transitions.depends_on_state:
        diag = diag.at[:-1].add(model.transitions.curvature(params, x, pair, u))
    return diag, lower


def laplace_step(
    model: SLDS,
    params: SLDSParams,
    x: jax.Array,
    y: jax.Array,
    marg: jax.Array,
    pair: jax.Array,
    valid: jax.Array,
    u: jax.Array | None,
    newton_steps: int = 1,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array, BlockCholesky]:
    """Laplace q(x) for one sequence, ``newton_steps`` Newton steps from ``x`` [T, D] (the last
    mode: warm-started): (mode [T, D], marginal covariances [T, D, D], Cov(x_{t+1}, x_t) [T-1, D, D],
    log det J, the factor of J)."""
    obj = lambda v: expected_log_joint(model, params, v, y, marg, pair, valid, u)  # noqa: E731
    value_and_grad = jax.value_and_grad(obj)

    def newton(x):
        """One damped Newton step: (new x, the factor of the precision at x)."""
        value, grad = value_and_grad(x)
        chol = block_cholesky(*precision_blocks(model, params, x, marg, pair, valid, u))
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
    # from): one factorisation per step serves both, where a fresh one at the new mode would
    # cost another. Warm-started, the last step is small and the two agree to within the Monte
    # Carlo noise of the draws (bench/README.md). With one state and no recurrence the precision
    # does not depend on x, so the Kalman-smoother equality is exact either way.
    chol = None
    for _ in range(newton_steps):
        x, chol = newton(x)
    if chol is None:
        chol = block_cholesky(*precision_blocks(model, params, x, marg, pair, valid, u))
    cov, cross = block_covariances(chol)
    return x, cov, cross, block_logdet(chol), chol


__all__ = ["expected_log_joint", "laplace_step", "precision_blocks"]
