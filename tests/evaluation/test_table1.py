"""The Table 1 runner: the protocol (horizons, padding; the selection and split are
tests/evaluation/test_trajectory_splits.py), the output files and their format, and that an
interrupted run keeps what it finished."""

from __future__ import annotations

import csv
from dataclasses import replace

import jax
import numpy as np
import pytest

from navsds.cli import main
from navsds.datasets import iter_scenes
from navsds.datasets.summary import summarize
from navsds.datasets.synthetic import generate_scenes
from navsds.evaluation.experiments.table1 import (
    CSV_COLUMNS,
    METRICS,
    MODELS,
    Table1Config,
    padded_prediction,
    run_table1,
)
from navsds.evaluation.predictors import GMMPredictor
from navsds.evaluation.trajectory_splits import split_agents


@pytest.fixture(scope="module")
def scenes():
    return generate_scenes(8, seed=0)


@pytest.fixture(scope="module")
def quick_run(scenes, tmp_path_factory):
    out = tmp_path_factory.mktemp("table1")
    # The scenes and fit settings of notebook 02's run, so the vehicles' fits are the same programs and
    # whichever of the two runs second loads them from the run's compilation cache (measured: the
    # fixture 118 s cold, 87 s after the notebook). 100 coverage draws per agent-step instead of 500:
    # the tests read coverage as a share in [0, 1], and the draws were a fifth of the fixture's time.
    config = Table1Config.quick(
        gmm_sweeps=15, gmm_restarts=1, cgmm_steps=60, rslds_iters=3, num_samples=40, summary_iters=5, hdr_draws=100
    )
    return run_table1(scenes, out, config, title="test", progress=False), out, config


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def test_every_context_is_padded_to_one_horizon_with_the_predicted_steps_marked(scenes):
    split = split_agents(scenes, "vehicle", Table1Config())
    fitted = GMMPredictor(3, "diag", sweeps=5, restarts=1).fit(split.train, jax.random.PRNGKey(0))
    n = split.test.num_agents
    for context in (1, 10, 50):
        pred = GMMPredictor(3, "diag").predict(fitted, split.test, context, jax.random.PRNGKey(0))
        assert pred.mixture.weights.shape[1] == 91 - context
        mix, valid = padded_prediction(pred, 91, n + 2, 4)
        assert mix.means.shape == (n + 2, 90, 4, 2)
        # index h is step h + 1: exactly the predicted steps of the real agents are marked
        assert valid[:n, context - 1 :].all() and not valid[:n, : context - 1].any() and not valid[n:].any()
        np.testing.assert_allclose(np.asarray(mix.weights).sum(-1), 1.0)
        assert np.all(np.asarray(mix.weights)[:, :, 3] == 0.0)  # the padded component
        # the GMM's step-50 marginal is the same whatever the context
        if context == 1:
            step50 = np.asarray(mix.means[:n, 49])
        np.testing.assert_allclose(np.asarray(mix.means[:n, 49]), step50)
    with pytest.raises(ValueError, match="cannot pad"):
        padded_prediction(pred, 91, n - 1, 4)


def test_the_run_writes_the_long_csv_with_every_model_metric_and_horizon(quick_run):
    _, out, _ = quick_run
    rows = read_csv(out / "table1.csv")
    assert tuple(rows[0].keys()) == CSV_COLUMNS
    keys = {(r["agent_type"], r["model"], r["metric"], r["horizon"]) for r in rows}
    expected = {
        (a, m, k, h) for a in ("vehicle", "pedestrian") for m in MODELS for k in METRICS for h in ("paper", "common")
    }
    assert keys == expected and len(rows) == len(expected)
    for r in rows:
        assert np.isfinite(float(r["value"])), r
        assert int(r["n_train"]) > int(r["n_test"]) > 0
    cov = [float(r["value"]) for r in rows if r["metric"] == "coverage90"]
    assert all(0.0 <= c <= 1.0 for c in cov)


def test_the_markdown_table_has_a_block_per_type_and_horizon(quick_run):
    _, out, _ = quick_run
    md = (out / "table1.md").read_text()
    for block in ("## vehicles — horizon paper", "## vehicles — horizon common", "## pedestrians — horizon paper"):
        assert block in md
    assert "| metric | GMM | cGMM | rSLDS-ro | rSLDS | rSLDS-c10 | rSLDS-c50 |" in md
    assert md.count("| coverage90 |") == 4


def test_figures_are_written_and_not_empty(quick_run):
    result, out, _ = quick_run
    for kind in ("ade_by_step", "calibration", "fans"):
        for agent in ("vehicle", "pedestrian"):
            path = out / f"{kind}_{agent}.png"
            assert path.exists() and path.stat().st_size > 10_000, path
    assert str(out / "fans_vehicle.png") in result.files


