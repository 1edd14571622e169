"""Whether arrays are concrete values or JAX tracers: input checks that read values (NaN, shapes
against data) run on concrete input and are skipped under ``jit``, where only shapes are known."""

from __future__ import annotations

from typing import Any

import jax


def is_concrete(*trees: Any) -> bool:
    """True when no leaf of ``trees`` (arrays, or pytrees of them; None leaves none) is a JAX tracer."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(trees))
