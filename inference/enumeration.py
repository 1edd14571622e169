"""Summing a model's enumerated discrete sites out exactly (numpyro's funsor enumeration): the log
joint of the continuous sites, and the collapsed model that SVI can fit where ``TraceEnum_ELBO``
cannot (docs: :doc:`/inference`, "Where TraceEnum_ELBO does not apply")."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import numpyro.distributions as dist
from numpyro import handlers
from numpyro.contrib.funsor import config_enumerate, enum
from numpyro.contrib.funsor import log_density as enum_log_density
from numpyro.contrib.funsor.enum_messenger import plate as _funsor_plate
from numpyro.primitives import _PYRO_STACK, CondIndepStackFrame, Messenger, factor, plate, sample

from navsds.inference.latent_sites import latent_site_shapes


class _UnscopedPlates(Messenger):
    """Strips ``handlers.scope`` prefixes from the plate frames of every site: funsor knows a plate
    dimension by the plate's own name, the frame after ``scope`` by the prefixed one, and a log
    density whose plates do not match is never contracted to a scalar.

    Each frame gets the name of the active plate at its dim, not its name cut at the last "/": a
    plate may be named with a "/" itself (a name written by hand, outside any ``scope``), and cutting
    that breaks the match it is meant to restore. (Sub-models that nest under
    :func:`~navsds.models.submodel.submodel_scope` leave their plates unrenamed and need none of this.)"""

    def process_message(self, msg: dict) -> None:
        if msg.get("cond_indep_stack"):
            own = {h.dim: h.name for h in _PYRO_STACK if isinstance(h, plate | _funsor_plate)}
            msg["cond_indep_stack"] = [
                CondIndepStackFrame(own.get(f.dim, f.name.rsplit("/", 1)[-1]), f.dim, f.size)
                for f in msg["cond_indep_stack"]
            ]


def unscoped_plates(model: Callable[..., Any]) -> Callable[..., Any]:
    """``model`` with scope prefixes stripped from its plate frames, for numpyro's funsor-based
    enumeration (NUTS, :func:`enumerated_log_joint`); its site names keep their prefixes."""
    return _UnscopedPlates(model)


def enumerated_log_joint(
    model: Callable[..., Any], max_plate_nesting: int = 1
) -> Callable[[Mapping[str, jax.Array], tuple], jax.Array]:
    """A function ``(values, args) -> log p(data, θ)`` with the model's enumerated sites summed out
    exactly (funsor); ``values`` holds every continuous latent site (constrained), ``args`` the
    model's arguments. A model without enumerated sites gets the plain log density."""

    def log_joint(values: Mapping[str, jax.Array], args: tuple) -> jax.Array:
        enumerated = enum(config_enumerate(unscoped_plates(model)), first_available_dim=-max_plate_nesting - 1)
        # block: the inner run must not reach handlers outside (an SVI trace would see every site twice)
        with handlers.block():
            return enum_log_density(enumerated, args, {}, dict(values))[0]

    # jitted: funsor run eagerly (an autoguide's set-up run of a collapsed model) would compile op by
    # op, hundreds of small XLA compilations; inside another jit this one is inlined
    return jax.jit(log_joint)


def collapsed_model(
    model: Callable[..., Any], args: tuple, discrete: Sequence[str], max_plate_nesting: int = 1
) -> Callable[..., Any]:
    """``model`` with its discrete sites summed out: each continuous latent site becomes an improper
    site with the original support and shape, and one factor ``log_joint`` adds log p(data, θ)
    (:func:`enumerated_log_joint`). Its log joint is that of ``model`` marginalised over the
    discrete sites, so ``Trace_ELBO`` of a guide over the continuous sites equals what
    ``TraceEnum_ELBO`` computes on ``model``, for the guides and plate shapes TraceEnum_ELBO cannot
    take (AutoContinuous guides, numpyro #1713; a plate of size 1, numpyro #1448).

    Args:
        model: a numpyro model whose ``discrete`` sites are enumerable.
        args: the model's arguments (the shapes of its sites are read from one abstract run).
        discrete: the names of the enumerated sites.
    """
    sites = latent_site_shapes(model, args, discrete)
    log_joint = enumerated_log_joint(model, max_plate_nesting)

    def collapsed(*model_args: Any) -> None:
        values = {
            name: sample(name, dist.ImproperUniform(support, (), shape)) for name, (support, shape) in sites.items()
        }
        factor("log_joint", log_joint(values, model_args))

    return collapsed
