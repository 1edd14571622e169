"""Benchmark of issue 3: GMM fits over vehicle futures, navsds (CAVI / MAP-EM) against sklearn's EM.

Data: fully valid vehicle trajectories of 91 steps x 2 (positions in each agent's own frame at step
0), from the synthetic generator (parked cars left out; 300 train + 100 held out by default) or, with
``--data PATH``, from real scenes read by :func:`navsds.datasets.iter_scenes` (split 0.7 / 0.3).
Step 0 of an egocentric track is the origin for every trajectory, so it is dropped
(:func:`~navsds.models.mixtures.flatten_future`): D = 90 x 2 = 180 features.

Cases: {diag, full} x {cavi, em}. Each case is timed as one ``jax.jit`` function of (key, data) that
runs the k-means init and ``--iters`` sweeps exactly as ``CAVI.run`` does (a ``lax.scan`` of
``CAVI.update``, so with the ELBO after every sweep); compile time comes from ``.lower().compile()``
and the steady-state figure is the median of ``--repeats`` calls of the compiled function. sklearn's
``GaussianMixture`` runs the same K, covariance type and number of iterations (``max_iter`` = sweeps,
``tol=0``, ``n_init=1``) from the same start: its ``means_init`` / ``weights_init`` /
``precisions_init`` are sklearn's own M-step from our k-means labels (what its ``init_params="kmeans"``
does with its own k-means). Its timed fit therefore excludes the init; ours includes it
(``navsds_init_s`` reports that part alone). Log-likelihoods are mean nats per trajectory under the
plug-in mixture (``GMMGuide.mixture_params``: posterior means for CAVI, modes for EM).

Runs in float64 (sklearn's precision) unless ``--float32``. Prints one JSON line per case.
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
    ap.add_argument("--data", help="real scenes (any format iter_scenes reads) instead of synthetic ones")
    ap.add_argument("--train", type=int, default=300, help="synthetic training trajectories")
    ap.add_argument("--test", type=int, default=100, help="synthetic held-out trajectories")
    ap.add_argument("--components", type=int, default=10)
    ap.add_argument("--iters", type=int, default=100, help="sweeps / EM iterations")
    ap.add_argument("--repeats", type=int, default=7, help="timed fits per case (median quoted)")
    ap.add_argument("--cases", default="diag-cavi,diag-em,full-cavi,full-em",
                    help="comma-separated <diag|full>-<cavi|em>")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--float32", action="store_true", help="run navsds in float32 (sklearn stays float64)")
    ap.add_argument("--threads", type=int, default=1,
                    help="BLAS / XLA threads for both libraries (0: their defaults); see bench/README.md")
    return ap.parse_args()


ARGS = parse_args()
CPUS = limit_threads(ARGS.threads)  # before numpy / jax load their thread pools
import jax  # noqa: E402  (x64 must be set before any array exists)

jax.config.update("jax_enable_x64", not ARGS.float32)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from navsds.datasets import iter_scenes  # noqa: E402
from navsds.datasets.selection import egocentric_selection, select_trajectories, train_test_split  # noqa: E402
from navsds.datasets.synthetic import generate_scenes  # noqa: E402
from navsds.inference.cavi import CAVI  # noqa: E402
from navsds.inference.guides.gmm import GMMGuide  # noqa: E402
from navsds.inference.kmeans import kmeans  # noqa: E402
from navsds.models.mixtures import GMM, empirical_prior, flatten_future, mixture_log_likelihood  # noqa: E402

STEPS = 91


def load_data(args: argparse.Namespace) -> tuple[np.ndarray, np.ndarray, str]:
    """(train [N, 180], test [M, 180], source) as float64 numpy arrays."""
    if args.data:
        sel = select_trajectories(iter_scenes(args.data), "vehicle", steps=STEPS)
        tracks, _ = egocentric_selection(sel)
        x = np.asarray(flatten_future(tracks.positions))
        tr, te = train_test_split(len(x), 0.7, args.seed)
        return x[tr], x[te], args.data
    need = args.train + args.test
    scenes: list = []
    x = np.zeros((0, 2 * (STEPS - 1)))
    while len(x) < need:  # scene i is the same whatever the count, so growing the list is reproducible
        scenes = generate_scenes(max(2 * len(scenes), need // 4), seed=args.seed)
        sel = select_trajectories(scenes, "vehicle", steps=STEPS)
        moving = np.array([not str(i).startswith("parked") for i in sel.tracks.ids])
        tracks, _ = egocentric_selection(sel.subset(np.flatnonzero(moving)))
        x = np.asarray(flatten_future(tracks.positions))
    order = np.random.default_rng(args.seed).permutation(len(x))[:need]
    return x[order[: args.train]], x[order[args.train :]], f"synthetic({len(scenes)} scenes, seed {args.seed})"


def timed(fns: dict, repeats: int) -> dict[str, list[float]]:
    """Seconds of ``repeats`` calls of each function, interleaved so that both libraries see the same load."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times[name].append(time.perf_counter() - t0)
    return times


