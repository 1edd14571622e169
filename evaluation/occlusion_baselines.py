"""Beliefs about hidden pedestrians without the slot filter: the occlusion benchmark's baselines.

- ``unaware``: an occlusion-unaware tracker: ``P(I_m) = 0`` until a pedestrian is reported, then the
  slot it claims has ``P = 1`` and its mean is the latest report;
- ``fixed_prior``: every slot keeps its t = 0 prior until a pedestrian is reported (no negative
  evidence); a report claims a slot as for ``unaware``.

Both identify reports perfectly: at a pedestrian's first report it claims the unclaimed valid slot
whose t = 0 prior gives the report the smallest squared Mahalanobis distance, within the gate.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import numpy as np

from navsds.evaluation.slot_labels import GATE, mahalanobis2

Baseline = Literal["unaware", "fixed_prior"]


class SlotBeliefs(NamedTuple):
    """One method's per-step beliefs over the M slots.

    Attributes:
        p: [T, M] P(I_m = 1).
        mean: [T, M, 2] metres, cov: [T, M, 2, 2] m^2: the position belief given I_m = 1.
        gets: scene agent -> the slot that gets it (its claim; a revealed target absent: none).
    """

    p: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    gets: dict[int, int]


def claims(
    reports: dict[int, list[tuple[int, np.ndarray]]], prior_mean: np.ndarray, prior_cov: np.ndarray, valid: np.ndarray
) -> dict[int, tuple[int, int]]:
    """Agent -> (slot, first report step) under the claim rule (module docstring), in report order;
    ``reports`` as :func:`~navsds.evaluation.slot_labels.agent_reports`, the t = 0 priors ``prior_mean``
    [M, 2], ``prior_cov`` [M, 2, 2] and ``valid`` [M]."""
    free = valid.copy()
    out: dict[int, tuple[int, int]] = {}
    order = sorted(reports, key=lambda a: reports[a][0][0])
    for a in order:
        t0, y = reports[a][0]
        d2 = np.where(free, mahalanobis2(y, prior_mean, prior_cov), np.inf)
        m = int(np.argmin(d2))
        if d2[m] <= GATE:
            free[m] = False
            out[a] = (m, t0)
    return out


def baseline_beliefs(
    kind: Baseline,
    reports: dict[int, list[tuple[int, np.ndarray]]],
    prior: tuple[np.ndarray, np.ndarray, np.ndarray],
    valid: np.ndarray,
    t_count: int,
    obs_std: float,
) -> SlotBeliefs:
    """The ``kind`` baseline's beliefs (module docstring) over ``t_count`` steps from the ``reports``,
    the t = 0 ``prior`` (p [M], mean [M, 2], cov [M, 2, 2]) and ``valid`` [M]; a claimed slot's
    covariance is ``obs_std^2 I`` (metres)."""
    if kind not in ("unaware", "fixed_prior"):
        raise ValueError(f"kind must be 'unaware' or 'fixed_prior', got {kind!r}")
    p0, mean0, cov0 = prior
    m_count = len(p0)
    start = np.where(valid, p0, 0.0) if kind == "fixed_prior" else np.zeros(m_count)
    p = np.broadcast_to(start, (t_count, m_count)).copy()
    mean = np.broadcast_to(mean0, (t_count, m_count, 2)).copy()
    cov = np.broadcast_to(cov0, (t_count, m_count, 2, 2)).copy()
    gets = {}
    for a, (m, t0) in claims(reports, mean0, cov0, valid).items():
        gets[a] = m
        p[t0:, m] = 1.0
        cov[t0:, m] = obs_std**2 * np.eye(2)
        for t, y in reports[a]:
            mean[t:, m] = y  # hold the latest report until the next one
    return SlotBeliefs(p, mean, cov, gets)