def test_a_longer_context_helps_the_rslds_on_the_common_horizon(quick_run):
    # rSLDS-c50 has seen the first 5 s; on steps 50..90 it must beat the rSLDS that saw one step
    result, _, _ = quick_run
    value = {(r["agent_type"], r["model"], r["metric"], r["horizon"]): r["value"] for r in result.rows}
    for agent in ("vehicle", "pedestrian"):
        assert value[(agent, "rSLDS-c50", "ADE", "common")] < value[(agent, "rSLDS", "ADE", "common")]


def test_an_interrupted_run_keeps_the_finished_models(scenes, tmp_path):
    def stop(agent_type, model):
        if model == "rSLDS-ro":
            raise KeyboardInterrupt

    config = Table1Config.quick(agent_types=("pedestrian",), models=("GMM", "rSLDS-ro"), gmm_sweeps=5)
    with pytest.raises(KeyboardInterrupt):
        run_table1(scenes, tmp_path, config, progress=False, on_model=stop)
    rows = read_csv(tmp_path / "table1.csv")
    assert {r["model"] for r in rows} == {"GMM"}
    assert "| ADE |" in (tmp_path / "table1.md").read_text()


def test_bad_input_is_a_clear_error(scenes, tmp_path):
    with pytest.raises(ValueError, match="unknown"):
        Table1Config(models=("GMM", "LSTM"))
    with pytest.raises(ValueError, match="common_start"):
        Table1Config(common_start=20)
    with pytest.raises(ValueError, match="hdr_draws"):
        Table1Config(hdr_draws=0)
    slow = [replace(scenes[0], tracks=replace(scenes[0].tracks, dt=0.4))]
    with pytest.raises(ValueError, match="time step"):
        run_table1(slow, tmp_path, Table1Config.quick(), progress=False)


def test_cli_runs_on_synthetic_scenes(tmp_path, capsys):
    code = main(
        [
            "table1",
            "--quick",
            "--scenes",
            "6",
            "--out",
            str(tmp_path),
            "--seed",
            "2",
            "--models",
            "GMM",
            "--agent-types",
            "pedestrian",
        ]
    )
    assert code == 0
    out = capsys.readouterr().out
    assert "## pedestrians — horizon paper" in out and "table1.csv" in out
    assert (tmp_path / "table1.csv").exists()


# --- data without an ego, and files skipped as unreadable (issue 30) -------------------------------


@pytest.fixture
def nocturne_folder(shared_data, tmp_path, nocturne_layout):
    """The four real WOMD scenarios in Nocturne's layout (no ego, no ids), and a broken copy."""
    import json

    folder = tmp_path / "nocturne"
    folder.mkdir()
    for path in sorted(shared_data("womd_gpudrive_json").glob("*.json")):
        (folder / path.name).write_text(json.dumps(nocturne_layout(json.loads(path.read_text()), path.name)))
    (folder / "zz_cut.json").write_bytes((folder / path.name).read_bytes()[:1000])
    return folder


@pytest.mark.real_data
def test_scenes_without_an_ego_serve_table1_and_the_skipped_file_is_reported(
    nocturne_folder, shared_data, tmp_path, capsys
):
    out = tmp_path / "t1"
    args = ["table1", "--data", str(nocturne_folder), "--out", str(out), "--quick", "--agent-types", "vehicle"]
    # the cGMM conditions on the ego's frame: refused up front, naming the scenes and why
    assert main([*args, "--skip-bad", "--models", "GMM", "cGMM"]) == 2
    err = capsys.readouterr().err
    assert "the cGMM conditions on" in err and "4 of 4 scenes have none" in err and "no ego track" in err
    assert not (out / "table1.csv").exists()
    # without --skip-bad the broken file stops the run; with it, the run is done (exit 3) and says which
    assert main([*args, "--models", "rSLDS"]) == 2
    assert "zz_cut.json" in capsys.readouterr().err
    assert main([*args, "--models", "rSLDS", "--skip-bad"]) == 3
    rows = read_csv(out / "table1.csv")
    assert {r["model"] for r in rows} == {"rSLDS"} and all(np.isfinite(float(r["value"])) for r in rows)
    # every vehicle valid at all 91 steps in the GPUDrive originals: none lost with the ego and ids
    originals = summarize(iter_scenes(shared_data("womd_gpudrive_json")))["types"]["vehicle"]["fully_valid"]
    assert int(rows[0]["n_train"]) + int(rows[0]["n_test"]) == originals == 88
    md = (out / "table1.md").read_text()
    assert "Data: 4 scenes from 5 data files; 1 skipped as unreadable (--skip-bad):" in md
    assert f"{nocturne_folder / 'zz_cut.json'}: malformed JSON" in md
