"""L-BFGS minimisation with a backtracking (Armijo) line search, written as one loop with one
evaluation of the loss and its gradient per iteration.

Why not ``optax.lbfgs``: inside a compiled program every distinct fused kernel costs XLA:CPU a compile
of its own, and optax's L-BFGS traces the loss and gradient twice (the step's first point and the line
search) beside its bookkeeping. Here each iteration evaluates the loss once, at a trial point, then
accepts it or shortens the step. For the convex objectives it serves (the recurrence M-step) the
Armijo condition suffices; a curvature pair with ``s.y <= 0`` (possible on a non-convex loss, e.g. a
dynamics part's generic M-step) is skipped, which keeps the inverse-Hessian estimate positive definite.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree


class LBFGSResult(NamedTuple):
    """``params``: the last accepted point (the pytree structure of the start); ``value``: the loss
    there; ``num_steps``: the accepted steps (fewer than asked when a line search failed);
    ``num_evaluations``: loss-and-gradient evaluations, the start included."""

    params: Any
    value: jax.Array
    num_steps: jax.Array
    num_evaluations: jax.Array


class _Carry(NamedTuple):
    x: jax.Array  # [P] the accepted point
    f: jax.Array  # loss at x
    g: jax.Array  # [P] gradient at x
    d: jax.Array  # [P] search direction from x
    gd: jax.Array  # g . d (< 0)
    t: jax.Array  # step length of the next trial point x + t d (0 for the start)
    s_mem: jax.Array  # [m, P] step differences, oldest first
    y_mem: jax.Array  # [m, P] gradient differences, oldest first
    rho: jax.Array  # [m] 1 / (s . y); 0 for an empty slot
    started: jax.Array  # the start has been evaluated
    steps: jax.Array  # accepted steps
    backtracks: jax.Array  # shortenings of the current step
    evaluations: jax.Array
    done: jax.Array


def _inverse_hessian_times(g: jax.Array, s_mem: jax.Array, y_mem: jax.Array, rho: jax.Array) -> jax.Array:
    """[P] the L-BFGS inverse-Hessian estimate times ``g`` by the two-loop recursion. Empty memory
    slots have ``rho = 0`` and drop out; the initial scaling s.y / y.y is the newest pair's (the
    last slot), 1 while the memory is empty."""
    m = rho.shape[0]

    def newest_first(j, carry):
        q, alpha = carry
        i = m - 1 - j
        a = rho[i] * jnp.dot(s_mem[i], q)
        return q - a * y_mem[i], alpha.at[i].set(a)

    q, alpha = jax.lax.fori_loop(0, m, newest_first, (g, jnp.zeros_like(rho)))
    yy = jnp.dot(y_mem[-1], y_mem[-1])
    gamma = jnp.where(rho[-1] > 0, 1.0 / jnp.where(rho[-1] > 0, rho[-1] * yy, 1.0), 1.0)

    def oldest_first(i, r):
        b = rho[i] * jnp.dot(y_mem[i], r)
        return r + (alpha[i] - b) * s_mem[i]

    return jax.lax.fori_loop(0, m, oldest_first, gamma * q)


def minimize_lbfgs(
    loss: Callable[[Any], jax.Array],
    init: Any,
    num_steps: int,
    *,
    memory_size: int = 10,
    max_backtracks: int = 8,
    armijo: float = 1e-4,
    shrink: float = 0.8,
    grow: float = 1.5,
) -> LBFGSResult:
    """Minimise ``loss`` (a pytree of arrays -> scalar) from ``init`` by ``num_steps`` L-BFGS steps.

    Each step is tried along the L-BFGS direction (the steepest descent on the first step, at most
    of unit length) at ``grow`` times the last accepted length, at most 1 (1 on the first step), and
    shortened by ``shrink`` until the loss falls by at least ``armijo`` times the linear prediction
    (the rule of ``optax.scale_by_backtracking_linesearch``, with its defaults); after
    ``max_backtracks`` shortenings without that, the search stops at the last accepted point.
    ``memory_size`` curvature pairs are kept. Jit-able; ``num_steps`` and the options are static.
    The loss should be scaled so that a unit step is sensible (e.g. a mean, not a sum)."""
    for name, value in (("num_steps", num_steps), ("memory_size", memory_size), ("max_backtracks", max_backtracks)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"minimize_lbfgs: {name} must be a non-negative integer, got {value!r}")
    if memory_size == 0:
        raise ValueError("minimize_lbfgs: memory_size must be at least 1")
    if not 0.0 < armijo < 1.0 or not 0.0 < shrink < 1.0:
        raise ValueError(f"minimize_lbfgs: armijo and shrink must lie in (0, 1), got {armijo!r}, {shrink!r}")
    if not grow >= 1.0:
        raise ValueError(f"minimize_lbfgs: grow must be at least 1, got {grow!r}")
    x0, unravel = ravel_pytree(init)
    value_and_grad = jax.value_and_grad(lambda v: loss(unravel(v)))
    if num_steps == 0:
        return LBFGSResult(init, loss(init), jnp.asarray(0), jnp.asarray(0))
    dtype = x0.dtype
    zero, m = jnp.zeros_like(x0), memory_size
    start = _Carry(
        x=x0,
        f=jnp.asarray(jnp.inf, dtype),
        g=zero,
        d=zero,
        gd=jnp.asarray(0.0, dtype),
        t=jnp.asarray(0.0, dtype),
        s_mem=jnp.zeros((m, x0.shape[0]), dtype),
        y_mem=jnp.zeros((m, x0.shape[0]), dtype),
        rho=jnp.zeros(m, dtype),
        started=jnp.asarray(False),
        steps=jnp.asarray(0),
        backtracks=jnp.asarray(0),
        evaluations=jnp.asarray(0),
        done=jnp.asarray(False),
    )

    def body(c: _Carry) -> _Carry:
        trial = c.x + c.t * c.d
        f_new, g_new = value_and_grad(trial)
        sufficient = jnp.isfinite(f_new) & (f_new <= c.f + armijo * c.t * c.gd)
        accept = ~c.started | sufficient
        step_taken = accept & c.started
        s, y = trial - c.x, g_new - c.g
        sy = jnp.dot(s, y)
        # a pair without positive curvature would make the estimate indefinite: skip it
        store = step_taken & (sy > jnp.finfo(dtype).eps * jnp.sqrt(jnp.dot(s, s) * jnp.dot(y, y)))

        def push(mem, new):
            return jnp.where(store, jnp.concatenate([mem[1:], new[None]]), mem)

        s_mem, y_mem = push(c.s_mem, s), push(c.y_mem, y)
        rho = push(c.rho, 1.0 / jnp.where(store, sy, 1.0))
        x = jnp.where(accept, trial, c.x)
        f = jnp.where(accept, f_new, c.f)
        g = jnp.where(accept, g_new, c.g)
        d = -_inverse_hessian_times(g, s_mem, y_mem, rho)
        # the first step, without curvature pairs, at most unit length (as optax's L-BFGS)
        d = d * jnp.where(c.started, 1.0, jnp.minimum(1.0, 1.0 / jnp.sqrt(jnp.dot(g, g))))
        gd = jnp.dot(g, d)
        # rounding can leave the estimate's direction uphill: fall back to steepest descent
        d = jnp.where(gd < 0, d, -g)
        gd = jnp.where(gd < 0, gd, -jnp.dot(g, g))
        steps = c.steps + step_taken.astype(c.steps.dtype)
        backtracks = jnp.where(accept, 0, c.backtracks + 1)
        failed = ~accept & (backtracks > max_backtracks)
        return _Carry(
            x=x,
            f=f,
            g=g,
            d=jnp.where(accept, d, c.d),
            gd=jnp.where(accept, gd, c.gd),
            t=jnp.where(accept, jnp.where(c.started, jnp.minimum(grow * c.t, 1.0), 1.0), c.t * shrink).astype(dtype),
            s_mem=s_mem,
            y_mem=y_mem,
            rho=rho,
            started=jnp.asarray(True),
            steps=steps,
            backtracks=backtracks,
            evaluations=c.evaluations + 1,
            done=failed | (steps >= num_steps),
        )

    out = jax.lax.while_loop(lambda c: ~c.done, body, start)
    return LBFGSResult(unravel(out.x), out.f, out.steps, out.evaluations)
