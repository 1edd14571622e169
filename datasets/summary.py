"""Counting what a data set holds: scenes, time step, steps, agents per type, the scenes occlusion
reasoning can use, and the files skipped as unreadable."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from typing import Any

import numpy as np

from navsds.datasets.scene_checks import REASON_KEYS, occlusion_problem
from navsds.datasets.sources import SourceReport
from navsds.datasets.types import Scene


def summarize(scenes: Iterable[Scene], report: SourceReport | None = None) -> dict[str, Any]:
    """Counts over ``scenes``, consumed one at a time (a stream of any length).

    Args:
        report: the :class:`~navsds.datasets.sources.SourceReport` the stream fills (read once the
            stream is consumed), for the files skipped as unreadable; None for generated scenes.

    Returns:
        A dict of counts,
        ``{"scenes": n, "dt": seconds, "steps": most steps in a scene, "types": {type: {"agents": a,
        "fully_valid": f}}, "occlusion": {"usable": u, "no_ego": k, ...}, "skipped_bad": [{"path",
        "reason", "scenes_read"}, ...]}``, with types as the sources name them (lower-case; the ego
        counts under its own type), ``fully_valid`` the agents valid at every step of their scene and
        ``occlusion`` the scenes :func:`~navsds.datasets.scene_checks.occlusion_problem` passes and,
        per reason, those it rules out. ``dt`` is a number when every scene shares it, else the
        sorted list of the distinct values.
    """
    n = 0
    steps = 0
    dts: set[float] = set()
    agents: Counter[str] = Counter()
    full: Counter[str] = Counter()
    occlusion: Counter[str] = Counter()
    for scene in scenes:
        tracks = scene.tracks
        n += 1
        steps = max(steps, tracks.num_steps)
        dts.add(round(tracks.dt, 6))
        kinds, counts = np.unique(tracks.types.astype(str), return_counts=True)
        agents.update(dict(zip(kinds.tolist(), counts.tolist(), strict=True)))
        fully = tracks.fully_valid()
        kinds, counts = np.unique(tracks.types[fully].astype(str), return_counts=True)
        full.update(dict(zip(kinds.tolist(), counts.tolist(), strict=True)))
        problem = occlusion_problem(scene)
        occlusion["usable" if problem is None else REASON_KEYS[problem]] += 1
    dt: float | list[float] | None
    dt = None if not dts else (dts.pop() if len(dts) == 1 else sorted(dts))
    return {
        "scenes": n,
        "dt": dt,
        "steps": steps,
        "types": {t: {"agents": agents[t], "fully_valid": full[t]} for t in sorted(agents)},
        "occlusion": {"usable": occlusion["usable"], **{k: occlusion[k] for k in REASON_KEYS.values() if occlusion[k]}},
        "skipped_bad": [] if report is None else report.to_dict()["skipped_bad"],
    }


def format_summary(summary: dict[str, Any], title: str = "") -> str:
    """The summary as a small plain-text table."""
    dt = summary["dt"]
    if dt is None:
        dt_text = "-"
    else:
        dt_text = ", ".join(f"{d:g}" for d in (dt if isinstance(dt, list) else [dt])) + " s"
    lines = [title] if title else []
    lines.append(f"scenes: {summary['scenes']}   steps: {summary['steps']}   dt: {dt_text}")
    width = max([len("type"), *map(len, summary["types"])])
    lines.append(f"{'type':<{width}}  {'agents':>8}  {'fully valid':>11}")
    for name, row in summary["types"].items():
        lines.append(f"{name:<{width}}  {row['agents']:>8}  {row['fully_valid']:>11}")
    total_a = sum(r["agents"] for r in summary["types"].values())
    total_f = sum(r["fully_valid"] for r in summary["types"].values())
    lines.append(f"{'all':<{width}}  {total_a:>8}  {total_f:>11}")
    occlusion = dict(summary["occlusion"])
    usable = occlusion.pop("usable")
    why = "; ".join(f"{k.replace('_', ' ')}: {v}" for k, v in occlusion.items())
    lines.append(f"usable for occlusion reasoning: {usable} of {summary['scenes']}" + (f" ({why})" if why else ""))
    skipped = summary["skipped_bad"]
    if skipped:
        lines.append(f"skipped as unreadable (--skip-bad): {len(skipped)}")
        lines += [f"  {s['path']}: {s['reason']}" for s in skipped]
    return "\n".join(lines)
