"""`navsds occlusion validate` and `scan`: thin formatting over the library functions, under either
visibility model."""

import json

import pytest

from navsds.cli import main

AV2_LOG = "argoverse2/sensor/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"


@pytest.mark.real_data
def test_validate_json_has_the_confusion_keys(capsys, shared_data):
    assert main(["occlusion", "validate", str(shared_data(AV2_LOG)), "--reach", "20", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"tp", "fp", "tn", "fn", "accuracy", "balanced_accuracy", "n_boxes"} <= set(out)
    assert out["n_boxes"] == 7251 and out["reach"] == 20.0


@pytest.mark.real_data
def test_validate_with_line_of_sight_hides_more_of_the_log(capsys, shared_data):
    results = {}
    for visibility in ("los", "polygons"):
        assert main(["occlusion", "validate", str(shared_data(AV2_LOG)), "--visibility", visibility, "--json"]) == 0
        results[visibility] = json.loads(capsys.readouterr().out)
    los, polygons = results["los"], results["polygons"]
    assert los["n_boxes"] == polygons["n_boxes"] == 7251
    assert los["visibility"].startswith("LineOfSight") and los["reach"] is None
    # eq. 2's shadows have no far end: it catches most lidar-empty boxes, and calls many seen ones hidden
    assert los["tp"] > 5 * polygons["tp"] and los["fp"] > 4 * polygons["fp"]
    assert los["tp"] + los["fn"] == polygons["tp"] + polygons["fn"]  # the same lidar labels


def test_validate_refuses_a_reach_for_line_of_sight(capsys, tmp_path):
    assert main(["occlusion", "validate", str(tmp_path), "--visibility", "los", "--reach", "10"]) == 2
    assert "--reach applies to --visibility polygons" in capsys.readouterr().err


@pytest.mark.real_data
def test_validate_text_prints_the_matrix(capsys, shared_data):
    assert main(["occlusion", "validate", str(shared_data(AV2_LOG))]) == 0
    text = capsys.readouterr().out
    assert "model hidden" in text and "balanced accuracy" in text and "pedestrian" in text


@pytest.mark.real_data
def test_validate_refuses_a_source_without_lidar_labels(capsys, shared_data):
    assert main(["occlusion", "validate", str(shared_data("womd_gpudrive_json"))]) == 2
    assert "num_interior_pts" in capsys.readouterr().err


@pytest.mark.real_data
def test_scan_prints_a_row_per_scene(capsys, shared_data):
    assert main(["occlusion", "scan", str(shared_data("womd_gpudrive_json"))]) == 0
    text = capsys.readouterr().out
    assert "db4edc9bd0c9d18c" in text and "133 <- 5 @37" in text


def test_missing_path_is_a_clear_error(capsys, tmp_path):
    assert main(["occlusion", "scan", str(tmp_path / "nope")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_occlusion_run_writes_the_benchmark_tables(tmp_path, capsys):
    from navsds.cli import main

    assert main(["occlusion", "run", "--scenes", "1", "--out", str(tmp_path)]) == 0
    wrote = capsys.readouterr().out.splitlines()[-1]
    # synthetic scene 0 has a revealed hidden pedestrian: both figures of it
    for name in ("occlusion.csv", "occlusion.md", "slot_beliefs.png", "slot_beliefs.gif"):
        assert str(tmp_path / name) in wrote
    header = (tmp_path / "occlusion.csv").read_text().splitlines()[0]
    assert header == "scene,method,metric,value"
    assert (tmp_path / "occlusion.md").exists()


@pytest.mark.parametrize("value", ["1.5", "0", "often"])
def test_occlusion_run_refuses_a_bad_existence_prior(capsys, value):
    with pytest.raises(SystemExit):
        main(["occlusion", "run", "--prior-exists", value])
    assert "--prior-exists" in capsys.readouterr().err
