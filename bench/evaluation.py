"""Benchmark of issue 5: summarising sampled futures into per-step Gaussian mixtures (the paper's
predictive protocol), navsds against sklearn's GaussianMixture fitted per (agent, step).

Data: synthetic sampled futures [A, S, H, 2] at 10 Hz: each agent has three intents (straight, left,
right; weights drawn per agent), each sample an intent, a speed around the agent's (sd 1 m/s), a
turn rate around the intent's (sd 0.02 rad/s) and position noise growing with the horizon, so every
step's cloud has two or three modes that spread with time.

navsds: :func:`navsds.evaluation.summaries.summarise_samples` (MAP-EM of ``GMMGuide``, K components,
``--iters`` sweeps after the k-means++ start, all A x H clouds in one compiled call, mapped over
chunks of agents). ``compile_s`` from ``.lower().compile()``; ``navsds_s`` is the median of
``--repeats`` calls of the compiled function, per unit "summary" (one summary of all A x H clouds).

sklearn: ``GaussianMixture(K, "full", max_iter=iters, tol=0, n_init=1, reg_covar=min_std²)`` (the same
number of EM iterations and the same floor; its own k-means init) fitted to ``--baseline-fits``
randomly chosen clouds, one at a time. ``baseline_s`` is the median seconds per cloud times A x H:
an extrapolation to the full size (``baseline_extrapolated``: true), since fitting all 80 000
clouds of the default size would take over an hour. Quality: mean held-out log-likelihood (nats
per point) of fresh draws from the same generator, on those clouds, under each fit.

Case "evaluate" (``--cases``): :func:`navsds.evaluation.metrics.evaluate` of that summary against
held-out futures of the same agents (ADE, FDE, NCE, NLL and the Monte Carlo HDR coverage with
``--draws`` draws per agent-step), unit "evaluation"; no reference library computes the same
metrics, so its baseline fields are null. The first call (compilation included) is ``compile_s``.

Case "table1": the whole Table 1 run (:func:`navsds.evaluation.experiments.table1.run_table1`, the
``navsds table1`` default configuration) on ``--table1-data`` (default: the shared WOMD proto and
JSON, nuScenes and Argoverse 2 motion-forecasting folders), wall-clock: reading the scenes, then
every model fit and scoring (compilations included: each fit compiles anew), per model from the
runner's ``on_model`` callback, unit "table". No reference implementation of the whole protocol is
available (the paper's code is not released), so its baseline fields are null.

Prints one JSON line per case. ``--threads 1`` (default) pins BLAS and XLA to one thread for both libraries,
as bench/mixtures.py does (see bench/README.md).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
import warnings

from cpu_threads import limit_threads


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=1000)
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--components", type=int, default=10)
    ap.add_argument("--iters", type=int, default=50, help="EM sweeps / iterations")
    ap.add_argument("--repeats", type=int, default=3, help="timed navsds calls (median quoted)")
    ap.add_argument("--baseline-fits", type=int, default=20, help="clouds fitted by sklearn (time extrapolated)")
    ap.add_argument("--chunk", type=int, default=None, help="agents per chunk (default: summarise_samples')")
    ap.add_argument("--cases", default="summarise,evaluate", help="comma-separated: summarise, evaluate, table1")
    ap.add_argument(
        "--table1-data",
        nargs="+",
        default=[
            f"../shared/data/{name}"
            for name in (
                "womd_scenario_proto",
                "womd_gpudrive_json",
                "nuscenes_mini_scenarionet",
                "argoverse2/motion_forecasting",
            )
        ],
        help="scenes of the table1 case (files, folders, globs)",
    )
    ap.add_argument("--draws", type=int, default=2000, help="Monte Carlo draws per agent-step (evaluate)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--float32", action="store_true", help="run navsds in float32 (sklearn stays float64)")
    ap.add_argument("--threads", type=int, default=1, help="BLAS / XLA threads for both libraries (0: defaults)")
    return ap.parse_args()


ARGS = parse_args()
CPUS = limit_threads(ARGS.threads)  # before numpy / jax load their thread pools
import jax  # noqa: E402  (x64 must be set before any array exists)

jax.config.update("jax_enable_x64", not ARGS.float32)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from navsds.evaluation.metrics import evaluate  # noqa: E402
from navsds.evaluation.summaries import MIN_STD, _summarise, default_chunk_size  # noqa: E402
from navsds.models.trajectory_mixture import TrajectoryMixture, mixture_log_prob  # noqa: E402

DT = 0.1  # seconds per step


def agent_params(rng: np.random.Generator, agents: int) -> tuple[np.ndarray, np.ndarray]:
    """Per agent the intent weights [A, 3] (straight, left, right) and the mean speed [A] (m/s)."""
    return rng.dirichlet(np.full(3, 2.0), agents), rng.uniform(3.0, 15.0, agents)


def sampled_futures(rng: np.random.Generator, params: tuple[np.ndarray, np.ndarray], samples: int, steps: int):
    """[A, S, H, 2] sampled futures (metres, each agent's own frame): see the module docstring."""
    weights, speed0 = params
    agents = len(speed0)
    t = DT * np.arange(1, steps + 1)  # [H]
    turn = np.array([0.0, 0.25, -0.25])  # rad/s per intent
    u = rng.random((agents, samples, 1))
    intent = np.minimum((u > np.cumsum(weights, 1)[:, None, :]).sum(-1), 2)  # [A, S]
    speed = speed0[:, None] + rng.normal(size=(agents, samples))
    rate = turn[intent] + 0.02 * rng.normal(size=(agents, samples))
    heading = rate[..., None] * t  # [A, S, H]
    # the position integrates the velocity along the turning heading
    vel = speed[..., None, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
    pos = DT * np.cumsum(vel, axis=2)
    return pos + 0.05 * np.sqrt(t)[None, None, :, None] * rng.normal(size=pos.shape)


def sklearn_fit(points: np.ndarray, k: int, iters: int, seed: int):
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    gm = GaussianMixture(
        k, covariance_type="full", max_iter=iters, tol=0.0, n_init=1, reg_covar=MIN_STD**2, random_state=seed
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return gm.fit(points)


def main(args: argparse.Namespace) -> None:
    cases = args.cases.split(",")
    unknown = set(cases) - {"summarise", "evaluate", "table1"}
    if unknown:
        raise SystemExit(f"--cases: unknown case(s) {sorted(unknown)}; choose from summarise, evaluate, table1")
    if "summarise" in cases or "evaluate" in cases:
        summarise_cases(args, cases)
    if "table1" in cases:
        if args.float32:
            raise SystemExit("--cases table1 runs in float64 (as navsds table1 does); drop --float32")
        print(json.dumps(table1_case(args)), flush=True)


def summarise_cases(args: argparse.Namespace, cases: list[str]) -> None:
    rng = np.random.default_rng(args.seed)
    a, s, h, k = args.agents, args.samples, args.steps, args.components
    dtype = jnp.float32 if args.float32 else jnp.float64
    params = agent_params(rng, a)
    x64 = sampled_futures(rng, params, s, h)
    x = jnp.asarray(x64, dtype)
    key = jax.random.key(args.seed)
    chunk = min(a, default_chunk_size(h, s, k) if args.chunk is None else args.chunk)

    t0 = time.perf_counter()
    compiled = _summarise.lower(x, key, k, args.iters, chunk, MIN_STD, 1.0).compile()
    compile_s = time.perf_counter() - t0
    memory = compiled.memory_analysis()
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        mix = jax.block_until_ready(compiled(x, key))
        times.append(time.perf_counter() - t0)
    navsds_s = statistics.median(times)
    finite = bool(all(jnp.all(jnp.isfinite(v)) for v in mix))

    # the baseline on a random subset of clouds; both fits scored on fresh draws of the same agents
    picks = rng.choice(a * h, min(args.baseline_fits, a * h), replace=False)
    held_out = sampled_futures(np.random.default_rng(args.seed + 1), params, 200, h)
    base_times, base_ll, nav_ll = [], [], []
    baseline_error = None
    for i in picks:
        ai, hi = divmod(int(i), h)
        test = held_out[ai, :, hi]
        step = TrajectoryMixture(mix.weights[ai, hi], mix.means[ai, hi], mix.covariances[ai, hi])
        nav_ll.append(float(jnp.mean(mixture_log_prob(step, jnp.asarray(test, dtype)))))
        try:
            t0 = time.perf_counter()
            gm = sklearn_fit(x64[ai, :, hi], k, args.iters, args.seed)
            base_times.append(time.perf_counter() - t0)
        except ImportError:
            baseline_error = "scikit-learn is not installed"
            continue
        base_ll.append(float(gm.score_samples(test).mean()))
    per_mixture = statistics.median(base_times) if base_times else None
    row = {
        "bench": "evaluation",
        "case": "summarise",
        "agents": a,
        "samples": s,
        "steps": h,
        "K": k,
        "iterations": args.iters,
        "chunk_agents": chunk,
        "dtype": jnp.dtype(dtype).name,
        "threads": args.threads or "default", "cpus": CPUS,
        "load_avg": round(os.getloadavg()[0], 1),
        "compile_s": round(compile_s, 3),
        "navsds_s": round(navsds_s, 4),
        "navsds_min_s": round(min(times), 4),
        "unit": "summary",
        "navsds_per_mixture_s": navsds_s / (a * h),
        "navsds_temp_mb": round(memory.temp_size_in_bytes / 2**20, 1) if memory is not None else None,
        "baseline": "sklearn",
        "baseline_s": None if per_mixture is None else round(per_mixture * a * h, 2),
        "baseline_per_mixture_s": per_mixture,
        "baseline_fits": len(base_times),
        "baseline_extrapolated": True,
        "speedup": None if per_mixture is None else round(per_mixture * a * h / navsds_s, 2),
        "heldout_ll": round(statistics.mean(nav_ll), 4) if nav_ll else None,
        "baseline_heldout_ll": round(statistics.mean(base_ll), 4) if base_ll else None,
        "note": "baseline_s = median sklearn seconds per cloud over baseline_fits clouds x agents x steps",
    }
    if baseline_error:
        row["baseline_error"] = baseline_error
    if not finite:
        row["navsds_error"] = "the summary has non-finite values"
    if "summarise" in cases:
        print(json.dumps(row), flush=True)
    if "evaluate" in cases:
        print(json.dumps(evaluate_case(args, mix, jnp.asarray(held_out[:, 0], dtype))), flush=True)


def evaluate_case(args: argparse.Namespace, mix: TrajectoryMixture, truth: jax.Array) -> dict:
    """Time :func:`evaluate` of the summary against one held-out future per agent."""
    key = jax.random.key(args.seed)
    t0 = time.perf_counter()
    report = evaluate(mix, truth, key, num_draws=args.draws)
    first_s = time.perf_counter() - t0
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        evaluate(mix, truth, key, num_draws=args.draws)
        times.append(time.perf_counter() - t0)
    a, h, k = mix.weights.shape
    return {
        "bench": "evaluation",
        "case": "evaluate",
        "agents": a,
        "steps": h,
        "K": k,
        "draws": args.draws,
        "dtype": jnp.dtype(truth.dtype).name,
        "threads": args.threads or "default", "cpus": CPUS,
        "load_avg": round(os.getloadavg()[0], 1),
        "compile_s": round(first_s - statistics.median(times), 3),
        "navsds_s": round(statistics.median(times), 4),
        "navsds_min_s": round(min(times), 4),
        "unit": "evaluation",
        "baseline": None,
        "baseline_s": None,
        "speedup": None,
        "overall": {name: round(v, 4) for name, v in report.overall.items()},
    }


def table1_case(args: argparse.Namespace) -> dict:
    """Wall-clock of the whole Table 1 run on ``args.table1_data`` (see the module docstring)."""
    import tempfile

    from navsds.datasets.sources import iter_scenes
    from navsds.evaluation.experiments.table1 import Table1Config, run_table1

    t0 = time.perf_counter()
    scenes = list(iter_scenes(args.table1_data))
    read_s = time.perf_counter() - t0
    config = Table1Config(seed=args.seed)
    marks: list[tuple[str, float]] = []
    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        result = run_table1(
            scenes,
            out,
            config,
            progress=False,
            on_model=lambda kind, model: marks.append((f"{kind}/{model}", time.perf_counter())),
        )
        total_s = time.perf_counter() - t0
    ends = [t for _, t in marks[1:]] + [t0 + total_s]
    per_model = {name: round(end - start, 1) for (name, start), end in zip(marks, ends, strict=True)}
    ade = {
        f"{r['agent_type']}/{r['model']}": round(r["value"], 3)
        for r in result.rows
        if r["metric"] == "ADE" and r["horizon"] == "paper"
    }
    return {
        "bench": "evaluation",
        "case": "table1",
        "data": args.table1_data,
        "scenes": len(scenes),
        "counts": result.counts,
        "models": list(config.models),
        "agent_types": list(config.agent_types),
        "rslds_states": config.num_states,
        "samples": config.num_samples,
        "dtype": "float64",
        "threads": args.threads or "default", "cpus": CPUS,
        "load_avg": round(os.getloadavg()[0], 1),
        "read_s": round(read_s, 2),
        "navsds_s": round(total_s, 1),
        "unit": "table",
        "compile_s": None,
        "compile_note": "every model's fit compiles anew and its compilation is inside navsds_s and per_model_s",
        "per_model_s": per_model,
        "baseline": None,
        "baseline_s": None,
        "speedup": None,
        "ade_paper_horizon": ade,
    }


if __name__ == "__main__":
    main(ARGS)
    sys.exit(0)
