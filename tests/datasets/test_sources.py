"""Every path given to the readers is accounted for: a file is read, passed over by a stated rule
(listed at debug level), or refused with a DataError naming it and why; ``skip_bad`` turns a data
file that fails into a counted, reported skip. Built on copies of the real shared files."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import pytest

from navsds.datasets import DataError, iter_scenes
from navsds.datasets.sources import SourceReport, iter_sources, pass_over_reason, read_scenes
from navsds.datasets.tfrecord import iter_records, write_records

pytestmark = pytest.mark.real_data

GOOD = "womd_gpudrive_json/tfrecord-00002-of-01000_407.json"
GOOD_ID = "bada21415c031740"
TFRECORD = "womd_scenario_proto/motion_data_one_scenario.tfrecord"

#: Broken JSON scenario files: each looks like data by its name and must fail loudly.
BROKEN = {
    "cut": '{"name": "tfrecord-0',  # the real file's first 20 bytes: before its "objects" key
    "cut-late": '{"name": "x", "objects": [',
    "empty": "",
    "blank": "  \n",
    "list": "[1, 2]",
    "other-json": '{"lane_segments": {}}',
}


@pytest.fixture
def data(shared_data, tmp_path) -> Path:
    """A folder holding one real GPUDrive scenario."""
    folder = tmp_path / "data"
    folder.mkdir()
    shutil.copyfile(shared_data(GOOD), folder / "good.json")
    return folder


@pytest.mark.parametrize("kind", sorted(BROKEN))
@pytest.mark.parametrize("format", ["auto", "womd-json"])
def test_a_broken_json_named_explicitly_is_an_error_naming_it(data, kind, format):
    # the case: a malformed or empty .json read as 0 scenes, silently
    path = data / "broken.json"
    path.write_text(BROKEN[kind])
    with pytest.raises(DataError) as info:
        list(iter_scenes(path, format))
    assert info.value.file == str(path)


def test_a_folder_with_a_good_and_a_broken_json_stops_at_the_broken_one(data):
    # the case: the folder read as 1 scene, with no word about the other file
    (data / "z_broken.json").write_text(BROKEN["cut"])
    scenes = iter_scenes(data)
    assert next(scenes).id == GOOD_ID
    with pytest.raises(DataError) as info:
        next(scenes)
    assert info.value.file == str(data / "z_broken.json") and "malformed JSON" in info.value.problem


def test_skip_bad_counts_and_reports_the_broken_file(data):
    (data / "a_broken.json").write_text(BROKEN["cut"])
    (data / "empty.json").write_text("")
    scenes, report = read_scenes(data, skip_bad=True)
    assert [s.id for s in scenes] == [GOOD_ID]
    assert report.read == [str(data / "good.json")] and report.scenes == 1
    expected = [(str(data / "a_broken.json"), 0), (str(data / "empty.json"), 0)]
    assert [(b.path, b.scenes_read) for b in report.bad] == expected
    assert report.bad[0].reason.startswith("malformed JSON") and "empty file" in report.bad[1].reason
    described = report.describe()
    assert "1 scenes from 3 data files; 2 skipped as unreadable" in described and "a_broken.json" in described
    assert report.to_dict()["skipped_bad"][1] == {"path": str(data / "empty.json"), "reason": report.bad[1].reason,
                                                  "scenes_read": 0}


def test_a_source_that_fails_after_some_scenes_is_reported_with_them(shared_data, tmp_path):
    ((_, payload),) = list(iter_records(shared_data(TFRECORD)))
    path = tmp_path / "two.tfrecord"
    write_records(path, [payload, payload])
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) - 100])  # the second record cut short
    report = SourceReport()
    assert len(list(iter_scenes(path, skip_bad=True, report=report))) == 1
    (bad,) = report.bad
    assert (bad.path, bad.scenes_read) == (str(path), 1) and bad.reason.startswith("record 1: field 'data'")
    assert report.read == []


def test_files_that_are_not_data_are_passed_over_by_rule_and_listed_at_debug(data, caplog):
    for name in ("README.md", "SOURCE.md", "LICENSE", "README.txt", ".DS_Store", "._good.json", "notes.csv"):
        (data / name).write_text("not data")
    (data / "dataset_summary.pkl").write_bytes(b"\x80\x04N.")
    (data / ".git").mkdir()
    (data / ".git" / "x.json").write_text("{")
    report = SourceReport()
    with caplog.at_level(logging.DEBUG, logger="navsds.datasets.sources"):
        assert [s.id for s in iter_scenes(data, report=report)] == [GOOD_ID]
    reasons = {Path(p.path).name: p.reason for p in report.passed_over}
    assert reasons == {
        ".DS_Store": "hidden",
        "._good.json": "hidden",
        ".git": "hidden",
        "LICENSE": "documentation",
        "README.md": "documentation",
        "README.txt": "documentation",
        "SOURCE.md": "documentation",
        "dataset_summary.pkl": "a ScenarioNet index file",
        "notes.csv": "no format reads .csv files",
    }
    logged = {r.getMessage() for r in caplog.records if r.levelno == logging.DEBUG}
    assert f"{data / 'README.md'}: passed over: documentation" in logged and len(logged) == len(reasons)


def test_a_named_file_no_reader_recognises_is_an_error_naming_it_and_why(data):
    for name, why in (("README.md", "documentation"), ("notes.csv", "no format reads .csv files")):
        (data / name).write_text("x")
        with pytest.raises(DataError) as info:
            list(iter_scenes(data / name))
        assert info.value.file == str(data / name) and f"no reader recognises this file ({why})" in info.value.problem
        assert "womd-json: *.json" in info.value.problem  # the formats read are listed
    with pytest.raises(DataError) as info:
        list(iter_scenes(data / "good.json", format="womd"))
    assert "womd-json data, not womd" in info.value.problem


def test_a_named_folder_or_glob_without_data_is_an_error(data, tmp_path):
    empty = tmp_path / "docs"
    empty.mkdir()
    (empty / "README.md").write_text("x")
    for given in (empty, str(empty / "*")):
        with pytest.raises(DataError) as info:
            list(iter_scenes(given))
        assert "no data file found (1 passed over: README.md (documentation))" in info.value.problem
    with pytest.raises(FileNotFoundError):
        list(iter_scenes(tmp_path / "nope"))


def test_a_quoted_glob_passes_non_data_over_like_a_folder(data):
    (data / "README.md").write_text("x")
    report = SourceReport()
    assert [s.id for s in iter_scenes(str(data / "*"), report=report)] == [GOOD_ID]
    assert [Path(p.path).name for p in report.passed_over] == ["README.md"]


def test_another_formats_data_is_passed_over_when_a_format_is_asked(data, shared_data):
    shutil.copyfile(shared_data(TFRECORD), data / "scene.tfrecord")
    report = SourceReport()
    assert [name for name, _ in iter_sources(data, "womd-json", report)] == ["womd-json"]
    assert [p.reason for p in report.passed_over] == ["womd data, not womd-json"]


def test_the_pass_over_rules_are_by_name_only(data):
    assert pass_over_reason(data / "good.json") is None
    (data / "source.txt").write_text("0\t1\t2\t3\n")  # documentation by its stem, whatever it holds
    assert pass_over_reason(data / "source.txt") == "documentation"


def test_a_hidden_name_is_passed_over_in_a_folder_but_read_when_named(data):
    hidden = data / ".scene.json"
    hidden.write_bytes((data / "good.json").read_bytes())
    report = SourceReport()
    assert len(list(iter_scenes(data, report=report))) == 1 and report.passed_over[0].reason == "hidden"
    assert [s.id for s in iter_scenes(hidden)] == [GOOD_ID]
