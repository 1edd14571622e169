"""Fitting one model with one algorithm for the comparison: CAVI / MAP-EM sweeps and SVI steps in
compiled chunks (the clock read between chunks only), NUTS with its compile time apart. Each fitter
fills the row's record (times, iterations, losses) and returns what the scoring needs."""

from __future__ import annotations

import math
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import numpy as np
import optax
from numpyro import handlers
from numpyro.infer import SVI, Trace_ELBO, TraceEnum_ELBO

from navsds.evaluation.compare.registry import AlgorithmSpec, ModelSpec
from navsds.evaluation.compare.results import AlgorithmResult
from navsds.inference.cavi import CAVI
from navsds.inference.enumeration import collapsed_model
from navsds.inference.latent_sites import prior_medians
from navsds.inference.mcmc import ChainDraws, run_nuts
from navsds.inference.svi import auto_guide


@dataclass(frozen=True)
class FitSettings:
    """The run's iteration counts and sampler settings (see
    :func:`~navsds.evaluation.compare.runner.run_comparison` for each)."""

    cavi_steps: int = 100
    svi_steps: int = 2000
    num_checkpoints: int = 10
    optimizer: optax.GradientTransformation | None = None
    num_warmup: int = 500
    num_samples: int = 500
    num_chains: int = 2
    max_tree_depth: int = 10


class PointFit(NamedTuple):
    """A point estimate (MAP-EM, AutoDelta): site -> value, and the CAVI state it came from (or None)."""

    values: dict[str, jax.Array]
    cavi_state: Any = None


class VariationalFit(NamedTuple):
    """A fitted variational family.

    Attributes:
        draw_guide: the guide posterior draws are taken from (discrete sites hidden).
        elbo_guide, elbo_model, elbo, params: what numpyro's Monte Carlo -ELBO scores: the guide
            against the model it was fitted to, with the ELBO it was trained with and its parameters.
        cavi_state: the CAVI state behind the guide, or None.
    """

    draw_guide: Callable[..., Any]
    elbo_guide: Callable[..., Any]
    elbo_model: Callable[..., Any]
    elbo: Any
    params: dict
    cavi_state: Any = None


#: What a fitter returns: a point, a variational family, or chains of draws.
Fit = PointFit | VariationalFit | ChainDraws


def _now() -> float:
    return time.perf_counter()


class CompileClock:
    """Seconds JAX spends tracing, lowering and compiling while the context is open, from its
    ``jax.monitoring`` duration events (a nested jit is traced inside its caller's event, so nothing
    is counted twice)."""

    def __enter__(self) -> CompileClock:
        self.seconds = 0.0
        jax.monitoring.register_event_duration_secs_listener(self._record)
        return self

    def _record(self, event: str, duration: float, **kwargs: Any) -> None:
        if event.startswith("/jax/core/compile/"):
            self.seconds += duration

    def __exit__(self, *exc: object) -> None:
        jax.monitoring.unregister_event_duration_listener(self._record)


def chunks(num_steps: int, num_checkpoints: int) -> tuple[int, int]:
    """(steps per chunk, chunks): equal chunks, so one compiled scan serves them all; the run is
    rounded up to a whole number of chunks."""
    size = max(1, math.ceil(num_steps / max(1, num_checkpoints)))
    return size, math.ceil(num_steps / size)


