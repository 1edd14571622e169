"""The scope a sub-model's sample sites nest under, so that two copies can share one program.

``numpyro.handlers.scope`` with plates left out of the renaming: numpyro 0.22's funsor enumeration
(``TraceEnum_ELBO``, ``numpyro.contrib.funsor.log_density``) knows a plate by the plate's own name,
and a scoped frame name no longer matches it (the log density is then not reduced to a scalar).
Plates keep their own names; plates of the same name in one program may differ in size.
"""

from __future__ import annotations

from numpyro import handlers


def submodel_scope(name: str) -> handlers.scope:
    """The handler under which a sub-model called ``name`` emits its sites (``name/site``)."""
    return handlers.scope(prefix=name, divider="/", hide_types=["plate"])
