"""The ETH/UCY benchmark runner: window frames, the constant-velocity baseline against its published
per-scene numbers (which checks the protocol end to end on the real files), and the output files."""

from __future__ import annotations

import csv
import shutil

import jax
import numpy as np
import pytest

from navsds.datasets.ethucy import leave_one_out
from navsds.datasets.transforms import to_frame
from navsds.evaluation.experiments import ethucy_benchmark
from navsds.evaluation.experiments.ethucy_benchmark import (
    CSV_COLUMNS,
    ETHUCYConfig,
    average_rows,
    run_ethucy,
    window_frames,
    window_set,
)
from navsds.evaluation.predictors import ConstantVelocityPredictor, most_likely
from navsds.evaluation.trajectory_splits import TrajectorySet


@pytest.fixture(scope="module")
def eth_ucy(shared_data):
    return shared_data("eth_ucy")


def test_a_window_frame_puts_the_last_observation_at_the_origin_heading_along_x():
    t = np.arange(20.0)
    heading = 0.7
    track = np.stack([3.0 + t * np.cos(heading), -2.0 + t * np.sin(heading)], -1)[None]
    frames = window_frames(track, 8)
    np.testing.assert_allclose(frames.origin[0], track[0, 7])
    np.testing.assert_allclose(frames.yaw[0], heading)
    local = to_frame(track, frames)
    np.testing.assert_allclose(local[0, 7], 0.0, atol=1e-12)
    np.testing.assert_allclose(local[0, :, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(local[0, 19, 0], 12.0)
    standing = np.repeat(track[:, :1], 20, axis=1)
    assert window_frames(standing, 8).yaw[0] == 0.0  # no direction: unrotated, no NaN


def test_constant_velocity_is_exact_on_straight_lines_and_fits_its_spread():
    t = np.arange(20.0)
    pos = np.stack([t * 0.5, np.zeros(20)], -1)[None].repeat(3, 0)
    data = TrajectorySet(pos, np.gradient(pos, axis=1))
    cv = ConstantVelocityPredictor(num_samples=20)
    spread = cv.fit(data, jax.random.PRNGKey(0))
    assert spread == pytest.approx(0.0, abs=1e-12)
    pred = cv.predict(0.1, data, 8, jax.random.PRNGKey(0))
    np.testing.assert_allclose(np.asarray(most_likely(pred)), pos[:, 8:], atol=1e-12)
    # the spread grows linearly with the horizon: h * s per axis
    np.testing.assert_allclose(np.asarray(pred.mixture.covariances[0, :, 0, 0, 0]), (0.1 * np.arange(1, 13)) ** 2)
    assert pred.samples.shape == (3, 20, 12, 2)


def test_constant_velocity_reproduces_the_published_per_scene_numbers(eth_ucy):
    # Schöller et al. 2020 (constant velocity, last two observed positions), ADE per scene:
    # hotel 0.32, univ 0.52, zara1 0.43, zara2 0.32; ETH FDE 2.28. Ours must land within 0.02 m.
    published_ade = {"hotel": 0.32, "univ": 0.52, "zara1": 0.43, "zara2": 0.32}
    cv = ConstantVelocityPredictor()
    for scene, ade in published_ade.items():
        test = window_set(leave_one_out(eth_ucy, scene)["test"], 8, 12)
        pred = cv.predict(0.1, test, 8, jax.random.PRNGKey(0))
        err = np.linalg.norm(np.asarray(most_likely(pred)) - test.positions[:, 8:], axis=-1)
        assert err.mean() == pytest.approx(ade, abs=0.02), scene
    test = window_set(leave_one_out(eth_ucy, "eth")["test"], 8, 12)
    err = np.linalg.norm(
        np.asarray(most_likely(cv.predict(0.1, test, 8, jax.random.PRNGKey(0)))) - test.positions[:, 8:], axis=-1
    )
    assert err[:, -1].mean() == pytest.approx(2.28, abs=0.06)


def test_the_average_row_needs_every_scene():
    rows = [
        {"scene": s, "model": "CV", "mode": "single", "ADE": v, "FDE": 2 * v, "NLL": 0.0, "coverage90": 0.9}
        for s, v in (("eth", 1.0), ("hotel", 0.5))
    ]
    avg = average_rows(rows, ("eth", "hotel"))
    assert avg == [
        {"scene": "avg", "model": "CV", "mode": "single", "ADE": 0.75, "FDE": 1.5, "NLL": 0.0, "coverage90": 0.9}
    ]
    assert average_rows(rows, ("eth", "hotel", "univ")) == []


def test_the_runner_writes_every_model_and_mode_for_a_scene(eth_ucy, tmp_path):
    # 100 coverage draws per pedestrian-step instead of 500: coverage is only checked to be finite here
    config = ETHUCYConfig.quick(
        scenes=("hotel",), gmm_sweeps=10, cgmm_steps=60, rslds_iters=3, num_samples=40, hdr_draws=100
    )
    rows = run_ethucy(eth_ucy, tmp_path, config, progress=False)
    with open(tmp_path / "ethucy.csv", newline="") as f:
        written = list(csv.DictReader(f))
    assert tuple(written[0].keys()) == CSV_COLUMNS
    keys = {(r["scene"], r["model"], r["mode"]) for r in written}
    for model in ("CV", "GMM", "cGMM", "rSLDS"):
        for mode in ("single", "best20"):
            assert ("hotel", model, mode) in keys and ("avg", model, mode) in keys
    by = {(r["model"], r["mode"]): r for r in rows}
    for r in rows:
        assert np.isfinite([r["ADE"], r["FDE"], r["NLL"], r["coverage90"]]).all()
    # the best of 20 draws beats the single most likely future
    for model in ("CV", "GMM", "cGMM", "rSLDS"):
        assert by[(model, "best20")]["ADE"] < by[(model, "single")]["ADE"], model
    # every model learned something: its best of 20 beats 1 m on hotel (constant velocity: 0.32 single);
    # the unconditional GMM's single most likely future is one fixed path in the heading frame (often
    # "stand still"), so only the conditioned models' single guesses are held to that bound
    assert all(by[(m, "best20")]["ADE"] < 1.0 for m in ("CV", "GMM", "cGMM", "rSLDS"))
    assert all(by[(m, "single")]["ADE"] < 1.0 for m in ("CV", "cGMM", "rSLDS"))
    md = (tmp_path / "ethucy.md").read_text()
    assert "Trajectron++" in md
    assert "subsample of at most 4000 windows" in md  # the quick run fits on a subsample of hotel's 29 152


def test_the_training_subsample_is_seeded_and_of_the_asked_size(eth_ucy, tmp_path, monkeypatch):
    seen = []

    class Recording(ConstantVelocityPredictor):
        def fit(self, train, rng_key):
            seen.append(train.positions)
            return super().fit(train, rng_key)

    monkeypatch.setattr(ethucy_benchmark, "ConstantVelocityPredictor", Recording)
    for seed in (0, 0, 1):
        run_ethucy(
            eth_ucy,
            tmp_path,
            ETHUCYConfig(scenes=("hotel",), models=("CV",), max_train_windows=500, seed=seed),
            progress=False,
        )
    assert [len(p) for p in seen] == [500, 500, 500]
    np.testing.assert_array_equal(seen[0], seen[1])
    assert not np.array_equal(seen[0], seen[2])
    everything = window_set(leave_one_out(eth_ucy, "hotel")["train"], 8, 12).positions
    # the windows are the split's own, each once
    rows = {w.tobytes() for w in everything}
    assert all(w.tobytes() in rows for w in seen[0]) and len({w.tobytes() for w in seen[0]}) == 500


def test_bad_settings_are_named():
    with pytest.raises(ValueError, match="models"):
        ETHUCYConfig(models=("CV", "LSTM"))
    with pytest.raises(ValueError, match="num_samples"):
        ETHUCYConfig(num_samples=10)
    with pytest.raises(ValueError, match="hdr_draws"):
        ETHUCYConfig(hdr_draws=0)
    with pytest.raises(ValueError, match="max_train_windows"):
        ETHUCYConfig(max_train_windows=0)


def test_a_broken_split_file_stops_the_run_or_is_skipped_and_reported(eth_ucy, tmp_path, capsys):
    from navsds.cli import main

    root = tmp_path / "eth_ucy"
    shutil.copytree(eth_ucy / "datasets" / "hotel", root / "datasets" / "hotel")
    broken = root / "datasets" / "hotel" / "train" / "crowds_zara01_train.txt"
    lines = broken.read_text().splitlines(keepends=True)
    broken.write_text("".join(lines[:175]) + "1750.0\t3.0\tnan\t2.0\n")  # a bad row after 175 real ones
    args = ["ethucy", "--data", str(root), "--scenes", "hotel", "--models", "CV", "--out", str(tmp_path / "out")]
    assert main(args) == 2
    assert f"{broken}: record 176: field 'x': non-finite value" in capsys.readouterr().err
    assert main([*args, "--skip-bad"]) == 3
    md = (tmp_path / "out" / "ethucy.md").read_text()
    assert "1 skipped as unreadable (--skip-bad):" in md and f"{broken}: record 176" in md
    written = {(r["scene"], r["mode"]) for r in csv.DictReader(open(tmp_path / "out" / "ethucy.csv", newline=""))}
    assert ("hotel", "single") in written
