"""Runs are reproducible and resumable (issue 30, item 5): the same command with the same seed writes
byte-identical tables; a run interrupted by SIGINT leaves every file it wrote whole, and ``--resume``
continues it to the bytes an uninterrupted run writes.

The configurations are the smallest that still exercise what can go wrong: Table 1 with the rSLDS
and rSLDS-c10 on pedestrians (a seeded split, k-means++ and EM, 100 sampled futures summarised per
step, Monte Carlo coverage; and the two models share one fit, so a run stopped between them has to
refit on resuming), ETH/UCY with constant velocity on two scenes (seeded samples and coverage
draws, a unit per scene)."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from navsds.cli import main

TABLE1 = ["table1", "--quick", "--scenes", "6", "--seed", "3", "--models", "rSLDS", "rSLDS-c10",
          "--agent-types", "pedestrian"]
TABLE1_FILES = ("table1.csv", "table1.md", "ade_by_step_pedestrian.png", "calibration_pedestrian.png",
                "fans_pedestrian.png")
ETHUCY_FILES = ("ethucy.csv", "ethucy.md")


def ethucy_command(root: Path) -> list[str]:
    return ["ethucy", "--data", str(root), "--quick", "--scenes", "hotel", "zara1", "--models", "CV", "--seed", "1"]


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def run_cli(args: list[str], **kwargs) -> subprocess.Popen:
    # a new process: another hash seed, nothing compiled in memory (the test run's persistent
    # compilation cache comes with the environment)
    env = {**os.environ, "PYTHONHASHSEED": "7"}
    return subprocess.Popen(
        [sys.executable, "-m", "navsds", "-v", *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True, **kwargs
    )


def interrupt_when_written(args: list[str], table: Path, timeout: float = 300.0) -> tuple[int, str]:
    """Run the command, send SIGINT as soon as ``table`` is written (the markdown, written after the
    CSV, so both are there), and return (exit code, stderr)."""
    proc = run_cli(args)
    start = time.monotonic()
    while not table.exists():
        if proc.poll() is not None or time.monotonic() - start > timeout:
            proc.kill()
            _, err = proc.communicate()
            pytest.fail(f"the run ended before writing {table.name} (exit {proc.returncode}): {err[-2000:]}")
        time.sleep(0.02)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=timeout)
    return proc.returncode, err


def assert_same_files(got: Path, want: Path, names: tuple[str, ...]) -> None:
    for name in names:
        assert (got / name).read_bytes() == (want / name).read_bytes(), f"{name} differs from the uninterrupted run's"


def assert_whole(out: Path, table: str, keys: tuple[str, ...]) -> list[dict[str, str]]:
    """What an interrupted run left: no half-written file, and a table that parses to whole units."""
    assert not [p.name for p in out.iterdir() if ".tmp" in p.name], "a temporary file was left behind"
    rows = read_csv(out / table)
    assert rows and all(set(r) == set(keys) and all(r.values()) for r in rows)
    return rows


@pytest.fixture(scope="module")
def table1_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("table1-whole")
    assert main([*TABLE1, "--out", str(out)]) == 0
    return out


def test_the_same_table1_command_writes_the_same_bytes(table1_run, tmp_path):
    assert main([*TABLE1, "--out", str(tmp_path)]) == 0
    assert_same_files(tmp_path, table1_run, TABLE1_FILES)
    assert len(read_csv(tmp_path / "table1.csv")) == 2 * 5 * 2  # models x metrics x horizons


def test_table1_interrupted_by_sigint_resumes_to_the_uninterrupted_bytes(table1_run, tmp_path):
    code, err = interrupt_when_written([*TABLE1, "--out", str(tmp_path)], tmp_path / "table1.md")
    assert code == 130, err[-2000:]
    assert "interrupted; the files written so far are complete (rerun with --resume" in err
    rows = assert_whole(tmp_path, "table1.csv", ("agent_type", "model", "metric", "horizon", "value", "n_train",
                                                 "n_test"))
    finished = {r["model"] for r in rows}
    assert finished == {"rSLDS"}, f"interrupted after {finished}: the run was not stopped mid-way"
    assert "| ADE |" in (tmp_path / "table1.md").read_text()

    resumed = run_cli([*TABLE1, "--out", str(tmp_path), "--resume"])
    _, err = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, err[-2000:]
    assert "resumed: 1 of 2 models read back" in err
    assert_same_files(tmp_path, table1_run, TABLE1_FILES)


def test_resuming_with_other_settings_is_refused(table1_run, tmp_path, capsys):
    # the finished units of seed 3 are no part of a seed-4 table
    shutil.copytree(table1_run, tmp_path, dirs_exist_ok=True)
    other = [*TABLE1, "--out", str(tmp_path), "--resume"]
    other[other.index("--seed") + 1] = "4"
    assert main(other) == 2
    err = capsys.readouterr().err
    assert "cannot resume" in err and "(config, scenes differ)" in err
    assert_same_files(tmp_path, table1_run, TABLE1_FILES)  # and nothing was overwritten


@pytest.fixture(scope="module")
def eth_ucy(shared_data) -> Path:
    return shared_data("eth_ucy")


@pytest.mark.real_data
def test_ethucy_interrupted_by_sigint_resumes_to_the_uninterrupted_bytes(eth_ucy, tmp_path):
    whole = tmp_path / "whole"
    assert main([*ethucy_command(eth_ucy), "--out", str(whole)]) == 0
    out = tmp_path / "interrupted"
    code, err = interrupt_when_written([*ethucy_command(eth_ucy), "--out", str(out)], out / "ethucy.md")
    assert code == 130, err[-2000:]
    rows = assert_whole(out, "ethucy.csv", ("scene", "model", "mode", "ADE", "FDE", "NLL", "coverage90"))
    assert {r["scene"] for r in rows} == {"hotel"}, "the run was not stopped mid-way"

    resumed = run_cli([*ethucy_command(eth_ucy), "--out", str(out), "--resume"])
    _, err = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, err[-2000:]
    assert "resumed: 1 of 2 models read back" in err
    assert_same_files(out, whole, ETHUCY_FILES)
