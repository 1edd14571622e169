"""Occlusion polygons per 10 Hz frame: 50 vehicle boxes x 200 query points, JAX (after compile)
against shapely in the same run. Prints one JSON object per case (the benchmark convention).

Each frame is the whole job: build the 50 occlusion polygons from the ego and the boxes, then say
which of the 200 points lie strictly inside one. Timed per frame over ``--frames`` different frames
(so no repeat re-uses the previous frame's answer), the median (``*_s``) and fastest (``*_min_s``)
of ``--repeats`` rounds, with the JAX and shapely rounds interleaved so that both see the same load;
for single-frame calls also the fastest single call (``*_best_call_s``), which on a loaded machine is
the cost of a call that was not preempted.

- navsds: ``OcclusionPolygons``' field (the polygons) and ``hidden``, jitted, one frame per call
  (device arrays in, block until ready; ``navsds_numpy_io_s`` adds the numpy -> device -> numpy
  copies a caller without JAX arrays pays), and :func:`~navsds.models.visibility.hidden_over_time`
  over ``--frames`` frames per call, ``--calls`` calls back to back per round: a round of shapely is
  ``--frames`` frames back to back, so both are timed warm, on the same footing. The first batched
  call of a round runs on caches and a core that the other cases left cold; it is reported apart
  (``navsds_first_call_s``, median over rounds).
- shapely (the baseline, float64): shapely 2 used vectorised, which is its fastest fair use:
  the same polygons as :func:`~navsds.models.visibility.shapely_polygons` (tangent corners = the
  ego's neighbours on the convex hull of the ego and the box) built with one call per step for all
  boxes, then one ``STRtree.query(points, predicate="within")`` (strict interior, as
  ``contains_xy``; faster at this size than a broadcast ``contains_xy``, bench/README.md).
  ``baseline_loop_s`` times :func:`~navsds.models.visibility.shapely_hidden` (a Python loop over the
  boxes, then ``contains_xy`` per polygon), the baseline of earlier runs, slower than the vectorised
  use, so the speedups quoted against it were flattered (``speedup_vs_loop``).

``--x64`` runs JAX in float64 (default: JAX's float32, what a user gets unless they enable x64).
``--threads 1`` (default) keeps XLA on one thread and the process on one core, like shapely
(:func:`cpu_threads.limit_threads`; before 2026-12-17 only the flags were set, and XLA still split its
largest loops over both cores of the 2-core machine: runs before then had that help, 5-10 % batched).
Agreement with shapely is exact in float64 on these frames; in float32 a point within float32 rounding
of an edge (a few micrometres at 60 m) may come out the other way, which ``disagreements`` counts.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np
import shapely
from cpu_threads import limit_threads


def _frames(rng, n_frames, n_boxes, n_points):
    ego = rng.uniform(-2, 2, (n_frames, 2))
    shape = (n_frames, n_boxes, 1)
    boxes = np.concatenate([rng.uniform(-60, 60, (n_frames, n_boxes, 2)), rng.uniform(-np.pi, np.pi, shape),
                            rng.uniform(4, 5, shape), rng.uniform(1.8, 2.1, shape)], -1)
    points = rng.uniform(-60, 60, (n_frames, n_points, 2))
    return ego, boxes, points


def shapely_frame(ego: np.ndarray, boxes: np.ndarray, points: np.ndarray, valid: np.ndarray,
                  reach: float) -> np.ndarray:
    """[P] bool, the answer of :func:`~navsds.models.visibility.shapely_hidden`, with shapely 2's
    vectorised calls (one per step for all boxes) instead of a Python loop over them."""
    from navsds.models.visibility import box_corners_numpy

    corners = box_corners_numpy(boxes)  # [K, 4, 2]
    box_polygons = shapely.polygons(corners)
    keep = np.flatnonzero(valid & (shapely.area(box_polygons) > 0)
                          & ~shapely.covers(box_polygons, shapely.points(ego)))
    corners = corners[keep]
    n = len(keep)
    hulls = shapely.convex_hull(shapely.multipoints(np.concatenate([np.broadcast_to(ego, (n, 1, 2)), corners], 1)))
    ring, which = shapely.get_coordinates(shapely.get_exterior_ring(hulls), return_index=True)
    # Every ring is closed (its first point repeated at the end) and passes through the ego once: the
    # ego's neighbours on it are the tangent corners.
    start = np.searchsorted(which, np.arange(n))
    length = np.bincount(which, minlength=n) - 1
    at_ego = np.flatnonzero((ring == ego).all(1))
    at_ego = at_ego[np.r_[True, which[at_ego][1:] != which[at_ego][:-1]]]  # not the closing copy
    pos = at_ego - start
    tangents = [ring[start + (pos + step) % length] for step in (-1, 1)]
    far = [t + reach * (t - ego) / np.linalg.norm(t - ego, axis=1, keepdims=True) for t in tangents]
    shadows = shapely.convex_hull(shapely.multipoints(np.concatenate([corners, far[0][:, None], far[1][:, None]], 1)))
    hit, _ = shapely.STRtree(shadows).query(shapely.points(points), predicate="within")
    hidden = np.zeros(len(points), bool)
    hidden[hit] = True
    return hidden


def _time(fn):
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _per_frame(fn, n_frames):
    """Seconds of each call ``fn(i)``, over frames 0..n_frames-1."""
    calls = []
    for i in range(n_frames):
        t0 = time.perf_counter()
        fn(i)
        calls.append(time.perf_counter() - t0)
    return calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--vehicles", type=int, default=50)
    parser.add_argument("--points", type=int, default=200)
    parser.add_argument("--frames", type=int, default=100, help="frames per round, and per call in the batched case")
    parser.add_argument("--repeats", type=int, default=15, help="rounds (the median and the fastest are reported)")
    parser.add_argument("--calls", type=int, default=10, help="batched calls back to back per round")
    parser.add_argument("--reach", type=float, default=20.0)
    parser.add_argument("--x64", action="store_true", help="JAX in double precision (default: JAX's float32)")
    parser.add_argument("--threads", type=int, default=1, help="XLA CPU threads (0: XLA's default)")
    args = parser.parse_args()
    cpus = limit_threads(args.threads)
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", args.x64)
    from navsds.models.visibility import OcclusionPolygons, hidden_over_time, occlusion_polygons, shapely_hidden

    rng = np.random.default_rng(0)
    ego, boxes, points = _frames(rng, args.frames, args.vehicles, args.points)
    valid = np.ones(boxes.shape[:2], bool)
    n = args.frames
    model = OcclusionPolygons(reach=args.reach)
    dtype = jnp.float64 if args.x64 else jnp.float32

    one = jax.jit(lambda e, b, v, p: model.hidden(model.field(e, model.occluders(b, v)), p))
    many = jax.jit(lambda e, b, v, p: hidden_over_time(model, e, model.occluders(b, v), p))
    device = [tuple(jnp.asarray(x[i], bool if x.dtype == bool else dtype) for x in (ego, boxes, valid, points))
              for i in range(n)]
    stacked = tuple(jnp.asarray(x, bool if x.dtype == bool else dtype) for x in (ego, boxes, valid, points))

    t0 = time.perf_counter()
    jax.block_until_ready(one(*device[0]))
    compile_one = time.perf_counter() - t0
    t0 = time.perf_counter()
    got = np.asarray(many(*stacked))
    compile_many = time.perf_counter() - t0

    want = np.stack([shapely_frame(ego[i], boxes[i], points[i], valid[i], args.reach) for i in range(n)])
    loop_agrees = all(np.array_equal(shapely_hidden(ego[i], boxes[i], points[i], valid[i], args.reach), want[i])
                      for i in range(n))
    got_one = np.stack([np.asarray(one(*device[i])) for i in range(n)])
    disagree = (got != want) | (got_one != want)
    # how far the disagreeing points are from the nearest polygon edge (float32 rounding: micrometres)
    worst = 0.0
    for i, j in zip(*np.nonzero(disagree), strict=True):
        pg = jax.tree_util.tree_map(np.asarray, occlusion_polygons(*device[i][:3], args.reach))
        edges = shapely.linearrings(pg.vertices[pg.valid].astype(np.float64))
        worst = max(worst, float(shapely.distance(edges, shapely.Point(points[i, j])).min()))

    # timed rounds: each case over all frames per round, cases interleaved
    cases = {
        "navsds_one": lambda: _per_frame(lambda i: jax.block_until_ready(one(*device[i])), n),
        "navsds_numpy_io": lambda: _per_frame(lambda i: np.asarray(one(ego[i], boxes[i], valid[i], points[i])), n),
        "navsds_many": lambda: [_time(lambda: jax.block_until_ready(many(*stacked))) / n for _ in range(args.calls)],
        "shapely": lambda: _per_frame(lambda i: shapely_frame(ego[i], boxes[i], points[i], valid[i], args.reach), n),
        "shapely_loop": lambda: _per_frame(
            lambda i: shapely_hidden(ego[i], boxes[i], points[i], valid[i], args.reach), min(n, 20)),
    }
    load_before = os.getloadavg()
    times = {k: [] for k in cases}  # per round: seconds per frame
    best_call = dict.fromkeys(cases, np.inf)  # the fastest single call: under load, the cost without preemption
    first_call = {k: [] for k in cases}  # per round: the first call's seconds per frame
    for _ in range(args.repeats):
        for k, fn in cases.items():
            calls = fn()
            first_call[k].append(calls[0])
            times[k].append(statistics.fmean(calls))
            best_call[k] = min(best_call[k], min(calls))
    med = {k: statistics.median(v) for k, v in times.items()}
    fastest = {k: min(v) for k, v in times.items()}

    common = {
        "bench": "visibility", "vehicles": args.vehicles, "points": args.points, "frames": n,
        "dtype": str(np.dtype(dtype)), "device": jax.devices()[0].platform, "threads": args.threads,
        "cpus": cpus, "unit": "frame",
        "baseline": "shapely (vectorised build + STRtree within)", "baseline_s": med["shapely"],
        "baseline_min_s": fastest["shapely"], "baseline_best_call_s": best_call["shapely"],
        "baseline_loop_s": med["shapely_loop"],
        "baseline_loop_min_s": fastest["shapely_loop"], "baseline_reference_s": None, "frame_budget_s": 0.1,
        "disagreements": int(disagree.sum()), "disagreement_max_edge_distance_m": worst,
        "baseline_agrees_with_shapely_hidden": loop_agrees, "hidden_fraction": float(want.mean()),
        "load_avg_before": [round(x, 2) for x in load_before], "load_avg": [round(x, 2) for x in os.getloadavg()],
    }
    rows = [("one frame per call", compile_one, "navsds_one",
             {"navsds_best_call_s": best_call["navsds_one"], "navsds_numpy_io_s": med["navsds_numpy_io"],
              "speedup_best_call": best_call["shapely"] / best_call["navsds_one"]}),
            (f"{n} frames per call", compile_many, "navsds_many",
             {"calls_per_round": args.calls, "navsds_first_call_s": statistics.median(first_call["navsds_many"])})]
    for case, compile_s, key, extra in rows:
        print(json.dumps({"case": case, **common, "compile_s": compile_s, "navsds_s": med[key],
                          "navsds_min_s": fastest[key], **extra, "speedup": med["shapely"] / med[key],
                          "speedup_min": fastest["shapely"] / fastest[key],
                          "speedup_vs_loop": med["shapely_loop"] / med[key]}))


if __name__ == "__main__":
    main()
