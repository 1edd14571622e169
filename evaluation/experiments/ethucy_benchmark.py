"""The ETH/UCY pedestrian benchmark: 8 observed steps, 12 predicted, 2.5 Hz, leave one scene out;
constant velocity, GMM, cGMM and rSLDS scored on the most likely future and the best of 20, per scene
and averaged (protocol and models: :doc:`/evaluation`, "ETH/UCY")."""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from navsds.datasets.ethucy import DT, SCENES, leave_one_out, sequence_windows
from navsds.datasets.sources import SourceReport, iter_scenes
from navsds.datasets.transforms import Frames, to_frame
from navsds.evaluation.metrics import coverage, min_displacement, negative_log_likelihood
from navsds.evaluation.outputs import RunProgress, fingerprint_files, write_csv, write_text
from navsds.evaluation.predictors import (
    ConditionalGMMPredictor,
    ConstantVelocityPredictor,
    GMMPredictor,
    Prediction,
    SLDSPredictor,
    most_likely,
)
from navsds.evaluation.trajectory_splits import TrajectorySet
from navsds.models.slds_transitions import RecurrentTransitions

log = logging.getLogger(__name__)

#: The benchmark's models, in table order: constant velocity, GMM, cGMM, rSLDS.
MODELS = ("CV", "GMM", "cGMM", "rSLDS")
MODES = ("single", "best20")
CSV_COLUMNS = ("scene", "model", "mode", "ADE", "FDE", "NLL", "coverage90")

#: Published ADE / FDE (m) to stand beside ours: (name, mode, ADE, FDE). Trajectron++'s ECCV 2020
#: figures took each track's velocity and acceleration by central differences (``np.gradient``), so the
#: last observed step's velocity used the first future position; its repository's issues #26, #40 and
#: #53 (StanfordASL/Trajectron-plus-plus) record it, and #53 reran best-of-20 with the fixed derivative:
#: per scene 0.67/1.18, 0.18/0.28, 0.30/0.54, 0.25/0.41, 0.18/0.32, whose average is the row below. No
#: fixed most-likely figure is published.
PUBLISHED = (
    ("Linear", "single", 0.79, 1.59),
    ("S-LSTM", "single", 0.72, 1.54),
    ("constant velocity (Schöller et al. 2020)", "single", 0.39, 0.83),
    ("Trajectron++ most likely (sees one future position)", "single", 0.37, 0.95),
    ("Social-GAN 20VP-20", "best20", 0.61, 1.21),
    ("Trajectron++ (sees one future position)", "best20", 0.20, 0.39),
    ("Trajectron++ with the velocity fixed (rerun in its issue #53)", "best20", 0.316, 0.546),
)


@dataclass(frozen=True)
class ETHUCYConfig:
    """Sizes of the benchmark run.

    Attributes:
        obs_len, pred_len: the protocol's 8 observed and 12 predicted steps.
        num_components: K of the GMM and cGMM. num_states: K of the rSLDS.
        num_samples: sampled futures per pedestrian for the rSLDS summary (>= 20: the first 20
            are the best-of-20 draws).
        scenes: the held-out scenes to run.
        hdr_draws: Monte Carlo draws per pedestrian-step for the 90 % coverage
            (:func:`~navsds.evaluation.metrics.coverage`).
        max_train_windows: fit on at most this many training windows, a seeded uniform subsample
            (None: all; a split trains on 20 000 to 40 000).
    """

    obs_len: int = 8
    pred_len: int = 12
    num_components: int = 10
    num_states: int = 5
    gmm_sweeps: int = 100
    gmm_restarts: int = 3
    cgmm_steps: int = 500
    rslds_iters: int = 25
    rslds_restarts: int = 2
    num_samples: int = 300
    summary_components: int = 5
    hdr_draws: int = 2000
    max_train_windows: int | None = None
    seed: int = 0
    scenes: tuple[str, ...] = SCENES
    models: tuple[str, ...] = MODELS

    @classmethod
    def quick(cls, **overrides: Any) -> ETHUCYConfig:
        """A smaller run (fewer components, iterations, samples and coverage draws, and a seeded
        subsample of the training windows) for smoke tests and demos."""
        base = dict(
            num_components=4,
            num_states=3,
            gmm_sweeps=30,
            gmm_restarts=1,
            cgmm_steps=150,
            rslds_iters=6,
            rslds_restarts=1,
            num_samples=60,
            summary_components=3,
            hdr_draws=500,
            max_train_windows=4000,
        )
        base.update(overrides)
        return cls(**base)

    def __post_init__(self) -> None:
        if set(self.models) - set(MODELS):
            raise ValueError(f"models: unknown {sorted(set(self.models) - set(MODELS))}; choose from {MODELS}")
        if set(self.scenes) - set(SCENES):
            raise ValueError(f"scenes: unknown {sorted(set(self.scenes) - set(SCENES))}; choose from {SCENES}")
        if self.num_samples < 20:
            raise ValueError(f"num_samples must be >= 20 for the best-of-20 mode, got {self.num_samples}")
        if self.hdr_draws < 1:
            raise ValueError(f"hdr_draws must be >= 1, got {self.hdr_draws}")
        if self.max_train_windows is not None and self.max_train_windows < 1:
            raise ValueError(f"max_train_windows must be >= 1 or None, got {self.max_train_windows}")


