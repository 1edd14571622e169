"""ETH/UCY pedestrian trajectories in the Social-GAN text format (one scene per file, 2.5 Hz, gaps
kept as steps nobody is valid at), and the benchmark's windows and leave-one-scene-out splits
(:doc:`/data`)."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from navsds.datasets.errors import DataError
from navsds.datasets.types import AgentTracks, Scene, check_grid, make_tracks

logger = logging.getLogger(__name__)

#: Seconds per step: the files keep every 10th frame of 25 fps video.
DT = 0.4

#: The column names, in file order, as DataError fields.
COLUMNS = ("frame_id", "ped_id", "x", "y")

#: The five test scenes of the leave-one-scene-out protocol (folder names under ``datasets/``).
SCENES = ("eth", "hotel", "univ", "zara1", "zara2")

SPLITS = ("train", "val", "test")


def is_source(path: Path) -> bool:
    """Whether ``path`` looks like an ETH/UCY text file: a regular ``*.txt`` file.

    By name alone (documentation such as ``README.txt`` is passed over by the rule of
    :func:`navsds.datasets.sources.pass_over_reason`): a ``.txt`` that is empty or not four numbers
    a row is claimed all the same and refused by :func:`read_source` with the line that fails.
    """
    path = Path(path)
    return path.suffix.lower() == ".txt" and path.is_file()


def _parse_rows(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The numeric rows of ``path`` as ([R, 4] float64, [R] 1-based line numbers).

    Blank lines are skipped (files end with a newline, some with a blank line); every other line
    must hold exactly 4 numbers.
    """
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise DataError(path, f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    lines = text.splitlines()
    tokens = [line.split() for line in lines]
    counts = np.fromiter((len(t) for t in tokens), dtype=np.int64, count=len(tokens))
    keep = np.flatnonzero(counts > 0)
    if keep.size == 0:
        raise DataError(path, "empty file: no (frame, pedestrian) rows")
    wrong = keep[counts[keep] != 4]
    if wrong.size:
        i = int(wrong[0])
        n = int(counts[i])
        # A short row names its first missing column; a long one the last column it should end at.
        name = COLUMNS[n] if n < 4 else COLUMNS[3]
        raise DataError(
            path,
            f"expected 4 tab/space-separated numbers (frame_id ped_id x y), got {n}: {lines[i]!r}",
            record=i + 1,
            field=name,
        )
    kept = [tokens[i] for i in keep]
    try:
        data = np.array(kept, dtype=np.float64)
    except ValueError:
        # Only on bad input: find the first token that is not a number, to name line and column.
        for i, row in zip(keep, kept, strict=True):
            for j, tok in enumerate(row):
                try:
                    float(tok)
                except ValueError:
                    raise DataError(path, f"not a number: {tok!r}", record=int(i) + 1, field=COLUMNS[j]) from None
        raise  # pragma: no cover - numpy refused a row that float() accepts
    bad = ~np.isfinite(data)
    if bad.any():
        r, j = np.argwhere(bad)[0]
        raise DataError(
            path,
            f"non-finite value {data[r, j]!r} ({int(bad.sum())} in the file)",
            record=int(keep[r]) + 1,
            field=COLUMNS[j],
        )
    return data, keep + 1


def _frame_stride(path: Path, frames: np.ndarray, unique: np.ndarray, lines: np.ndarray) -> int:
    """The frame step of the annotation grid: the most common difference of the sorted unique
    frame ids (10 in every benchmark file). Raises if any frame id is off that grid."""
    if unique.size < 2:
        return 1
    diffs = np.diff(unique)
    values, counts = np.unique(diffs, return_counts=True)
    stride = float(values[np.argmax(counts)])
    if stride != round(stride):
        r = int(np.flatnonzero(frames != np.round(frames))[0]) if (frames != np.round(frames)).any() else 0
        raise DataError(
            path,
            f"frame ids step by {stride:g}, not a whole number of frames",
            record=int(lines[r]),
            field="frame_id",
        )
    # The grid is anchored at the first frame; whole-number floats make the modulus exact.
    off = np.remainder(frames - unique[0], stride) != 0
    if off.any():
        r = int(np.flatnonzero(off)[0])
        raise DataError(
            path,
            f"frame id {frames[r]:g} is not on the annotation grid {unique[0]:g} + k*{stride:g}",
            record=int(lines[r]),
            field="frame_id",
        )
    return round(stride)


def read_source(path: Path) -> Iterator[Scene]:
    """The one scene of an ETH/UCY text file.

    The scene's tracks have one agent per pedestrian id (sorted numerically; ``ids`` are the ids
    as integer strings, "1", "2", ...), type "pedestrian", ``dt`` = 0.4 s, and one step per frame
    stride from the first to the last annotated frame: frame ``f`` is step
    ``(f - first_frame) / stride``. Positions are the file's x, y in metres; velocities and
    headings are differentiated by :func:`make_tracks`. No ego, map, extents or tracks-to-predict.

    Raises:
        DataError: naming the file, the 1-based line number (``record``) and the column
            (``field``: "frame_id", "ped_id", "x", "y") of a row without 4 numbers, a non-finite
            value, a non-integer pedestrian id, a frame id off the grid or a duplicated
            (frame, pedestrian) row; or an empty file.
    """
    path = Path(path)
    data, lines = _parse_rows(path)
    frames, peds, xy = data[:, 0], data[:, 1], data[:, 2:4]

    frac = peds != np.round(peds)
    if frac.any():
        r = int(np.flatnonzero(frac)[0])
        raise DataError(path, f"pedestrian id {peds[r]!r} is not an integer", record=int(lines[r]), field="ped_id")

    unique_frames = np.unique(frames)
    stride = _frame_stride(path, frames, unique_frames, lines)
    ped_ids, agent = np.unique(peds, return_inverse=True)
    span = np.rint((frames - unique_frames[0]) / stride)
    last = int(np.argmax(span))
    # a stray frame id far off the others would make a grid of empty steps too big to allocate
    check_grid(path, int(lines[last]), ped_ids.size, span[last] + 1, "frame_id")
    steps = span.astype(np.int64)
    num_steps = int(steps.max()) + 1

    num_agents = ped_ids.size
    cell = agent * num_steps + steps
    order = np.argsort(cell, kind="stable")
    repeated = np.flatnonzero(cell[order][1:] == cell[order][:-1])
    if repeated.size:
        first, second = order[repeated[0]], order[repeated[0] + 1]
        raise DataError(
            path,
            f"pedestrian {peds[second]:g} appears twice in frame {frames[second]:g} (also at line {int(lines[first])})",
            record=int(lines[second]),
            field="ped_id",
        )

    positions = np.zeros((num_agents, num_steps, 2))
    valid = np.zeros((num_agents, num_steps), dtype=bool)
    positions[agent, steps] = xy
    valid[agent, steps] = True
    tracks = make_tracks(
        source=path,
        record=None,
        positions=positions,
        valid=valid,
        types=["pedestrian"] * num_agents,
        ids=[str(int(p)) for p in ped_ids],
        dt=DT,
        known_types=("pedestrian",),
    )
    logger.debug(
        "%s: %d rows, %d pedestrians, %d steps (%d annotated frames, stride %d)",
        path,
        len(data),
        num_agents,
        num_steps,
        unique_frames.size,
        stride,
    )
    yield Scene(id=path.stem, tracks=tracks, source=os.fspath(path))


def leave_one_out(root: str | os.PathLike[str], scene: str) -> dict[str, list[Path]]:
    """The train / val / test files of the leave-one-``scene``-out split.

    Args:
        root: the ``eth_ucy`` folder (holding ``datasets/``) or the ``datasets`` folder itself.
        scene: the held-out scene, one of :data:`SCENES`.

    Returns:
        ``{"train": [...], "val": [...], "test": [...]}``, each a sorted list of ``.txt`` paths
        under ``<datasets>/<scene>/<split>/``.
    """
    if scene not in SCENES:
        raise ValueError(f"unknown ETH/UCY scene {scene!r}; choose one of {', '.join(SCENES)}")
    root = Path(root)
    base = root / "datasets" if (root / "datasets" / scene).is_dir() else root
    folder = base / scene
    if not folder.is_dir():
        raise FileNotFoundError(f"no split folder {scene!r} under {root} (nor under {root / 'datasets'})")
    out: dict[str, list[Path]] = {}
    for split in SPLITS:
        files = sorted((folder / split).glob("*.txt"))
        if not files:
            raise FileNotFoundError(f"no .txt files in {folder / split}")
        out[split] = files
    return out


def sequence_windows(
    tracks: AgentTracks, obs_len: int = 8, pred_len: int = 12, min_peds: int = 2
) -> dict[str, np.ndarray]:
    """Windows of the benchmark protocol: ``obs_len + pred_len`` consecutive annotated frames.

    Same semantics as Social-GAN / Social-STGCNN's ``TrajectoryDataset`` (skip 1): the window
    slides one by one over the sorted *annotated* frames (steps where some pedestrian is valid),
    so a window may jump over a gap of empty frames; a pedestrian enters a window only if it is
    annotated in every one of its frames; a window is kept if at least ``min_peds`` pedestrians
    enter it. Their ``min_ped=1`` keeps windows with *more than* one pedestrian, so the default
    here is ``min_peds=2``: the standard benchmark protocol.
    (They also round coordinates to 4 decimals; this does not.)

    Args:
        tracks: one scene's tracks, as :func:`read_source` builds them.

    Returns:
        ``positions`` [N, obs_len + pred_len, 2] metres, ``agent_index`` [N] (into ``tracks``),
        ``start_step`` [N] (the step of the window's first frame; equal values share a window),
        one row per (window, pedestrian), sorted by window then agent.
    """
    seq_len = obs_len + pred_len
    if obs_len < 1 or pred_len < 1:
        raise ValueError(f"obs_len and pred_len must be positive, got {obs_len}, {pred_len}")
    annotated = np.flatnonzero(tracks.valid.any(axis=0))
    num_windows = annotated.size - seq_len + 1
    if num_windows <= 0:
        return {
            "positions": np.zeros((0, seq_len, 2)),
            "agent_index": np.zeros(0, dtype=np.int64),
            "start_step": np.zeros(0, dtype=np.int64),
        }
    ok = tracks.valid[:, annotated]  # [A, F]
    # Present in all seq_len frames from window w  <=>  the count over [w, w + seq_len) is full.
    csum = np.concatenate([np.zeros((ok.shape[0], 1), np.int64), np.cumsum(ok, axis=1)], axis=1)
    full = (csum[:, seq_len:] - csum[:, :num_windows]) == seq_len  # [A, W]
    keep_window = full.sum(axis=0) >= min_peds
    full &= keep_window[None, :]
    window, agent = np.nonzero(full.T)  # window-major, agents ascending
    frame_steps = annotated[window[:, None] + np.arange(seq_len)[None, :]]  # [N, seq_len]
    return {
        "positions": tracks.positions[agent[:, None], frame_steps],
        "agent_index": agent.astype(np.int64),
        "start_step": annotated[window].astype(np.int64),
    }
