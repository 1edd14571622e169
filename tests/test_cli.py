"""`navsds data summary` prints the counts of summarize(), as text or one JSON object."""

import json
import logging
import shutil

import pytest

from navsds.cli import main
from navsds.datasets.summary import summarize
from navsds.datasets.synthetic import generate_scenes


def test_summary_without_a_path_counts_the_embedded_synthetic_set(capsys):
    assert main(["data", "summary", "--json", "--scenes", "3", "--seed", "4"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed == summarize(generate_scenes(3, seed=4))
    assert printed["scenes"] == 3 and printed["dt"] == 0.1 and printed["steps"] == 91
    assert set(printed["types"]) == {"vehicle", "pedestrian"}


def test_text_summary_has_a_row_per_type_and_a_total(capsys):
    assert main(["data", "summary", "--scenes", "2"]) == 0
    out = capsys.readouterr().out
    assert "scenes: 2" in out and "pedestrian" in out and "vehicle" in out and "all" in out


def test_a_missing_path_is_a_clear_error_not_a_traceback(capsys, tmp_path):
    assert main(["data", "summary", str(tmp_path / "nope")]) == 2
    assert "no such file or directory" in capsys.readouterr().err


# --- every folder of the real data: the counts of its SOURCE.md ------------------------------------


def _summary(capsys, path) -> dict:
    assert main(["data", "summary", str(path), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def _agents(summary: dict) -> dict[str, int]:
    return {t: row["agents"] for t, row in summary["types"].items()}


def _fully_valid(summary: dict) -> int:
    return sum(row["fully_valid"] for row in summary["types"].values())


@pytest.mark.real_data
def test_summary_of_womd_scenario_proto(capsys, shared_data):
    s = _summary(capsys, shared_data("womd_scenario_proto"))
    assert (s["scenes"], s["dt"], s["steps"]) == (3, 0.1, 91)
    # tracks (veh/ped/cyc): 70/10/3 + 189/68/0 + 119/8/1 (tf.Example slots)
    assert _agents(s) == {"vehicle": 378, "pedestrian": 86, "cyclist": 4}
    # fully valid: 24 (21 veh, 3 ped) + 13 (9 veh, 4 ped) + 20
    assert _fully_valid(s) == 57
    assert s["types"]["pedestrian"]["fully_valid"] >= 7


@pytest.mark.real_data
def test_summary_of_womd_gpudrive_json(capsys, shared_data):
    s = _summary(capsys, shared_data("womd_gpudrive_json"))
    assert (s["scenes"], s["dt"], s["steps"]) == (4, 0.1, 91)
    # objects (veh/ped/cyc): 98/2/0 + 54/8/0 + 68/12/1 + 15/0/0
    assert _agents(s) == {"vehicle": 235, "pedestrian": 22, "cyclist": 1}
    assert _fully_valid(s) == 31 + 23 + 33 + 5


@pytest.mark.real_data
def test_summary_of_argoverse2(capsys, shared_data):
    s = _summary(capsys, shared_data("argoverse2"))
    assert (s["scenes"], s["dt"], s["steps"]) == (2, 0.1, 156)
    # motion scenario: 32 vehicle (the AV among them), 12 pedestrian, 4 riderless_bicycle, 8 static,
    # 2 background; sensor log: REGULAR_VEHICLE 47, PEDESTRIAN 38, BOLLARD 41, CONSTRUCTION_CONE 6,
    # SIGN 6, BUS 3, BOX_TRUCK 2, LARGE_VEHICLE 1, TRUCK 1, BICYCLE 1, plus the ego (a vehicle)
    assert _agents(s) == {
        "vehicle": 32 + 1, "pedestrian": 12 + 38, "riderless_bicycle": 4, "static": 8, "background": 2,
        "regular_vehicle": 47, "bollard": 41, "construction_cone": 6, "sign": 6, "bus": 3,
        "box_truck": 2, "large_vehicle": 1, "truck": 1, "bicycle": 1,
    }


@pytest.mark.real_data
def test_summary_of_nuscenes_scenarionet(capsys, shared_data):
    s = _summary(capsys, shared_data("nuscenes_mini_scenarionet"))
    assert (s["scenes"], s["dt"], s["steps"]) == (6, 0.1, 201)
    # per scene VEHICLE / PEDESTRIAN / CYCLIST / CONE / BARRIER (the ego is a VEHICLE track)
    assert _agents(s) == {
        "vehicle": 24 + 61 + 28 + 111 + 22 + 39,
        "pedestrian": 60 + 46 + 12 + 7 + 2 + 11,
        "cyclist": 6 + 7 + 1 + 0 + 1 + 1,
        "traffic_cone": 71 + 8 + 0 + 23 + 5 + 0,
        "traffic_barrier": 65 + 0 + 16 + 0 + 0 + 1,
    }


@pytest.mark.real_data
def test_summary_of_eth_ucy_full_scene_files(capsys, shared_data):
    s = _summary(capsys, shared_data("eth_ucy") / "datasets" / "raw" / "all_data")
    assert (s["scenes"], s["dt"]) == (8, 0.4)
    # pedestrian ids per file: 360 + 389 + 148 + 204 + 137 + 415 + 434 + 118
    assert _agents(s) == {"pedestrian": 2205}


# --- every path accounted for (issue 30): errors, skips and exit codes -----------------------------


@pytest.fixture
def gpudrive_copy(shared_data, tmp_path):
    """A folder with one real GPUDrive scenario and a copy of it cut short (a broken download)."""
    folder = tmp_path / "scenes"
    folder.mkdir()
    shutil.copyfile(shared_data("womd_gpudrive_json") / "tfrecord-00002-of-01000_407.json", folder / "good.json")
    (folder / "broken.json").write_bytes((folder / "good.json").read_bytes()[:20])
    (folder / "SOURCE.md").write_text("# where these come from\n")
    return folder


@pytest.mark.real_data
@pytest.mark.parametrize("extra", [[], ["--format", "womd-json"]], ids=["auto", "womd-json"])
def test_summary_of_a_broken_json_is_an_error_naming_it(capsys, gpudrive_copy, extra):
    # before: "scenes: 0" and exit 0, for a malformed and for an empty file alike
    for name, text in (("broken.json", None), ("empty.json", "")):
        path = gpudrive_copy / name
        if text is not None:
            path.write_text(text)
        assert main(["data", "summary", str(path), *extra]) == 2
        captured = capsys.readouterr()
        assert captured.out == "" and f"navsds: error: {path}: " in captured.err


@pytest.mark.real_data
def test_summary_of_a_folder_with_a_broken_file_fails_and_skip_bad_reports_it(capsys, gpudrive_copy):
    # before: 1 scene and exit 0, with no word about the broken file
    assert main(["data", "summary", str(gpudrive_copy), "--json"]) == 2
    assert "broken.json: malformed JSON" in capsys.readouterr().err
    assert main(["data", "summary", str(gpudrive_copy), "--json", "--skip-bad"]) == 3
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["scenes"] == 1 and summary["types"] == {"vehicle": {"agents": 15, "fully_valid": 5}}
    (skipped,) = summary["skipped_bad"]
    assert skipped["path"] == str(gpudrive_copy / "broken.json") and skipped["reason"].startswith("malformed JSON")
    assert "skipped 1 unreadable file" in captured.err
    assert main(["data", "summary", str(gpudrive_copy), "--skip-bad"]) == 3
    text = capsys.readouterr().out
    assert "skipped as unreadable (--skip-bad): 1" in text and "broken.json: malformed JSON" in text


@pytest.mark.real_data
def test_a_named_file_no_reader_recognises_is_an_error(capsys, gpudrive_copy):
    assert main(["data", "summary", str(gpudrive_copy / "SOURCE.md")]) == 2
    assert "no reader recognises this file (documentation)" in capsys.readouterr().err


@pytest.mark.real_data
def test_summary_lists_the_files_passed_over_at_debug_level(caplog, gpudrive_copy):
    (gpudrive_copy / "broken.json").unlink()
    try:
        assert main(["-vv", "data", "summary", str(gpudrive_copy)]) == 0
    finally:
        logging.getLogger("navsds").setLevel(logging.NOTSET)  # -vv set it for the process
    debug = [r.getMessage() for r in caplog.records if r.levelno == logging.DEBUG]
    assert f"{gpudrive_copy / 'SOURCE.md'}: passed over: documentation" in debug


@pytest.mark.real_data
def test_table1_on_a_broken_json_names_the_file_not_a_missing_trajectory(capsys, gpudrive_copy, tmp_path):
    # before: "no fully valid vehicle trajectory", long after the file had vanished
    code = main(["table1", "--data", str(gpudrive_copy / "broken.json"), "--out", str(tmp_path / "t1")])
    assert code == 2
    err = capsys.readouterr().err
    assert str(gpudrive_copy / "broken.json") in err and "malformed JSON" in err and "trajector" not in err


@pytest.mark.real_data
def test_summary_counts_the_scenes_occlusion_reasoning_can_use(capsys, shared_data):
    assert _summary(capsys, shared_data("womd_gpudrive_json"))["occlusion"] == {"usable": 4}
    assert _summary(capsys, shared_data("eth_ucy") / "datasets" / "raw" / "all_data")["occlusion"] == {
        "usable": 0,
        "no_ego": 8,
    }
    # the motion-forecasting scenario gives no box sizes; the sensor log does
    assert _summary(capsys, shared_data("argoverse2"))["occlusion"] == {"usable": 1, "no_occluders": 1}
