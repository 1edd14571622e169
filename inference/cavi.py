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
after every sweep, like ``SVI.run``. A run is one ``jax.jit``-compiled program, initialisation
included: stepped one sweep per call under a progress bar (the first call also initialises), or,
without one, a single ``lax.scan``. ``num_restarts`` runs several initialisations side by side
(vmapped) and keeps the one with the best final ELBO.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np
from numpyro.infer import Trace_ELBO
from tqdm.auto import tqdm

from navsds.numerics import flat_random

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
# And ``start_and_sweep(state, first, rng_key, *args, **kwargs) -> (state, loss)``: one sweep of
# ``state`` or, when ``first`` (a traced bool), of ``init(rng_key, ...)``, with the loss after it;
# CAVI.run's compiled step then calls it instead of ``init`` in a ``lax.cond`` followed by the sweep.


def _placeholder(shape: jax.ShapeDtypeStruct) -> Any:
    """Zeros of ``shape``, made on the host: an eager ``jnp.zeros`` compiles a program per shape."""
    if jax.dtypes.issubdtype(shape.dtype, jax.dtypes.extended):  # typed PRNG keys have no numpy dtype
        return jnp.zeros(shape.shape, shape.dtype)
    return np.zeros(shape.shape, shape.dtype)


def _first_key(rng_key: jax.Array) -> jax.Array:
    """The key of a run's single restart, ``split(rng_key, 1)[0]``: split inside the compiled program,
    where an eager split would compile a program of its own."""
    return flat_random.split(rng_key, 1)[0]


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
        # A run compiles one program, the initialisation and the sweeps together
        # (:meth:`_start_and_sweep`, :meth:`_init_and_scan`, both the same step): XLA compiles some
        # kernels that appear twice in one program once, never across programs, and an
        # initialisation shares many kernels with the sweep (on the rSLDS benchmark one program held
        # ~25 % fewer distinct kernels than init, sweep and ELBO compiled apart). A whole computation
        # called twice is still compiled twice; a guide's ``start_and_sweep`` can call it once.
        self._step_many = jax.jit(jax.vmap(self._start_and_sweep, in_axes=(0, None, 0, None, None)))
        self._scan_many = jax.jit(self._scan, static_argnames=("num_steps",))
        self._init_scan_many = jax.jit(self._init_and_scan_many, static_argnames=("num_steps",))
        # one restart runs unbatched: the same computation, without the batching rules of every
        # loop (on the rSLDS benchmark a vmap over one restart cost seconds of tracing and compiling)
        self._init_single = jax.jit(self._init_one)
        self._init_single_from_run_key = jax.jit(self._init_from_run_key)
        self._step_single = jax.jit(self._start_and_sweep_from_run_key)
        self._scan_single = jax.jit(self._scan_one, static_argnames=("num_steps",))
        self._init_scan_single = jax.jit(self._init_and_scan_from_run_key, static_argnames=("num_steps",))
        # host-side helpers, one small program each for the whole state (an eager op per leaf would
        # compile one per leaf shape)
        self._add_restart_axis = jax.jit(self._with_restart_axis)
        self._select_restart = jax.jit(self._take_restart)

    def _init_one(self, key: jax.Array, args: tuple, kwargs: dict) -> Any:
        return self.guide.init(key, *args, **kwargs)

    def _sweep(self, state: Any, args: tuple, kwargs: dict) -> tuple[Any, jax.Array]:
        return self.update(state, *args, **kwargs)

    def _start_and_sweep(
        self, state: Any, first: jax.Array, key: jax.Array, args: tuple, kwargs: dict
    ) -> tuple[Any, jax.Array]:
        """One sweep of ``state`` or, when ``first``, of the initial state from ``key``: the
        initialisation is compiled into the sweep's program and runs at the first call only. A guide
        that offers ``start_and_sweep`` does both itself (e.g. sharing code between the two)."""
        start_and_sweep = getattr(self.guide, "start_and_sweep", None)
        if start_and_sweep is not None:
            return start_and_sweep(state, first, key, *args, **kwargs)
        state = jax.lax.cond(first, lambda: self._init_single(key, args, kwargs), lambda: state)
        return self._sweep(state, args, kwargs)

    def _init_from_run_key(self, run_key: jax.Array, args: tuple, kwargs: dict) -> Any:
        return self._init_one(_first_key(run_key), args, kwargs)

    def _start_and_sweep_from_run_key(
        self, state: Any, first: jax.Array, run_key: jax.Array, args: tuple, kwargs: dict
    ) -> tuple[Any, jax.Array]:
        """:meth:`_start_and_sweep` of a run's single restart, its key split from ``run_key`` here."""
        return self._start_and_sweep(state, first, _first_key(run_key), args, kwargs)

    def _init_and_scan_from_run_key(
        self, run_key: jax.Array, args: tuple, kwargs: dict, num_steps: int
    ) -> tuple[Any, jax.Array]:
        return self._init_and_scan(_first_key(run_key), args, kwargs, num_steps)

    @staticmethod
    def _with_restart_axis(tree: Any) -> Any:
        return jax.tree_util.tree_map(lambda x: x[None], tree)

    @staticmethod
    def _take_restart(tree: Any, index: jax.Array) -> Any:
        return jax.tree_util.tree_map(lambda x: x[index], tree)

    def _scan_one(self, state: Any, args: tuple, kwargs: dict, num_steps: int) -> tuple[Any, jax.Array]:
        """``num_steps`` sweeps of one state: (final state, [num_steps] losses)."""
        return jax.lax.scan(lambda s, _: self._sweep(s, args, kwargs), state, None, length=num_steps)

    def _init_and_scan(self, key: jax.Array, args: tuple, kwargs: dict, num_steps: int) -> tuple[Any, jax.Array]:
        """The initialisation from ``key``, then ``num_steps`` sweeps, in one program: a scan of
        :meth:`_start_and_sweep` (the stepped run's own step, which initialises at the first sweep),
        so that the initialisation and the sweep appear in the program once each."""
        shapes = jax.eval_shape(self._init_single, key, args, kwargs)
        placeholder = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        return jax.lax.scan(
            lambda s, i: self._start_and_sweep(s, i == 0, key, args, kwargs), placeholder, jnp.arange(num_steps)
        )

    def _init_and_scan_many(self, keys: jax.Array, args: tuple, kwargs: dict, num_steps: int) -> tuple[Any, jax.Array]:
        """:meth:`_init_and_scan` of every restart key: ([R] final states, [R, num_steps] losses)."""
        return jax.vmap(lambda k: self._init_and_scan(k, args, kwargs, num_steps))(keys)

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
        """numpyro's Monte-Carlo estimate of the same loss, with the bound guide (a check of ``elbo``).
        ``args`` and ``kwargs`` are the model's data, arrays (or None), as in :meth:`run`."""
        elbo = Trace_ELBO(num_particles=num_particles, vectorize_particles=True)

        # one compiled program: run eagerly, every operation of the vectorised particles compiles alone
        def loss(key: jax.Array, state: Any, args: tuple, kwargs: dict) -> jax.Array:
            return elbo.loss(key, {}, self.model, self.guide.bind(state), *args, **kwargs)

        return jax.jit(loss)(rng_key, state, args, kwargs)

    def run(
        self,
        rng_key: jax.Array,
        num_steps: int,
        *args: Any,
        num_restarts: int = 1,
        progress_bar: bool = True,
        init_state: Any = None,
        callback: Callable[[int, Any, jax.Array], None] | None = None,
        **kwargs: Any,
    ) -> CAVIRunResult:
        """Run ``num_steps`` sweeps from ``num_restarts`` initialisations (seeded by ``rng_key``).

        With ``progress_bar`` (or a ``callback``) the sweeps run one compiled step at a time, the
        first one preceded by the initialisation in the same program, under a tqdm bar, and a
        Ctrl-C returns the last complete state instead of losing the run; without either the whole
        run, initialisation included, is a single compiled program (a ``lax.scan``). ``callback(i,
        state, loss)`` is called after sweep ``i`` (0-based; the states and losses with their
        restart axis), e.g. to save a checkpoint or time the sweeps. ``init_state`` (one state)
        skips initialisation. ``args`` and ``kwargs`` are the model's data: arrays (or None),
        traced, so a second run on data of the same shapes reuses the compiled program.
        """
        if num_steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {num_steps}")
        if num_restarts < 1:
            raise ValueError(f"num_restarts must be >= 1, got {num_restarts}")
        check = getattr(self.guide, "check_input", None)
        if check is not None:
            check(*args, **kwargs)
        single = num_restarts == 1
        # one restart starts from split(rng_key, 1)[0], split inside its compiled program
        keys = rng_key if single else jax.random.split(rng_key, num_restarts)
        # Host-side work between the compiled calls stays off the device: an eager jnp operation
        # compiles a small program for every new shape (~10-40 ms each on a 2-core host), and a
        # per-leaf expand or index of the state would compile one per leaf.
        if single:
            # unbatched (see __init__); the restart axis of one is added (for the callback) in one
            # compiled program for the whole state
            step, scan, init_scan = self._step_single, self._scan_single, self._init_scan_single
            init = self._init_single_from_run_key
            with_restart_axis = self._add_restart_axis
        else:
            step, scan, init_scan = self._step_many, self._scan_many, self._init_scan_many
            init = jax.vmap(self._init_single, in_axes=(0, None, None))
            with_restart_axis = lambda tree: tree  # noqa: E731
        first = init_state is None
        states = init_state
        if not first and not single:
            states = jax.tree_util.tree_map(lambda x: jnp.stack([x] * num_restarts), init_state)
        interrupted = False
        if progress_bar or callback is not None:
            if first:
                # a placeholder of the state's shapes for the first call, whose program initialises
                # (eval_shape traces the jitted init once: the step's trace reuses it)
                states = jax.tree_util.tree_map(_placeholder, jax.eval_shape(init, keys, args, kwargs))
            losses = []
            bar = tqdm(range(num_steps), desc="CAVI", unit="sweep", disable=not progress_bar)
            try:
                for i in bar:
                    states, loss = step(states, np.asarray(first), keys, args, kwargs)
                    first = False
                    loss = np.asarray(loss).reshape(-1)  # [restarts], on the host
                    losses.append(loss)
                    if callback is not None:
                        callback(i, with_restart_axis(states), jnp.asarray(loss))
                    bar.set_postfix(loss=f"{float(np.min(loss)):.4g}", refresh=False)
            except KeyboardInterrupt:
                interrupted = True
                log.warning("CAVI interrupted after %d of %d sweeps; returning the last state", len(losses), num_steps)
            finally:
                bar.close()
            if not losses:
                raise KeyboardInterrupt
            all_losses = np.stack(losses, axis=1)
        else:
            if first:
                states, all_losses = init_scan(keys, args, kwargs, num_steps=num_steps)
            else:
                states, all_losses = scan(states, args, kwargs, num_steps=num_steps)
            all_losses = np.asarray(all_losses).reshape(num_restarts, num_steps)
        final = np.where(np.isfinite(all_losses[:, -1]), all_losses[:, -1], np.inf)
        best = int(np.argmin(final))
        state = states if single else self._select_restart(states, best)
        return CAVIRunResult(state, jnp.asarray(all_losses[best]), jnp.asarray(all_losses), best, interrupted)
