"""The occlusion benchmark: on synthetic scene 0 (pedestrian 14 hidden ahead of a parked car steps out
at step 43) the slot filter is better calibrated than the fixed prior and has a belief at reveal the
unaware tracker lacks; the outputs' format; skipped scenes; the figures written; the cross-fitted prior."""

import csv
import math

import numpy as np
import pytest
from PIL import Image

from navsds.datasets.synthetic import generate_scene
from navsds.datasets.types import Scene, make_tracks
from navsds.evaluation import slot_labels
from navsds.evaluation.experiments import occlusion_benchmark as occlusion
from navsds.evaluation.experiments.occlusion_benchmark import CSV_COLUMNS, METHODS, run_occlusion
from navsds.evaluation.occlusion_metrics import METRICS


def _cars_only(ego: bool) -> Scene:
    """The ego (or, without ``ego``, an unmarked vehicle) driving past a parked car; no pedestrians."""
    steps, dt = 30, 0.1
    t = np.arange(steps) * dt
    positions = np.stack(
        [np.stack([-30 + 8 * t, np.full(steps, -1.75)], -1), np.broadcast_to([10.0, -4.6], (steps, 2))]
    )
    tracks = make_tracks(
        source="test",
        record=0,
        positions=positions,
        valid=np.ones((2, steps), bool),
        types=["vehicle", "vehicle"],
        ids=["ego", "car"],
        dt=dt,
        velocities=np.gradient(positions, dt, axis=1),
        headings=np.zeros((2, steps)),
        extents=np.array([[4.5, 1.9, 1.6], [4.5, 1.9, 1.6]]),
        ego_index=0 if ego else None,
    )
    return Scene(id=f"cars-{'ego' if ego else 'no-ego'}", tracks=tracks)


@pytest.fixture(scope="module")
def result(tmp_path_factory):
    out = tmp_path_factory.mktemp("occlusion")
    rows = run_occlusion([_cars_only(ego=False), _cars_only(ego=True), generate_scene(0, 0)], out, progress=False)
    values = {(r["scene"], r["method"], r["metric"]): r["value"] for r in rows}
    return out, rows, values


def test_slots_beat_the_fixed_prior_on_calibration_and_unaware_at_reveal(result):
    _, _, v = result
    scene = "synthetic-0-0000"
    for metric in ("brier", "log_loss"):
        assert v[(scene, "slots", metric)] < v[(scene, "fixed_prior", metric)]
    assert v[(scene, "fixed_prior", "brier")] == pytest.approx(0.2445, abs=0.01)  # P stays ~0.48 everywhere
    assert v[(scene, "slots", "targets")] == 2
    assert v[(scene, "slots", "revealed")] == 2
    # unaware holds no belief before a report: +inf, the slot filter has one metres from the truth
    assert math.isinf(v[(scene, "unaware", "reveal_error")]) and math.isinf(v[(scene, "unaware", "reveal_nll")])
    assert v[(scene, "slots", "reveal_error")] < 5.0 and math.isfinite(v[(scene, "slots", "reveal_nll")])
    # the slot that gets pedestrian 14 commits at its reveal step; the baselines commit at the report
    assert v[(scene, "slots", "commit_earliness")] <= 0
    assert v[(scene, "fixed_prior", "commit_earliness")] == 0 and v[(scene, "unaware", "commit_earliness")] == 0
    # the fixed prior keeps ~0.48 on every empty slot; the filter's negative evidence removes most of it
    assert v[(scene, "slots", "false_alarm_mass")] < 0.5 * v[(scene, "fixed_prior", "false_alarm_mass")]
    assert v[(scene, "unaware", "false_alarm_mass")] == 0
    for method in METHODS:
        assert v[("all", method, "brier")] == pytest.approx(v[(scene, method, "brier")])  # one scene scored


def test_csv_columns_method_names_and_skipped_scenes(result):
    out, rows, v = result
    with open(out / "occlusion.csv", newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == CSV_COLUMNS == ("scene", "method", "metric", "value")
        read = list(reader)
    assert len(read) == len(rows)
    assert {r["method"] for r in read} == {"slots", "unaware", "fixed_prior", "all"}
    assert METHODS == ("slots", "unaware", "fixed_prior")
    assert {r["scene"] for r in read} == {"all", "synthetic-0-0000"}
    assert {r["metric"] for r in read if r["method"] != "all"} == set(METRICS)
    assert v[("all", "all", "skipped_no_ego")] == 1
    assert v[("all", "all", "skipped_no_pedestrians")] == 1
    assert v[("all", "all", "scenes_scored")] == 1
    md = (out / "occlusion.md").read_text()
    assert "## overall" in md and "## synthetic-0-0000" in md and "| brier |" in md


def test_the_belief_figure_and_its_animation_are_written(result):
    out, _, _ = result
    png = out / "slot_beliefs.png"
    assert png.exists() and png.stat().st_size > 20_000
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with Image.open(out / "slot_beliefs.gif") as im:
        assert im.format == "GIF" and im.n_frames == 91  # every step of the 91-step scene
    assert not list(out.glob("*.tmp*"))  # written whole, then renamed


def test_a_fitted_existence_prior_comes_from_the_other_half_of_the_scenes(tmp_path, monkeypatch):
    scenes = [_cars_only(ego=True), generate_scene(0, 0), generate_scene(1, 0)]
    model = occlusion.default_model()
    used = {}
    score = occlusion.score_scene

    def recording(scene, scene_model, methods):
        used[scene.id] = scene_model.pedestrians.prior_exists
        return score(scene, scene_model, methods)

    monkeypatch.setattr(occlusion, "score_scene", recording)
    rows = run_occlusion(scenes, tmp_path, model=model, prior_exists="fit", progress=False, figure=False)
    v = {(r["scene"], r["method"], r["metric"]): r["value"] for r in rows}
    # the scene without pedestrians is in no fold; the two scorable ones go even, odd, and each is
    # filtered with the other's occupancy rate
    even, odd = slot_labels.occupancy_rate(scenes[2:], model)[0], slot_labels.occupancy_rate(scenes[1:2], model)[0]
    assert even != odd
    assert used == {scenes[1].id: even, scenes[2].id: odd}
    assert v["all", "all", "prior_exists_even"] == even and v["all", "all", "prior_exists_odd"] == odd
    assert v["all", "all", "skipped_no_pedestrians"] == 1 and v["all", "all", "scenes_scored"] == 2


@pytest.mark.parametrize(("prior", "message"), [("mean", "prior_exists must be"), ("fit", "at least 2 scenes")])
def test_a_bad_existence_prior_is_refused(tmp_path, prior, message):
    with pytest.raises(ValueError, match=message):
        run_occlusion([generate_scene(0, 0), _cars_only(ego=True)], tmp_path, prior_exists=prior, progress=False)
