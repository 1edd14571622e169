"""Concrete arrays against tracers (navsds.numerics.tracing): value checks run on concrete input and
are skipped under jit, for arrays and pytrees alike."""

import jax
import jax.numpy as jnp
import numpy as np

from navsds.numerics.tracing import is_concrete


def test_concrete_outside_a_trace_and_not_inside_one():
    assert is_concrete(jnp.ones(2), np.zeros(3), None, {"a": (jnp.ones(1), 2.0)})
    seen = []

    @jax.jit
    def f(x, y):
        seen.append((is_concrete(x), is_concrete(y), is_concrete({"x": x}, y), is_concrete(np.ones(1))))
        return x

    f(jnp.ones(2), jnp.zeros(2))
    assert seen == [(False, False, False, True)]
