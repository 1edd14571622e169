"""What a comparison produces: one :class:`AlgorithmResult` per algorithm (its fit's record and
scores), gathered in a :class:`ComparisonResult` with the table's columns."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Table columns, in order (the task metric's column is named by the model, see
#: :attr:`~navsds.evaluation.compare.registry.ModelSpec.task_metric_name`).
COLUMNS = (
    "algorithm",
    "method",
    "objective",
    "seed",
    "status",
    "iterations",
    "compile_s",
    "run_s",
    "loss_own",
    "neg_elbo_mc",
    "neg_elbo_mc_se",
    "log_evidence_is",
    "heldout_ll",
    "task_metric",
    "psis_khat",
    "elpd_loo",
    "loo_khat_max",
    "rhat_max",
    "ess_bulk_min",
    "num_draws",
    "notes",
)


@dataclass
class AlgorithmResult:
    """One algorithm's fit and scores (the scores are defined in :doc:`/evaluation`, "Comparing
    inference algorithms").

    Attributes:
        algorithm, method, seed: what ran; ``seed`` is the comparison's seed (each algorithm's key
            is derived from it and the algorithm's name).
        status: "ok" or "skipped" (``notes`` says why).
        objective: the ELBO / sampler the fit used, in words.
        iterations: sweeps, SVI steps, or NUTS iterations per chain (warmup + samples).
        compile_s, run_s: compilation (and one-off setup) apart from steady-state running, seconds.
        scores: the numeric table columns (NaN where the algorithm has none; ``notes`` says why).
        trace_iterations, trace_seconds, trace_loss: [C] the own loss at each checkpoint against
            iterations and run seconds since the start (init included, compilation not).
        losses: [iterations] the own loss after every iteration (VI only).
        draws: site -> [S, ...] posterior draws ([1, ...] for a point estimate).
        arviz: the arviz DataTree of the draws (posterior, log_likelihood, sample_stats), or None.
        notes: reasons for missing scores, the objective used, skips.
    """

    algorithm: str
    method: str
    seed: int
    status: str = "ok"
    objective: str = ""
    iterations: int = 0
    compile_s: float = float("nan")
    run_s: float = float("nan")
    scores: dict[str, float] = field(default_factory=dict)
    trace_iterations: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    trace_seconds: np.ndarray = field(default_factory=lambda: np.zeros(0))
    trace_loss: np.ndarray = field(default_factory=lambda: np.zeros(0))
    losses: np.ndarray = field(default_factory=lambda: np.zeros(0))
    draws: dict[str, np.ndarray] = field(default_factory=dict)
    arviz: Any = None
    notes: list[str] = field(default_factory=list)

    def row(self) -> dict[str, Any]:
        """The table row: :data:`~navsds.evaluation.compare.results.COLUMNS` (numbers NaN where missing)."""
        out: dict[str, Any] = {
            "algorithm": self.algorithm,
            "method": self.method,
            "objective": self.objective,
            "seed": self.seed,
            "status": self.status,
            "iterations": self.iterations,
            "compile_s": self.compile_s,
            "run_s": self.run_s,
        }
        for col in COLUMNS:
            if col not in out and col != "notes":
                out[col] = self.scores.get(col, float("nan"))
        out["notes"] = "; ".join(self.notes)
        return out


@dataclass
class ComparisonResult:
    """What :func:`~navsds.evaluation.compare.runner.run_comparison` returns.

    Attributes:
        model: the registry name.
        results: one :class:`AlgorithmResult` per algorithm, in the order run.
        task_metric_name: the name of the task-metric column (e.g. "ade").
        config: the run's settings (seed, steps, sizes), for the record.
    """

    model: str
    results: list[AlgorithmResult]
    task_metric_name: str
    config: dict[str, Any]

    def table(self) -> list[dict[str, Any]]:
        """One row per algorithm, columns :data:`~navsds.evaluation.compare.results.COLUMNS` with
        ``task_metric`` renamed to the model's name."""
        rows = []
        for r in self.results:
            row = r.row()
            rows.append({(self.task_metric_name if k == "task_metric" else k): v for k, v in row.items()})
        return rows

    def __getitem__(self, algorithm: str) -> AlgorithmResult:
        for r in self.results:
            if r.algorithm == algorithm:
                return r
        raise KeyError(f"no algorithm {algorithm!r} in this comparison (have {[r.algorithm for r in self.results]})")
