"""How well beliefs about hidden pedestrians match the truth: the occlusion benchmark's metrics.

Per method and scene, from its :class:`~navsds.evaluation.occlusion_baselines.SlotBeliefs` and the
scene's :class:`~navsds.evaluation.slot_labels.SlotLabels`: existence calibration (Brier, log loss), the
position belief the step before a hidden pedestrian is revealed, GOSPA, false-alarm mass, commit
earliness. Each metric is a ``(sum, count)`` pair so that scenes pool raw terms. The definitions:
``docs/models/occlusion.rst``, "The occlusion benchmark".
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import linear_sum_assignment

from navsds.evaluation.occlusion_baselines import SlotBeliefs
from navsds.evaluation.slot_labels import SlotLabels

METRICS = (
    "brier",
    "log_loss",
    "reveal_error",
    "reveal_nll",
    "reveal_missed",
    "gospa",
    "false_alarm_mass",
    "commit_earliness",
    "false_commit_slots",
    "targets",
    "revealed",
    "unslotted",
)
#: Metrics summed (not averaged) over scenes.
COUNT_METRICS = frozenset({"reveal_missed", "false_commit_slots", "targets", "revealed", "unslotted"})
#: P(I_m) above which a slot counts as committed.
COMMIT = 0.9
#: The clip of P(I_m) in the log loss.
EPS = 1e-6
GOSPA_C, GOSPA_P = 2.0, 1.0


def gospa(estimates: np.ndarray, truth: np.ndarray, c: float = GOSPA_C, p: float = GOSPA_P) -> float:
    """GOSPA with alpha = 2 between point sets ``estimates`` [n, 2] and ``truth`` [k, 2] (metres)::

        (min over partial assignments g of sum_{(i, j) in g} d_ij^p + c^p / 2 (n + k - 2 |g|))^(1/p),

    assigned pairs limited to ``d_ij < c``. Computed as the optimal assignment under the cost
    ``min(d, c)^p`` (a pair at d >= c costs c^p, the same as leaving both unassigned) plus
    ``c^p / 2`` per point left over by the size difference.
    """
    estimates, truth = np.asarray(estimates, float).reshape(-1, 2), np.asarray(truth, float).reshape(-1, 2)
    n, k = len(estimates), len(truth)
    if n == 0 or k == 0:
        return float((c**p / 2 * (n + k)) ** (1 / p))
    d = np.linalg.norm(estimates[:, None] - truth[None], axis=-1)
    cost = np.minimum(d, c) ** p
    rows, cols = linear_sum_assignment(cost)
    return float((cost[rows, cols].sum() + c**p / 2 * abs(n - k)) ** (1 / p))


def _gauss_nll(x: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> float:
    """-log N(x; mean, cov) in 2-D (nats)."""
    d = x - mean
    return float(0.5 * (d @ np.linalg.solve(cov, d) + np.log(np.linalg.det(cov)) + 2 * np.log(2 * np.pi)))


def belief_scores(
    beliefs: SlotBeliefs,
    labels: SlotLabels,
    positions: np.ndarray,
    valid: np.ndarray,
    reveal: dict[int, int],
    belief_before_report: bool = True,
) -> dict[str, tuple[float, float]]:
    """Every metric of ``METRICS`` as ``(sum, count)`` (:func:`metric_value` turns it into the value).

    Args:
        beliefs: the method's beliefs over T steps.
        labels: the scene's slot labels.
        positions: [P, T, 2] the true positions of ``labels.truth.pedestrian_index`` (metres).
        valid: [P, T] bool, their valid steps.
        reveal: target row (of P) -> its reveal step (its first report).
        belief_before_report: whether the method holds any belief about a pedestrian before its first
            report (the occlusion-unaware tracker does not: its reveal terms count as missed).
    """
    t_count = beliefs.p.shape[0]
    ok, occupied, target = labels.valid, labels.occupied, labels.target
    ped = np.asarray(labels.truth.pedestrian_index)
    y = occupied[ok].astype(float)
    pv = beliefs.p[:, ok]
    pc = np.clip(pv, EPS, 1 - EPS)
    s: dict[str, tuple[float, float]] = {
        "brier": (float(np.sum((pv - y) ** 2)), pv.size),
        "log_loss": (float(-np.sum(y * np.log(pc) + (1 - y) * np.log(1 - pc))), pv.size),
        "false_alarm_mass": (float(np.sum(beliefs.p[:, ok & ~occupied])), t_count),
        "false_commit_slots": (float(np.sum((beliefs.p[:, ok & ~occupied] > COMMIT).any(0))), 1),
        "targets": (float(target.sum()), 1),
        "revealed": (float(len(reveal)), 1),
        "unslotted": (float(np.sum(target & (labels.slot_of < 0))), 1),
    }
    err, nll, early, missed = [], [], [], 0
    for i, r in reveal.items():
        m = beliefs.gets.get(int(ped[i]), -1)
        if m < 0:
            missed += 1
            continue
        committed = np.flatnonzero(beliefs.p[:, m] > COMMIT)
        if committed.size:
            early.append(float(committed[0] - r))
        if not belief_before_report:
            missed += 1  # it claims a slot only at the report: no belief at r - 1
            continue
        x = positions[i, r - 1]
        err.append(float(np.linalg.norm(beliefs.mean[r - 1, m] - x)))
        nll.append(_gauss_nll(x, beliefs.mean[r - 1, m], beliefs.cov[r - 1, m]))
    # averaged over the caught ones; metric_value makes it +inf where targets were revealed but none caught
    s["reveal_error"] = (float(np.sum(err)), len(err))
    s["reveal_nll"] = (float(np.sum(nll)), len(nll))
    s["reveal_missed"] = (float(missed), 1)
    s["commit_earliness"] = (float(np.sum(early)), len(early))
    g = [gospa(beliefs.mean[t][ok & (beliefs.p[t] > 0.5)], positions[target & valid[:, t], t]) for t in range(t_count)]
    s["gospa"] = (float(np.sum(g)), t_count)
    return s


def metric_value(metric: str, total: float, count: float, revealed: float) -> float:
    """The value of a metric from its pooled ``(total, count)`` and the ``revealed`` targets: the total
    for a count, ``+inf`` for a reveal metric where targets were revealed and none caught, else the mean
    (NaN with nothing to average)."""
    if metric in COUNT_METRICS:
        return total
    if metric in ("reveal_error", "reveal_nll") and not count and revealed:
        return math.inf  # targets were revealed and the method held a belief about none of them
    return total / count if count else math.nan
