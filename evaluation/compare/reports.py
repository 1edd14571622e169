"""The comparison's reports: the table as Markdown and CSV, and the -ELBO against time and
iterations as a figure (:func:`write_outputs` writes all three)."""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import NullFormatter

from navsds.evaluation.compare.results import COLUMNS, ComparisonResult


def _cell(value: Any) -> str:
    if isinstance(value, float):
        if math.isnan(value):
            return "n/a"
        return f"{value:.4g}" if abs(value) < 1e5 else f"{value:.6g}"
    return str(value)


def format_markdown(result: ComparisonResult) -> str:
    """The comparison table as Markdown ("n/a" where an algorithm has no such score; the notes
    column says why), with the run's settings above it."""
    rows = result.table()
    cols = [c for c in rows[0] if c != "objective"] if rows else []
    cfg = result.config
    lines = [
        f"## Inference comparison: {result.model}",
        "",
        f"seed {cfg['seed']}, train {cfg['train_size']}, test {cfg['test_size']}, device {cfg['devices']}; "
        "times in seconds, compile apart from run; losses in nats (lower is better), "
        "heldout_ll and elpd_loo in nats (higher is better)",
        "",
        "| " + " | ".join(cols) + " |",
        "|" + "|".join("---" for _ in cols) + "|",
    ]
    for row in rows:
        lines.append("| " + " | ".join(_cell(row[c]).replace("|", "/") for c in cols) + " |")
    lines += ["", "Objectives:"] + [f"- {r['algorithm']}: {r['objective']}" for r in rows if r["objective"]]
    return "\n".join(lines) + "\n"


def write_csv(result: ComparisonResult, path: str | os.PathLike[str]) -> Path:
    """The table as CSV (empty cells where a score is missing)."""
    rows = result.table()
    path = Path(path)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]) if rows else list(COLUMNS))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()})
    return path


def plot_elbo(result: ComparisonResult, path: str | os.PathLike[str]) -> Path:
    """-ELBO (each algorithm's own loss) against run time and against iterations, one line per VI
    algorithm; point estimates (MAP-EM, AutoDelta: -log p(data, θ̂), not a bound) dashed. Saves a PNG."""
    fig, (ax_t, ax_i) = plt.subplots(1, 2, figsize=(11, 4.5))
    finals, firsts = [], []
    for r in result.results:
        if r.trace_loss.size == 0:
            continue
        style = "--" if r.method == "map_em" or "AutoDelta" in r.objective else "-"
        ax_t.plot(r.trace_seconds, r.trace_loss, style, marker="o", ms=3, label=r.algorithm)
        losses = r.losses
        if r.method == "svi" and losses.size > 50:
            # one-particle SVI losses are noisy: a running mean over 2 % of the run shows the trend
            width = losses.size // 50
            losses = np.convolve(losses, np.ones(width) / width, mode="valid")
        ax_i.plot(np.arange(r.losses.size - losses.size + 1, r.losses.size + 1), losses, style, lw=1, label=r.algorithm)
        finals.append(float(np.nanmin(r.trace_loss)))
        firsts.append(float(r.trace_loss[0]))
    if finals:
        # the first steps of SVI can be far above the end; keep the endgame readable
        low, high = min(finals), max(max(firsts), max(finals))
        pad = 0.05 * (high - low) + 1e-9
        for ax in (ax_t, ax_i):
            ax.set_ylim(low - pad, high + pad)
    ax_t.set_xlabel("run time, compilation excluded (s)")
    ax_i.set_xlabel("iteration (SVI: running mean)")
    for ax in (ax_t, ax_i):
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())  # minor labels of a log axis collide
        ax.set_ylabel("-ELBO (nats)")
        ax.grid(alpha=0.3)
    if finals:
        ax_i.legend(fontsize=8)
    else:
        ax_t.text(0.5, 0.5, "no VI algorithm in this comparison", ha="center", transform=ax_t.transAxes)
    fig.suptitle(f"{result.model}: -ELBO against time and iterations (dashed: MAP, -log p(data, θ̂))")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def write_outputs(result: ComparisonResult, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """Writes ``compare_<model>.csv``, ``compare_<model>.md`` and ``compare_<model>_elbo.png`` into
    ``out_dir`` (created); returns their paths by kind ("csv", "markdown", "plot")."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"compare_{result.model}"
    md = out / f"{stem}.md"
    md.write_text(format_markdown(result))
    return {
        "csv": write_csv(result, out / f"{stem}.csv"),
        "markdown": md,
        "plot": plot_elbo(result, out / f"{stem}_elbo.png"),
    }
