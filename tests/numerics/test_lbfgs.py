"""L-BFGS with a backtracking line search: the minimiser of the rSLDS recurrence M-step."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import scipy.optimize

from navsds.numerics.lbfgs import minimize_lbfgs


def logistic_problem(seed=0, n=400, d=5):
    """A convex loss (L2-regularised logistic regression) with its parameters in a dict."""
    rng = np.random.default_rng(seed)
    x = jnp.asarray(rng.normal(size=(n, d)))
    w_true = rng.normal(size=d)
    y = jnp.asarray((rng.random(n) < 1.0 / (1.0 + np.exp(-np.asarray(x) @ w_true))).astype(float))

    def loss(p):
        logits = x @ p["w"] + p["b"]
        return jnp.mean(jnp.logaddexp(0.0, logits) - y * logits) + 0.01 * jnp.sum(p["w"] ** 2)

    return loss, {"w": jnp.zeros(d), "b": jnp.zeros(())}


def test_a_strongly_convex_quadratic_reaches_its_exact_minimiser():
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.normal(size=(12, 12)))
    a = jnp.asarray(q @ np.diag(np.linspace(1.0, 30.0, 12)) @ q.T)
    centre = jnp.asarray(rng.normal(size=12))
    result = jax.jit(lambda x: minimize_lbfgs(lambda v: 0.5 * (v - centre) @ a @ (v - centre), x, 80))(jnp.zeros(12))
    np.testing.assert_allclose(result.params, centre, atol=1e-8)
    assert float(result.value) < 1e-14


def test_agrees_with_scipy_on_a_convex_loss_and_keeps_the_pytree():
    loss, init = logistic_problem()
    result = jax.jit(lambda p: minimize_lbfgs(loss, p, 50))(init)
    assert set(result.params) == {"w", "b"} and result.params["b"].shape == ()

    def flat_loss(v):
        return loss({"w": v[:-1], "b": v[-1]})

    ref = scipy.optimize.minimize(
        lambda v: float(flat_loss(jnp.asarray(v))),
        np.zeros(6),
        jac=lambda v: np.asarray(jax.grad(flat_loss)(jnp.asarray(v))),
        method="L-BFGS-B",
        options={"gtol": 1e-12, "ftol": 1e-15},
    )
    np.testing.assert_allclose(np.r_[result.params["w"], result.params["b"]], ref.x, atol=1e-6)
    np.testing.assert_allclose(result.value, ref.fun, rtol=1e-12)


def test_every_accepted_step_lowers_the_loss():
    loss, init = logistic_problem(seed=2)
    values = [float(minimize_lbfgs(loss, init, n).value) for n in range(1, 9)]
    assert all(b < a for a, b in itertools.pairwise(values))
    np.testing.assert_allclose(values[0], float(loss(minimize_lbfgs(loss, init, 1).params)), rtol=1e-12)


def test_matches_optax_lbfgs_step_for_step_on_a_convex_loss():
    # the same rule as optax.lbfgs with its backtracking line search (the M-step's former optimiser)
    loss, init = logistic_problem(seed=3)
    opt = optax.lbfgs(linesearch=optax.scale_by_backtracking_linesearch(max_backtracking_steps=8, store_grad=True))
    value_and_grad = optax.value_and_grad_from_state(loss)
    params, state = init, opt.init(init)
    for steps in range(1, 6):
        value, grad = value_and_grad(params, state=state)
        updates, state = opt.update(grad, state, params, value=value, grad=grad, value_fn=loss)
        params = optax.apply_updates(params, updates)
        ours = minimize_lbfgs(loss, init, steps)
        np.testing.assert_allclose(ours.params["w"], params["w"], rtol=1e-6, atol=1e-9)


def test_takes_no_step_uphill_and_stops_when_the_line_search_fails():
    # a loss whose gradient points the wrong way: no step can satisfy the Armijo condition
    def misleading(v):
        return jax.lax.stop_gradient(jnp.sum(v**2)) - jnp.sum(v)

    result = minimize_lbfgs(misleading, jnp.ones(3), 5, max_backtracks=4)
    assert int(result.num_steps) == 0 and int(result.num_evaluations) == 6  # the start + 5 trials
    np.testing.assert_array_equal(result.params, jnp.ones(3))


def test_rosenbrock_from_the_classic_start():
    result = minimize_lbfgs(lambda v: (1 - v[0]) ** 2 + 100 * (v[1] - v[0] ** 2) ** 2, jnp.array([-1.2, 1.0]), 100)
    np.testing.assert_allclose(result.params, [1.0, 1.0], atol=1e-6)


def test_zero_steps_return_the_start_unevaluated_gradient_free():
    loss, init = logistic_problem()
    result = minimize_lbfgs(loss, init, 0)
    assert result.params is init and int(result.num_evaluations) == 0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"num_steps": -1}, "num_steps"),
        ({"num_steps": 2.0}, "num_steps"),
        ({"num_steps": 3, "memory_size": 0}, "memory_size"),
        ({"num_steps": 3, "shrink": 1.0}, "shrink"),
        ({"num_steps": 3, "grow": 0.5}, "grow"),
    ],
)
def test_bad_options_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        minimize_lbfgs(lambda v: jnp.sum(v**2), jnp.ones(2), **kwargs)