def navsds_fit(guide: GMMGuide, key, train, iters: int):
    """(compiled fit(key, data) -> (state, losses), compile seconds, compiled init)."""
    step = CAVI(guide.model, guide).update

    def fit(key, data):  # CAVI.run(..., progress_bar=False) without its host-side check and restarts
        state = guide.init(key, data)
        return jax.lax.scan(lambda s, _: step(s, data), state, None, length=iters)

    t0 = time.perf_counter()
    compiled = jax.jit(fit).lower(key, train).compile()
    compile_s = time.perf_counter() - t0
    return compiled, compile_s, jax.jit(guide.init).lower(key, train).compile()


def sklearn_start(train: np.ndarray, labels: np.ndarray, k: int, covariance: str) -> dict:
    """sklearn's M-step from one-hot ``labels``: the start its kmeans init computes from its own labels."""
    from sklearn.mixture._gaussian_mixture import _compute_precision_cholesky, _estimate_gaussian_parameters

    resp = np.eye(k)[labels]
    weights, means, covs = _estimate_gaussian_parameters(train, resp, 1e-6, covariance)
    chol = _compute_precision_cholesky(covs, covariance)
    precisions = chol @ np.swapaxes(chol, 1, 2) if covariance == "full" else chol**2
    return {"weights_init": weights / weights.sum(), "means_init": means, "precisions_init": precisions}


def sklearn_fit(train: np.ndarray, labels: np.ndarray, k: int, covariance: str, iters: int, seed: int):
    """A function fitting sklearn's GaussianMixture from our start, or None when sklearn is missing."""
    try:
        from sklearn.exceptions import ConvergenceWarning
        from sklearn.mixture import GaussianMixture
    except ImportError:
        return None
    start = sklearn_start(train, labels, k, covariance)

    def fit():
        gm = GaussianMixture(k, covariance_type=covariance, max_iter=iters, tol=0.0, n_init=1, random_state=seed,
                             **start)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ConvergenceWarning)
            return gm.fit(train)

    return fit


def run_case(case: str, train, test, train64, test64, key, args) -> dict:
    covariance, method = case.split("-")
    k = args.components
    guide = GMMGuide(GMM(empirical_prior(train, k, covariance), covariance), point_estimate=method == "em")
    fit, compile_s, init = navsds_fit(guide, key, train, args.iters)
    state, _ = jax.block_until_ready(fit(key, train))
    _, labels = kmeans(key, train, k, None, guide.kmeans_iters)
    fns = {"navsds": lambda: fit(key, train), "init": lambda: init(key, train)}
    error = None
    try:
        base = sklearn_fit(train64, np.asarray(labels), k, covariance, args.iters, args.seed)
        if base is not None:
            gm = base()
            fns["sklearn"] = base
    except ValueError as e:  # e.g. a collapsed component from the given start
        base, error = None, str(e).split(".")[0]
    t = timed(fns, args.repeats)
    med = {name: statistics.median(v) for name, v in t.items()}
    params = guide.mixture_params(state)
    # log_resp may hold -inf: MAP-EM empties a component for good (weight exactly 0); that is finite math
    finite = all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(state._replace(log_resp=0.0)))

    def ll(data):
        return round(float(jnp.mean(mixture_log_likelihood(params, data))), 2) if finite else None

    row = {
        "compile_s": round(compile_s, 3), "navsds_s": round(med["navsds"], 5), "unit": "fit",
        "navsds_min_s": round(min(t["navsds"]), 5), "navsds_init_s": round(med["init"], 5), "baseline": "sklearn",
        "baseline_s": None, "baseline_min_s": None, "speedup": None,
        "heldout_ll": ll(test), "baseline_heldout_ll": None,
        "train_ll": ll(train), "baseline_train_ll": None,
    }
    if error:
        row["baseline_error"] = error
    if not finite:
        row["navsds_error"] = "the fitted state has non-finite values"
    if base is not None:
        row.update(baseline_s=round(med["sklearn"], 5), baseline_min_s=round(min(t["sklearn"]), 5),
                   speedup=round(med["sklearn"] / med["navsds"], 3),
                   baseline_heldout_ll=round(float(gm.score_samples(test64).mean()), 2),
                   baseline_train_ll=round(float(gm.score_samples(train64).mean()), 2))
    return row


def main(args: argparse.Namespace) -> None:
    train64, test64, source = load_data(args)
    dtype = jnp.float32 if args.float32 else jnp.float64
    train, test = jnp.asarray(train64, dtype), jnp.asarray(test64, dtype)
    key = jax.random.key(args.seed)
    cases = args.cases.split(",")
    for case in cases:
        row = run_case(case, train, test, train64, test64, key, args)
        print(json.dumps({
            "bench": "mixtures", "case": case, "data": source, "n_train": len(train64), "n_test": len(test64),
            "dim": train64.shape[1], "K": args.components, "iterations": args.iters,
            "dtype": jnp.dtype(dtype).name, "threads": args.threads or "default", "cpus": CPUS,
            "load_avg": round(os.getloadavg()[0], 1), **row,
            "init": "same k-means labels (sklearn: its M-step on them; its timed fit excludes the init)",
        }), flush=True)


if __name__ == "__main__":
    main(ARGS)
    sys.exit(0)