def window_frames(positions: np.ndarray, obs_len: int) -> Frames:
    """Per window [N, T, 2] (metres), the frame of the last observed step: origin [N, 2] at that
    position, yaw [N] along the last observed displacement (the whole observed one when the last is
    zero; 0 when the pedestrian stood still)."""
    last = positions[:, obs_len - 1]
    step = last - positions[:, obs_len - 2]
    whole = last - positions[:, 0]
    direction = np.where((np.linalg.norm(step, axis=-1) > 1e-6)[:, None], step, whole)
    yaw = np.where(np.linalg.norm(direction, axis=-1) > 1e-6, np.arctan2(direction[:, 1], direction[:, 0]), 0.0)
    return Frames(origin=last, yaw=yaw, step=obs_len - 1)


def window_set(
    files: list[Path],
    obs_len: int,
    pred_len: int,
    skip_bad: bool = False,
    report: SourceReport | None = None,
) -> TrajectorySet:
    """Every benchmark window of ``files`` (cut as Social-GAN cuts them) in its own frame
    (:func:`window_frames`), with velocities by differences (m/s) and the cGMM's features (speed, and
    the positions 7 and 4 steps back, in the window's frame). ``skip_bad`` and ``report``: as
    :func:`~navsds.datasets.sources.iter_scenes` takes them (a file that fails to read is skipped and
    listed, instead of stopping the run)."""
    parts = []
    for scene in iter_scenes(files, "ethucy", skip_bad=skip_bad, report=report):
        windows = sequence_windows(scene.tracks, obs_len, pred_len)["positions"]
        if len(windows):
            parts.append(windows)
    if not parts:
        raise ValueError(f"no {obs_len + pred_len}-step window in {[str(f) for f in files]}")
    raw = np.concatenate(parts)
    pos = to_frame(raw, window_frames(raw, obs_len))
    vel = np.concatenate([pos[:, 1:2] - pos[:, :1], pos[:, 1:] - pos[:, :-1]], axis=1) / DT
    speed = np.linalg.norm(pos[:, obs_len - 1] - pos[:, obs_len - 2], axis=-1) / DT
    features = np.column_stack([speed, pos[:, 0], pos[:, obs_len // 2 - 1]])
    return TrajectorySet(pos, vel, features)


def _predictor(name: str, config: ETHUCYConfig) -> Any:
    c = config.obs_len
    if name == "CV":
        return ConstantVelocityPredictor(num_samples=20, context=c)
    if name == "GMM":
        return GMMPredictor(
            config.num_components, "full", config.gmm_sweeps, config.gmm_restarts, fit_from=c, num_samples=20
        )
    if name == "cGMM":
        return ConditionalGMMPredictor(
            config.num_components, config.gmm_sweeps, config.gmm_restarts, config.cgmm_steps, fit_from=c, num_samples=20
        )
    return SLDSPredictor(
        config.num_states,
        RecurrentTransitions(),
        "observed",
        config.rslds_iters,
        config.rslds_restarts,
        config.num_samples,
        config.summary_components,
    )


def score_prediction(
    scene: str,
    model: str,
    prediction: Prediction,
    truth: np.ndarray,
    rng_key: jax.Array,
    hdr_draws: int = 2000,
) -> list[dict[str, Any]]:
    """The rows of one (scene, model): single and best-of-20 ADE / FDE, NLL and 90 % coverage
    (``hdr_draws`` Monte Carlo draws per pedestrian-step)."""
    true = jnp.asarray(truth[:, prediction.first_step :])
    nll = float(jnp.mean(negative_log_likelihood(prediction.mixture, true)))
    cov90 = float(coverage(prediction.mixture, true, levels=(0.9,), rng_key=rng_key, num_draws=hdr_draws)[0.9])
    single = most_likely(prediction)
    err = jnp.linalg.norm(single - true, axis=-1)
    rows = [
        {
            "scene": scene,
            "model": model,
            "mode": "single",
            "ADE": float(jnp.mean(err)),
            "FDE": float(jnp.mean(err[:, -1])),
            "NLL": nll,
            "coverage90": cov90,
        }
    ]
    if prediction.samples is not None:
        min_ade, min_fde = min_displacement(prediction.samples[:, :20], true, 20)
        rows.append(
            {
                "scene": scene,
                "model": model,
                "mode": "best20",
                "ADE": float(jnp.mean(min_ade)),
                "FDE": float(jnp.mean(min_fde)),
                "NLL": nll,
                "coverage90": cov90,
            }
        )
    return rows


def average_rows(rows: list[dict[str, Any]], scenes: tuple[str, ...]) -> list[dict[str, Any]]:
    """The ``avg`` rows: per (model, mode), the plain mean over the scenes that have it."""
    out = []
    keys = sorted({(r["model"], r["mode"]) for r in rows}, key=lambda k: (MODELS.index(k[0]), MODES.index(k[1])))
    for model, mode in keys:
        sel = [r for r in rows if r["model"] == model and r["mode"] == mode and r["scene"] in scenes]
        if len(sel) == len(scenes):
            out.append(
                {
                    "scene": "avg",
                    "model": model,
                    "mode": mode,
                    **{m: float(np.mean([r[m] for r in sel])) for m in CSV_COLUMNS[3:]},
                }
            )
    return out


def write_outputs(
    rows: list[dict[str, Any]], config: ETHUCYConfig, out: Path, data: SourceReport | None = None
) -> list[str]:
    """``ethucy.csv`` and ``ethucy.md`` of ``rows`` (with the ``avg`` rows of the scenes all done), each
    replaced whole; ``data``: what reading the files did, for the notes of ``ethucy.md``."""
    done = tuple(s for s in config.scenes if any(r["scene"] == s for r in rows))
    everything = rows + average_rows(rows, config.scenes)
    write_csv(out / "ethucy.csv", everything, CSV_COLUMNS, float_format=".4f")
    lines = [
        "# ETH/UCY — 8 observed, 12 predicted steps (2.5 Hz), leave one scene out",
        "",
        f"Scenes done: {', '.join(done) or 'none'}. ADE / FDE in metres; NLL nats per step; coverage90 = "
        "share of true positions in the 90 % region."
        + (
            f" Each split trained on a seeded subsample of at most {config.max_train_windows} windows."
            if config.max_train_windows is not None
            else ""
        ),
        "",
        "| scene | model | mode | ADE | FDE | NLL | coverage90 |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in everything:
        lines.append(
            f"| {r['scene']} | {r['model']} | {r['mode']} | {r['ADE']:.3f} | {r['FDE']:.3f} | "
            f"{r['NLL']:.3f} | {r['coverage90']:.3f} |"
        )
    lines += ["", "Published (average over the five scenes, ADE / FDE m):", ""]
    lines += [f"- {name} ({mode}): {ade:.2f} / {fde:.2f}" for name, mode, ade, fde in PUBLISHED]
    lines += [
        "",
        "Trajectron++'s published runs computed the last observed velocity by central differences, which use "
        "the first future position (StanfordASL/Trajectron-plus-plus issues #26, #40, #53); the fixed rerun "
        "is the average of #53's per-scene table. Schöller et al.'s constant velocity cuts windows its own "
        "way; on the Social-GAN windows used here its per-scene table averages 0.52 / 1.14.",
    ]
    if data is not None:
        lines += ["", "Data: " + data.describe()]
    write_text(out / "ethucy.md", "\n".join(lines) + "\n")
    return [str(out / "ethucy.csv"), str(out / "ethucy.md")]


def run_ethucy(
    root: str | os.PathLike[str],
    out_dir: str | os.PathLike[str],
    config: ETHUCYConfig | None = None,
    progress: bool = True,
    skip_bad: bool = False,
    report: SourceReport | None = None,
    resume: bool = False,
    on_model: Callable[[str, str], None] | None = None,
) -> list[dict[str, Any]]:
    """Run the benchmark on the ETH/UCY folder ``root`` (holding ``datasets/``); writes ``ethucy.csv``
    and ``ethucy.md`` to ``out_dir`` after every model (each file replaced whole). Returns the
    per-scene rows.

    Every (scene, model) is a unit of work saved under ``out_dir/.progress/ethucy`` as it finishes;
    with ``resume`` the units an earlier run of the same settings and files finished are read back
    instead of computed, and the outputs are the bytes an uninterrupted run writes (every unit has
    its own seeded keys).

    Args:
        skip_bad: a split file that fails to read is skipped and listed in ``report`` and
            ``ethucy.md`` instead of stopping the run.
        report: filled with what reading the files did (a new one when None).
        on_model: called with (scene, model) before each model computed.

    Raises:
        DataError: a file fails to read (without ``skip_bad``).
        ValueError: ``resume`` on a run of other settings or files.
    """
    config = config or ETHUCYConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    report = SourceReport() if report is None else report
    splits = {scene: leave_one_out(root, scene) for scene in config.scenes}
    used = [f for scene in config.scenes for split in ("train", "test") for f in splits[scene][split]]
    fingerprint = {"run": "ethucy", "config": dataclasses.asdict(config), "files": fingerprint_files(used)}
    units = RunProgress(out, "ethucy", fingerprint, resume)
    rows: list[dict[str, Any]] = []
    key = jax.random.PRNGKey(config.seed)
    bar = tqdm(total=len(config.scenes) * len(config.models), desc="ETH/UCY", unit="model", disable=not progress)
    try:
        for s_index, scene in enumerate(config.scenes):
            files = splits[scene]
            # read even when every model is restored: the report of skipped files stays whole
            train = window_set(files["train"], config.obs_len, config.pred_len, skip_bad, report)
            test = window_set(files["test"], config.obs_len, config.pred_len, skip_bad, report)
            log.info("%s: %d train, %d test windows", scene, train.num_agents, test.num_agents)
            if config.max_train_windows is not None and train.num_agents > config.max_train_windows:
                keep = np.random.default_rng([config.seed, s_index]).choice(
                    train.num_agents, config.max_train_windows, replace=False
                )
                train = train.subset(np.sort(keep))
                log.info("%s: fitting on a seeded subsample of %d train windows", scene, train.num_agents)
            for m_index, name in enumerate(config.models):
                bar.set_postfix_str(f"{scene} {name}")
                unit = f"{scene}-{name}"
                if units.done(unit):
                    rows += units.load(unit)[0]
                else:
                    if on_model is not None:
                        on_model(scene, name)
                    k = jax.random.fold_in(jax.random.fold_in(key, s_index), m_index)
                    k_fit, k_pred, k_score = jax.random.split(k, 3)
                    predictor = _predictor(name, config)
                    fitted = predictor.fit(train, k_fit)
                    prediction = predictor.predict(fitted, test, config.obs_len, k_pred)
                    scored = score_prediction(scene, name, prediction, test.positions, k_score, config.hdr_draws)
                    units.save(unit, scored)
                    rows += scored
                write_outputs(rows, config, out, report)
                bar.update()
    finally:
        bar.close()
    if units.restored:
        log.info("resumed: %d of %d models read back from %s", units.restored, bar.total, units.folder)
    return rows