def algorithm_key(seed: int, name: str) -> jax.Array:
    """The algorithm's key, from the run's seed and the algorithm's name (not its position), so a
    row does not change when others are added or dropped."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), zlib.crc32(name.encode()) & 0x7FFFFFFF)


def _run_chunked(
    step_chunk: Callable[..., tuple[Any, jax.Array]],
    state: Any,
    args: tuple,
    num_chunks: int,
    t_start: float,
    summary: Callable[[np.ndarray], float],
) -> tuple[Any, np.ndarray, list[float], list[float]]:
    """Runs the compiled ``step_chunk(state, args) -> (state, [chunk] losses)`` ``num_chunks`` times,
    reading the clock between chunks only. Returns the state, all losses, and per checkpoint the
    time since ``t_start`` and the own loss (``summary`` of the chunk's losses)."""
    losses, times, trace = [], [], []
    for _ in range(num_chunks):
        state, chunk_losses = step_chunk(state, args)
        chunk_losses = np.asarray(jax.block_until_ready(chunk_losses))
        times.append(_now() - t_start)
        losses.append(chunk_losses)
        trace.append(summary(chunk_losses))
    return state, np.concatenate(losses), times, trace


def _record_trace(res: AlgorithmResult, losses: np.ndarray, times: list[float], trace: list[float], chunk: int) -> None:
    res.run_s = times[-1]
    res.iterations = chunk * len(times)
    res.losses, res.trace_seconds, res.trace_loss = losses, np.asarray(times), np.asarray(trace)
    res.trace_iterations = chunk * np.arange(1, len(times) + 1)


def fit_cavi(spec: ModelSpec, algo: AlgorithmSpec, settings: FitSettings, key: jax.Array, res: AlgorithmResult) -> Fit:
    """The model's CAVI guide (MAP-EM for ``algo.method == "map_em"``)."""
    point = algo.method == "map_em"
    guide = spec.cavi_guide(point)
    cavi = CAVI(spec.model, guide)
    args = spec.train_args
    check = getattr(guide, "check_input", None)
    if check is not None:
        check(*args)
    chunk, num_chunks = chunks(algo.num_steps or settings.cavi_steps, settings.num_checkpoints)

    def scan_chunk(state: Any, model_args: tuple) -> tuple[Any, jax.Array]:
        return jax.lax.scan(lambda s, _: cavi.update(s, *model_args), state, None, length=chunk)

    t = _now()
    init = jax.jit(guide.init).lower(key, *args).compile()
    state_shape = jax.eval_shape(guide.init, key, *args)
    step = jax.jit(scan_chunk).lower(state_shape, args).compile()
    res.compile_s = _now() - t
    t0 = _now()
    state = jax.block_until_ready(init(key, *args))
    state, losses, times, trace = _run_chunked(step, state, args, num_chunks, t0, lambda x: float(x[-1]))
    _record_trace(res, losses, times, trace, chunk)
    res.scores["loss_own"] = float(losses[-1])
    if point:
        res.objective = "MAP-EM: -log p(data, θ̂)"
        return PointFit(guide.site_values(state), state)
    res.objective = "CAVI closed-form -ELBO; MC: Trace_ELBO of guide.bind(state)"
    bound = guide.bind(state)
    return VariationalFit(
        draw_guide=handlers.block(bound, hide=list(spec.discrete_sites)),
        elbo_guide=bound,
        elbo_model=spec.model,
        elbo=Trace_ELBO(),
        params={},
        cavi_state=state,
    )


def fit_svi(spec: ModelSpec, algo: AlgorithmSpec, settings: FitSettings, key: jax.Array, res: AlgorithmResult) -> Fit:
    """numpyro SVI with ``algo.guide`` (TraceEnum_ELBO where it takes the guide, else Trace_ELBO of
    the collapsed model: the same objective)."""
    args = spec.train_args
    init_key, run_key = jax.random.split(key)
    enumerable = algo.guide in ("delta", "normal") and spec.enum_elbo
    if not spec.discrete_sites:
        model, elbo, hide, res.objective = spec.model, Trace_ELBO(), [], "Trace_ELBO"
    elif enumerable:
        model, hide = spec.model, list(spec.discrete_sites)
        elbo, res.objective = TraceEnum_ELBO(max_plate_nesting=spec.max_plate_nesting), "TraceEnum_ELBO"
    else:
        model = collapsed_model(spec.model, args, spec.discrete_sites, spec.max_plate_nesting)
        elbo, hide, res.objective = Trace_ELBO(), [], "Trace_ELBO of the collapsed model (discrete sites summed out)"
        res.notes.append(
            "TraceEnum_ELBO cannot take this guide/plate (numpyro #1713 / #1448); same objective, collapsed"
        )
    optimizer = algo.optimizer or settings.optimizer or optax.adam(1e-2)
    chunk, num_chunks = chunks(algo.num_steps or settings.svi_steps, settings.num_checkpoints)

    t = _now()
    init_fn = None if spec.init_values is None else jax.jit(spec.init_values).lower(init_key).compile()
    compile_s = _now() - t
    t = _now()
    if init_fn is None:
        start = prior_medians(spec.model, args, spec.discrete_sites)
    else:
        start = init_fn(init_key)
    start = jax.block_until_ready(start)
    init_s = _now() - t  # the start is part of the run, as CAVI's k-means initialisation is

    t = _now()
    guide = auto_guide(model, algo.guide, hide, start)
    svi = SVI(model, guide, optimizer, elbo)
    state = svi.init(run_key, *args)

    def scan_chunk(s: Any, model_args: tuple) -> tuple[Any, jax.Array]:
        return jax.lax.scan(lambda st, _: svi.update(st, *model_args), s, None, length=chunk)

    step = jax.jit(scan_chunk).lower(state, args).compile()
    res.compile_s = compile_s + _now() - t  # svi.init traces model and guide: one-off setup, like compiling
    tail = max(1, min(10, chunk))
    t0 = _now() - init_s
    state, losses, times, trace = _run_chunked(step, state, args, num_chunks, t0, lambda x: float(np.mean(x[-tail:])))
    _record_trace(res, losses, times, trace, chunk)
    res.scores["loss_own"] = float(np.mean(losses[-tail:]))
    params = svi.get_params(state)
    if algo.guide == "delta":
        res.objective += " (AutoDelta: -log p(data, θ̂))"
        return PointFit(guide.median(params))
    return VariationalFit(
        draw_guide=handlers.substitute(guide, data=params),
        elbo_guide=guide,
        elbo_model=model,
        elbo=elbo,
        params=params,
    )


def fit_nuts(spec: ModelSpec, algo: AlgorithmSpec, settings: FitSettings, key: jax.Array, res: AlgorithmResult) -> Fit:
    """NUTS (:func:`~navsds.inference.mcmc.run_nuts`), discrete sites enumerated, chains sequential."""
    init_key, run_key = jax.random.split(key)
    # every chain starts at the spec's start (k-means for the GMM): one labelling of the components
    start = None if spec.init_values is None else jax.jit(spec.init_values)(init_key)
    t = _now()
    # MCMC compiles inside its run: the compile clock adds up what JAX reports tracing, lowering and
    # compiling (each sequential chain re-initialises, so part of it recurs per chain)
    with CompileClock() as clock:
        draws = run_nuts(
            spec.model,
            spec.train_args,
            run_key,
            num_warmup=settings.num_warmup,
            num_samples=settings.num_samples,
            num_chains=settings.num_chains,
            max_tree_depth=settings.max_tree_depth,
            init_values=start,
            enumerated=bool(spec.discrete_sites),
        )
    res.compile_s = clock.seconds
    res.run_s = _now() - t - clock.seconds
    res.iterations = settings.num_warmup + settings.num_samples
    res.objective = f"NUTS, {settings.num_chains} sequential chains" + (
        ", discrete sites enumerated" if spec.discrete_sites else ""
    )
    return draws


#: The fitter of each method.
FITTERS: dict[str, Callable[[ModelSpec, AlgorithmSpec, FitSettings, jax.Array, AlgorithmResult], Fit]] = {
    "cavi": fit_cavi,
    "map_em": fit_cavi,
    "svi": fit_svi,
    "nuts": fit_nuts,
}
