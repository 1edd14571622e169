"""Occlusion-reasoning filter per 10 Hz frame: 30 observed vehicles, 60 pedestrian slots, 60 observation
slots (after compile), in the benchmark convention (one JSON object per case).

Frames come from :func:`navsds.datasets.synthetic.generate_scene` with 30 other vehicles (12 parked
at the kerb, 18 moving) and 4 pedestrians hidden behind parked cars (some step out), observed
through :func:`navsds.models.scene.scene_inputs` (the N = 30 closest observed boxes, exact sensor
reports of the pedestrians not seen at step 0), so the frames mix empty steps, revealed regions and
detections. (The cars these pedestrians hide behind are themselves hidden at step 0 in this scene,
so no slot is fitted to their shadows and the model explains the reports as false alarms:
``max_p_exists_end`` says so. The timing does not depend on it.) Cases: one frame per call (the live
loop, ``jax.jit(SlotFilter.step)``) and a whole episode per call (``jax.jit(SlotFilter.run)``, a
``lax.scan``), reported per frame. There is no baseline library: ``baseline_s`` is null and
``frame_budget_s`` is the 10 Hz budget.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

import numpy as np
from cpu_threads import limit_threads


def _scene(vehicles: int, steps: int, seed: int):
    """A synthetic scene with ``vehicles`` other vehicles (40% parked, hidden pedestrians behind 4 of them)."""
    from navsds.datasets.synthetic import SyntheticConfig, generate_scene

    parked = max(4, (2 * vehicles) // 5)
    config = SyntheticConfig(
        steps=steps, moving_vehicles=vehicles - parked, parked_vehicles=parked, pedestrians=6, hidden_pedestrians=4
    )
    return generate_scene(0, seed, config)


def _median(fn, repeats: int) -> tuple[float, float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--vehicles", type=int, default=30)
    parser.add_argument("--slots-per-region", type=int, default=2)
    parser.add_argument("--points", type=int, default=3, help="Gauss-Hermite nodes per axis (K = points^2)")
    parser.add_argument("--visibility-points", type=int, default=1,
                        help="Gauss-Hermite points per axis over each component for its visible share (1: A2)")
    parser.add_argument("--steps", type=int, default=91)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--max-iters", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--x64", action="store_true", help="double precision (default: JAX's float32)")
    parser.add_argument("--threads", type=int, default=1, help="XLA CPU threads (0: XLA's default)")
    args = parser.parse_args()
    cpus = limit_threads(args.threads)
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", args.x64)
    from navsds.inference.slot_filter import SlotFilter
    from navsds.models.association import ConstantPosition, PedestrianSlots
    from navsds.models.scene import SceneInputs, SceneModel, scene_inputs

    model = SceneModel(
        PedestrianSlots(
            dynamics=ConstantPosition(0.1), slots_per_region=args.slots_per_region, points_per_axis=args.points,
            visibility_points=args.visibility_points,
        ),
        num_objects=args.vehicles,
    )
    filt = SlotFilter(model, max_iters=args.max_iters)
    scene = _scene(args.vehicles, args.steps, args.seed)
    inputs, _ = scene_inputs(scene, model)
    dtype = jnp.float64 if args.x64 else jnp.float32
    inputs = SceneInputs(*(jnp.asarray(a, bool if a.dtype == bool else dtype) for a in inputs))
    steps = inputs.steps()

    init = jax.jit(filt.init)
    step = jax.jit(filt.step)
    run = jax.jit(filt.run)
    first = jax.tree_util.tree_map(lambda x: x[0], steps)
    frames = [jax.tree_util.tree_map(lambda x, t=t: x[t], steps) for t in range(args.steps)]

    t0 = time.perf_counter()
    belief = jax.block_until_ready(init(first))
    compile_init = time.perf_counter() - t0
    t0 = time.perf_counter()
    jax.block_until_ready(step(belief, first, True))
    compile_step = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = jax.block_until_ready(run(inputs))
    compile_run = time.perf_counter() - t0

    # steady state of the live loop: walk the episode frame by frame, then time single frames from
    # beliefs along it (a frame's cost depends on how many sweeps its CAVI needs)
    beliefs, b = [], belief
    for t in range(args.steps):
        beliefs.append(b)
        b, _ = step(b, frames[t], t == 0)
    jax.block_until_ready(b)
    per_frame = []
    for t in range(1, args.steps):
        med, _ = _median(
            lambda t=t: jax.block_until_ready(step(beliefs[t], frames[t], False)), max(3, args.repeats // args.steps)
        )
        per_frame.append(med)
    one_median = statistics.median(per_frame)
    loop_s, loop_min = _median(lambda: jax.block_until_ready(run(inputs)), 7)
    iters = np.asarray(out.iterations)
    p = np.asarray(out.p_exists)
    common = {
        "bench": "occlusion",
        "vehicles": args.vehicles,
        "slots": model.num_slots,
        "obs_slots": model.num_obs_slots,
        "components": model.pedestrians.num_components,
        "steps": args.steps,
        "dtype": str(np.dtype(dtype)),
        "device": jax.devices()[0].platform,
        "threads": args.threads,
        "cpus": cpus,
        "unit": "frame",
        "baseline": None,
        "baseline_s": None,
        "baseline_reference_s": None,
        "speedup": None,
        "frame_budget_s": 0.1,
        "sweeps_median": float(np.median(iters)),
        "sweeps_max": int(iters.max()),
        "max_p_exists_end": float(p[-1].max()),
        "flagged_frames": int(np.asarray(inputs.flag).any(1).sum()),
        "observed_boxes_median": float(np.median(np.asarray(inputs.box_observed).sum(1))),
        "load_avg": os.getloadavg()[0],
    }
    print(
        json.dumps(
            {
                **common,
                "case": "one frame per call (SlotFilter.step)",
                "compile_s": compile_init + compile_step,
                "navsds_s": one_median,
                "navsds_min_s": min(per_frame),
                "navsds_max_s": max(per_frame),
            }
        )
    )
    print(
        json.dumps(
            {
                **common,
                "case": f"{args.steps} frames per call (SlotFilter.run)",
                "compile_s": compile_run,
                "navsds_s": loop_s / args.steps,
                "navsds_min_s": loop_min / args.steps,
            }
        )
    )


if __name__ == "__main__":
    main()
