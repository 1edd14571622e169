"""The CAVI engine: coordinate-ascent variational inference with hand-written guides, with the
calling convention of :class:`numpyro.infer.SVI`.

A CAVI guide (see :class:`CAVIGuide`) offers

- ``init(rng_key, *args, **kwargs) -> state``: an initial variational state (a pytree);
- ``update(state, *args, **kwargs) -> state``: one closed-form sweep over all coordinates;
- ``elbo(state, *args, **kwargs) -> scalar``: the exact ELBO of the state;
- ``bind(state)``: a numpyro guide (a callable with the model's signature) that samples from the
  state's variational distribution, so numpyro's ``Trace_ELBO`` / ``TraceEnum_ELBO`` can score it
  exactly as they score an SVI guide.

``CAVI(model, guide).run(rng_key, num_steps, *args)`` returns the final state and the loss (-ELBO)
after every sweep, like ``SVI.run``. Sweeps are ``jax.jit``-compiled; without a progress bar the
whole run is one ``lax.scan``. ``num_restarts`` runs several initialisations side by side (vmapped)
and keeps the one with the best final ELBO.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
from numpyro.infer import Trace_ELBO
from tqdm.auto import tqdm

log = logging.getLogger(__name__)


class CAVIGuide(Protocol):
    """What :class:`CAVI` needs of a hand-written guide: ``init``, ``update``, ``elbo`` and ``bind``
    (see the module docstring)."""

    def init(self, rng_key: jax.Array, *args: Any, **kwargs: Any) -> Any: ...

    def update(self, state: Any, *args: Any, **kwargs: Any) -> Any: ...

    def elbo(self, state: Any, *args: Any, **kwargs: Any) -> jax.Array: ...

    def bind(self, state: Any) -> Callable[..., Any]: ...


# A guide may also offer ``check_input(*args, **kwargs)``: host-side validation (NaN, shapes, sizes)
# that CAVI.run calls before compiling, so bad input fails with a clear error instead of a NaN.


class CAVIRunResult(NamedTuple):
    """Result of :meth:`CAVI.run`.

    Attributes:
        state: the final variational state (of the best restart).
        losses: [num_steps] -ELBO after each sweep (of the best restart).
        all_losses: [num_restarts, num_steps] -ELBO of every restart.
        best: index of the kept restart.
        interrupted: True when the run was stopped by Ctrl-C; ``state`` is then the last complete sweep.
    """

    state: Any
    losses: jax.Array
    all_losses: jax.Array
    best: int
    interrupted: bool = False


class CAVI:
    """Coordinate-ascent VI of ``model`` with the hand-written ``guide``."""

    def __init__(self, model: Callable[..., Any], guide: CAVIGuide) -> None:
        self.model = model
        self.guide = guide
        # Compiled once per CAVI object (and per input shape), not per run: the data travel as
        # arguments rather than being closed over, so repeated runs reuse the compilation.
        self._init_many = jax.jit(jax.vmap(self._init_one, in_axes=(0, None, None)))
        self._step_many = jax.jit(jax.vmap(self._sweep, in_axes=(0, None, None)))
        self._scan_many = jax.jit(self._scan, static_argnames=("num_steps",))
        # one restart runs unbatched: the same computation, without the batching rules of every
        # loop (on the rSLDS benchmark a vmap over one restart cost seconds of tracing and compiling)
        self._init_single = jax.jit(self._init_one)
        self._step_single = jax.jit(self._sweep)
        self._scan_single = jax.jit(self._scan_one, static_argnames=("num_steps",))

    def _init_one(self, key: jax.Array, args: tuple, kwargs: dict) -> Any:
        return self.guide.init(key, *args, **kwargs)

    def _sweep(self, state: Any, args: tuple, kwargs: dict) -> tuple[Any, jax.Array]:
        return self.update(state, *args, **kwargs)

    def _scan_one(self, state: Any, args: tuple, kwargs: dict, num_steps: int) -> tuple[Any, jax.Array]:
        """``num_steps`` sweeps of one state: (final state, [num_steps] losses)."""
        return jax.lax.scan(lambda s, _: self._sweep(s, args, kwargs), state, None, length=num_steps)

    def _scan(self, states: Any, args: tuple, kwargs: dict, num_steps: int) -> tuple[Any, jax.Array]:
        """:meth:`_scan_one` of every restart: ([R] final states, [R, num_steps] losses)."""
        return jax.vmap(lambda s: self._scan_one(s, args, kwargs, num_steps))(states)

    def init(self, rng_key: jax.Array, *args: Any, **kwargs: Any) -> Any:
        return self.guide.init(rng_key, *args, **kwargs)

    def update(self, state: Any, *args: Any, **kwargs: Any) -> tuple[Any, jax.Array]:
        """One sweep; returns the new state and its loss (-ELBO), as ``SVI.update`` does. A guide
        that offers ``sweep(state, *args) -> (state, loss)`` computes both in one pass."""
        sweep = getattr(self.guide, "sweep", None)
        if sweep is not None:
            return sweep(state, *args, **kwargs)
        state = self.guide.update(state, *args, **kwargs)
        return state, -self.guide.elbo(state, *args, **kwargs)

    def evaluate(self, state: Any, *args: Any, **kwargs: Any) -> jax.Array:
        """The loss (-ELBO) of ``state``."""
        return -self.guide.elbo(state, *args, **kwargs)

    def monte_carlo_loss(
        self, rng_key: jax.Array, state: Any, *args: Any, num_particles: int = 1000, **kwargs: Any
    ) -> jax.Array:
        """numpyro's Monte-Carlo estimate of the same loss, with the bound guide (a check of ``elbo``)."""
        elbo = Trace_ELBO(num_particles=num_particles, vectorize_particles=True)
        return elbo.loss(rng_key, {}, self.model, self.guide.bind(state), *args, **kwargs)

    def run(
        self,
        rng_key: jax.Array,
        num_steps: int,
        *args: Any,
        num_restarts: int = 1,
        progress_bar: bool = True,
        init_state: Any = None,
        **kwargs: Any,
    ) -> CAVIRunResult:
        """Run ``num_steps`` sweeps from ``num_restarts`` initialisations (seeded by ``rng_key``).

        With ``progress_bar`` the sweeps run one compiled step at a time under a tqdm bar and a
        Ctrl-C returns the last complete state instead of losing the run; without it the run is a
        single compiled ``lax.scan``. ``init_state`` (one state) skips initialisation. ``args`` and
        ``kwargs`` are the model's data: arrays (or None), traced, so a second run on data of the
        same shapes reuses the compiled sweep.
        """
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        if num_restarts < 1:
            raise ValueError(f"num_restarts must be >= 1, got {num_restarts}")
        check = getattr(self.guide, "check_input", None)
        if check is not None:
            check(*args, **kwargs)
        keys = jax.random.split(rng_key, num_restarts)
        single = num_restarts == 1
        if single:
            # unbatched (see __init__); a leading restart axis of one is added for the common code
            init, step, scan = self._init_single, self._step_single, self._scan_single
            with_restart_axis = lambda tree: jax.tree_util.tree_map(lambda x: x[None], tree)  # noqa: E731
        else:
            init, step, scan = self._init_many, self._step_many, self._scan_many
            with_restart_axis = lambda tree: tree  # noqa: E731
        if init_state is not None:
            states = init_state
            if not single:
                states = jax.tree_util.tree_map(lambda x: jnp.stack([x] * num_restarts), init_state)
        else:
            states = init(keys[0] if single else keys, args, kwargs)
        interrupted = False
        if progress_bar:
            losses = []
            bar = tqdm(range(num_steps), desc="CAVI", unit="sweep")
            try:
                for _ in bar:
                    states, loss = step(states, args, kwargs)
                    losses.append(with_restart_axis(loss))
                    bar.set_postfix(loss=f"{float(jnp.min(loss)):.4g}", refresh=False)
            except KeyboardInterrupt:
                interrupted = True
                log.warning("CAVI interrupted after %d of %d sweeps; returning the last state", len(losses), num_steps)
            finally:
                bar.close()
            if not losses:
                raise KeyboardInterrupt
            all_losses = jnp.stack(losses, axis=1)
        else:
            states, all_losses = scan(states, args, kwargs, num_steps=num_steps)
            all_losses = with_restart_axis(all_losses)
        states = with_restart_axis(states)
        final = jnp.where(jnp.isfinite(all_losses[:, -1]), all_losses[:, -1], jnp.inf)
        best = int(jnp.argmin(final))
        state = jax.tree_util.tree_map(lambda x: x[best], states)
        return CAVIRunResult(state, all_losses[best], all_losses, best, interrupted)
