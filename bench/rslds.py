"""Benchmark: Laplace-EM fit of an rSLDS on the shared synthetic data sets (``/work/shared/bench``),
the schedule ssm was timed on (initialisation, then 25 Laplace-EM iterations).

``python bench/rslds.py --data FILE.npz [--iters 25] [--float32] [--num-samples 4]`` prints one JSON line
(benchmark convention). ssm is not installed: its figures are quoted from the data README.
The fit is the user's path, ``CAVI.run`` (one compiled program holding the initialisation and the
sweep, each sweep followed by its ELBO); a callback times every sweep. ``compile_s`` is XLA's
compile, ``trace_s`` JAX's tracing and lowering (both from ``jax.monitoring``), ``init_s`` the first
call less those and one steady sweep, ``navsds_s`` the median of the other sweeps, and ``fit_s``
everything from the call to the last sweep.
ssm's end-to-end figure is its initialisation plus its 25 iterations (``96.3 + 303.5`` s for K=10
recurrent: the README's fit column is the iterations alone, 25 x 11.89 s plus ~6 s), the same span as
``fit_s``; ``fit_speedup_vs_reference`` keeps the stricter comparison against the iterations alone.
``--runs N`` repeats the fit in N fresh processes (each compiles cold, as a user's first fit does) and
prints one line with the median of each time, the fastest (``*_min_s``: this shared host's speed
moves a fit by 2x and more within minutes, and the minimum is the steadier estimate of the cost
itself, the convention of the other benchmarks), speedups from both, and every run's figures.
Held-out ELBO: 10 E-step sweeps (q(x), q(z)) at the fitted parameters on ``y_test``, then the
guide's ELBO (exact Gaussian terms, ``num_samples``-draw Monte Carlo softmax normaliser), per step.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import jax

# x64 must be set before any array exists, so the flag is read here as well as by argparse below
jax.config.update("jax_enable_x64", "--float32" not in sys.argv)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from scipy.optimize import linear_sum_assignment  # noqa: E402

from navsds.inference.cavi import CAVI  # noqa: E402
from navsds.inference.guides.laplace_em import SLDSGuide  # noqa: E402
from navsds.models.slds import SLDS  # noqa: E402
from navsds.models.slds_transitions import RecurrentOnlyTransitions, RecurrentTransitions  # noqa: E402

#: The data files' ``transitions`` label -> the transitions part they were sampled from.
TRANSITIONS = {"recurrent": RecurrentTransitions, "recurrent_only": RecurrentOnlyTransitions}

# ssm reference figures from /work/shared/bench/README.md: (s per iteration, init s, fit s, ELBO/step, held-out/step)
SSM = {
    "rslds_small_recurrent": (1.185, 8.5, 30.3, -1.207, -1.253),
    "rslds_small_recurrent_only": (1.133, 7.4, 28.1, -1.009, -1.264),
    "rslds_full_recurrent": (11.89, 96.3, 303.5, -0.857, -0.880),
    "rslds_full_recurrent_only": (11.04, 85.4, 282.0, -0.931, -0.958),
}


def recovery(data, state) -> dict:
    """Align the fitted latent frame to the true one (affine least squares of the true x on the
    posterior means), match states by the Hungarian method on the z confusion matrix, and report
    relative errors of the aligned dynamics and the discrete-state accuracy."""
    x_true = data["x_train"].reshape(-1, data["x_train"].shape[-1])
    x_est = np.asarray(state.x_mean).reshape(x_true.shape)
    design = np.concatenate([x_est, np.ones((len(x_est), 1))], 1)
    coef, *_ = np.linalg.lstsq(design, x_true, rcond=None)
    m, c = coef[:-1].T, coef[-1]  # x_true ~ m x_est + c
    z_true = data["z_train"].ravel()
    z_est = np.asarray(jnp.argmax(state.marginals, -1)).ravel()
    k = data["As"].shape[0]
    conf = np.zeros((k, k))
    np.add.at(conf, (z_true, z_est), 1)
    rows, cols = linear_sum_assignment(-conf)
    p = state.params
    m_inv = np.linalg.inv(m)
    a_al = np.einsum("ij,kjl,lm->kim", m, np.asarray(p.A)[cols], m_inv)
    b_al = np.einsum("ij,kj->ki", m, np.asarray(p.b)[cols]) + c - np.einsum("kij,j->ki", a_al, c)
    a_err = np.linalg.norm(a_al - data["As"][rows], axis=(1, 2)) / np.linalg.norm(data["As"][rows], axis=(1, 2))
    b_err = np.linalg.norm(b_al - data["bs"][rows], axis=1) / np.linalg.norm(data["bs"][rows], axis=1)
    x_fit = design @ coef
    return {
        "z_accuracy": float(conf[rows, cols].sum() / conf.sum()),
        "A_rel_err_median": float(np.median(a_err)),
        "A_rel_err_max": float(np.max(a_err)),
        "b_rel_err_median": float(np.median(b_err)),
        "x_r2": float(1 - np.sum((x_true - x_fit) ** 2) / np.sum((x_true - x_true.mean(0)) ** 2)),
    }


TIMES = ("compile_s", "trace_s", "init_s", "navsds_s", "fit_s")


def fresh_runs(argv: list[str], runs: int, ref: tuple | None) -> dict:
    """The fit of ``argv`` (this script's arguments, less ``--runs``) in ``runs`` fresh processes: the
    first run's line with the median of every time in ``TIMES``, the fastest as ``*_min_s``, the
    speedups from both (``ref``: ssm's figures, as in ``SSM``), and each run's times and load average
    under ``runs``."""
    lines = []
    for i in range(runs):
        out = subprocess.run([sys.executable, __file__, *argv], capture_output=True, text=True)
        if out.returncode != 0:
            raise RuntimeError(f"run {i + 1}/{runs} failed (exit {out.returncode}):\n{out.stderr[-3000:]}")
        lines.append(json.loads(out.stdout.strip().splitlines()[-1]))
        print(f"run {i + 1}/{runs}: fit {lines[-1]['fit_s']} s", file=sys.stderr, flush=True)
    timing = lambda k: k in (*TIMES, "load_avg") or "speedup" in k  # noqa: E731
    fits = {json.dumps({k: v for k, v in line.items() if not timing(k)}, sort_keys=True) for line in lines}
    if len(fits) != 1:  # the same seed must give the same fit in every process
        raise RuntimeError(f"the {runs} runs fitted different results: {sorted(fits)}")
    row = dict(lines[0])
    for name in TIMES:
        values = [line[name] for line in lines]
        row[name] = round(float(np.median(values)), 4)
        row[name.replace("_s", "_min_s")] = min(values)
    if ref:
        row["speedup_vs_reference"] = round(ref[0] / row["navsds_s"], 1)
        row["speedup_vs_reference_best"] = round(ref[0] / row["navsds_min_s"], 1)
        row["end_to_end_speedup_vs_reference"] = round((ref[1] + ref[2]) / row["fit_s"], 1)
        row["end_to_end_speedup_vs_reference_best"] = round((ref[1] + ref[2]) / row["fit_min_s"], 1)
        row["fit_speedup_vs_reference"] = round(ref[2] / row["fit_s"], 1)
    row["runs"] = [{k: line[k] for k in (*TIMES, "load_avg")} for line in lines]
    return row


def _without_runs(argv: list[str]) -> list[str]:
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--runs":
            skip = True
        elif not a.startswith("--runs="):
            out.append(a)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", required=True, type=Path)
    ap.add_argument("--iters", type=int, default=25)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--num-samples", type=int, default=4)
    ap.add_argument("--lbfgs-steps", type=int, default=SLDSGuide.lbfgs_steps, help="L-BFGS steps per M-step")
    ap.add_argument(
        "--init-arhmm-iters", type=int, default=SLDSGuide.init_arhmm_iters, help="ARHMM EM iterations at initialisation"
    )
    ap.add_argument("--newton-steps", type=int, default=SLDSGuide.newton_steps, help="Newton steps of q(x) per sweep")
    ap.add_argument("--float32", action="store_true", help="fit in float32 (default float64)")
    ap.add_argument(
        "--compilation-cache",
        type=Path,
        help="JAX's persistent compilation cache in this folder: a second run loads the compiled programs "
        "(compile_s then is tracing plus loading; the first run's compile_s is the cold figure)",
    )
    ap.add_argument("--runs", type=int, default=1, help="fits in fresh processes (median and fastest quoted)")
    args = ap.parse_args()
    if args.runs > 1:
        print(json.dumps(fresh_runs(_without_runs(sys.argv[1:]), args.runs, SSM.get(args.data.stem))))
        return
    if args.compilation_cache is not None:
        jax.config.update("jax_compilation_cache_dir", str(args.compilation_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    data = dict(np.load(args.data))
    kind = str(data["transitions"])
    dtype = jnp.float32 if args.float32 else jnp.float64
    y, y_test = jnp.asarray(data["y_train"], dtype), jnp.asarray(data["y_test"], dtype)
    b, t, n = y.shape
    k, d = data["As"].shape[0], data["As"].shape[1]
    model = SLDS(k, d, n, transitions=TRANSITIONS[kind]())
    guide = SLDSGuide(
        model,
        num_samples=args.num_samples,
        lbfgs_steps=args.lbfgs_steps,
        newton_steps=args.newton_steps,
        init_arhmm_iters=args.init_arhmm_iters,
    )
    key = jax.random.PRNGKey(args.seed)
    # the user's path: CAVI.run, one compiled program (initialisation and sweep); the callback times
    # each sweep (the first call also traces, compiles and initialises)
    durations: dict[str, float] = collections.defaultdict(float)

    def record(event: str, secs: float, **_) -> None:
        durations[event] += secs

    jax.monitoring.register_event_duration_secs_listener(record)
    marks = []

    def mark(i, states, loss):
        jax.block_until_ready(states)
        marks.append(time.perf_counter())

    t_start = time.perf_counter()
    result = CAVI(model, guide).run(key, args.iters, y, progress_bar=False, callback=mark)
    fit_s = marks[-1] - t_start
    state = result.state
    times = np.diff(marks)  # the steady-state sweeps (2nd to last)
    compile_s = durations["/jax/core/compile/backend_compile_duration"]  # XLA
    trace_s = sum(durations[f"/jax/core/compile/{e}_duration"] for e in ("jaxpr_trace", "jaxpr_to_mlir_module"))
    # the first call less its compiling and tracing and one steady sweep: the initialisation
    init_s = marks[0] - t_start - compile_s - trace_s - float(np.median(times))
    elbo = -float(result.losses[-1]) / (b * t)
    # held-out: E-steps at the fitted parameters
    scorer = dataclasses.replace(guide, fixed_params=True)
    hk = jax.random.PRNGKey(args.seed + 1)
    hstate = jax.jit(scorer.init_from_params)(hk, state.params, y_test)
    hupd = jax.jit(scorer.update)
    for _ in range(10):
        hstate = hupd(hstate, y_test)
    held = float(jnp.sum(jax.jit(scorer.sequence_elbo)(hstate, y_test))) / (y_test.shape[0] * t)
    ref = SSM.get(args.data.stem)
    out = {
        "bench": "rslds",
        "case": f"{args.data.stem} laplace-em",
        "sequences": b,
        "steps": t,
        "states": k,
        "latent_dim": d,
        "obs_dim": n,
        "device": jax.devices()[0].platform,
        "dtype": jnp.dtype(dtype).name,
        "compilation_cache": None if args.compilation_cache is None else str(args.compilation_cache),
        "compile_s": round(compile_s, 3),
        "trace_s": round(trace_s, 3),
        "init_s": round(init_s, 3),
        "navsds_s": round(float(np.median(times)), 4),
        "unit": "iteration",
        "fit_s": round(fit_s, 2),
        "baseline": "ssm",
        "baseline_s": None,
        "baseline_reference_s": ref[0] if ref else None,
        "speedup_vs_reference": round(ref[0] / float(np.median(times)), 1) if ref else None,
        "baseline_reference_fit_s": ref[2] if ref else None,
        "fit_speedup_vs_reference": round(ref[2] / fit_s, 1) if ref else None,
        "baseline_reference_end_to_end_s": round(ref[1] + ref[2], 1) if ref else None,
        "end_to_end_speedup_vs_reference": round((ref[1] + ref[2]) / fit_s, 1) if ref else None,
        "elbo_per_step": round(elbo, 4),
        "heldout_elbo_per_step": round(held, 4),
        "heldout_estimator": f"10 E-step sweeps at fitted params; exact Gaussian terms, {args.num_samples}-draw MC "
        "softmax normaliser; held-out ELBO without the parameter prior",
        "baseline_elbo_per_step": ref[3] if ref else None,
        "baseline_heldout_elbo_per_step": ref[4] if ref else None,
        "recovery": recovery(data, state),
        "load_avg": round(os.getloadavg()[0], 1),
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
