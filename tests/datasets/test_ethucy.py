"""ETH/UCY loader, leave-one-scene-out splits and the 8 -> 12 window protocol.

Real-data tests assert the counts of ``eth_ucy/SOURCE.md`` exactly, compare the windows with a
plain re-implementation of Social-GAN's ``TrajectoryDataset`` loop, and reproduce the published
constant-velocity baseline (Schöller et al. 2020). Bad-input tests build tiny files in tmp_path.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from navsds.datasets import DataError, ethucy, iter_scenes
from navsds.datasets.sources import detect_format, pass_over_reason

# ---------------------------------------------------------------------------------------------
# Helpers


def read_one(path: Path):
    scenes = list(ethucy.read_source(path))
    assert len(scenes) == 1
    return scenes[0]


def write(tmp_path: Path, text: str, name: str = "scene.txt") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def rows_text(rows) -> str:
    return "".join("\t".join(str(v) for v in row) + "\n" for row in rows)


def constant_velocity_ade_fde(windows: dict[str, np.ndarray], obs_len: int = 8) -> tuple[float, float]:
    """(ADE, FDE) metres of the constant-velocity predictor over ``windows``.

    It extrapolates the last observed displacement ``p[obs_len-1] - p[obs_len-2]`` (Schöller et
    al.'s CVM, their ``evaluate.py``): prediction k = p[obs_len-1] + k * that displacement. ADE is
    each row's mean error over its valid future steps, FDE its error at the last valid one, both
    averaged over rows. ``windows`` may carry ``valid`` [N, L] for rows with a shorter future;
    without it every step counts. Kept here, not in the library: it only validates the data path
    (the real metrics belong to evaluation).
    """
    p = windows["positions"]
    future = p.shape[1] - obs_len
    valid = windows.get("valid", np.ones(p.shape[:2], dtype=bool))[:, obs_len:]
    step = p[:, obs_len - 1] - p[:, obs_len - 2]
    k = np.arange(1, future + 1)[None, :, None]
    pred = p[:, obs_len - 1, None] + k * step[:, None]
    err = np.linalg.norm(pred - p[:, obs_len:], axis=-1)
    n = valid.sum(axis=1)
    ade = (np.where(valid, err, 0.0).sum(axis=1) / n).mean()
    fde = err[np.arange(len(err)), n - 1].mean()
    return float(ade), float(fde)


def per_track_windows(tracks, seq_len: int = 20, min_len: int = 10) -> dict[str, np.ndarray]:
    """Schöller et al.'s windows: every pedestrian's track (its valid steps in order) cut by a
    sliding window of ``seq_len`` with step 1, keeping the pieces of at least ``min_len``
    positions (their ``Sample.slice``), so track ends give rows with a future shorter than 12."""
    positions, valid = [], []
    for a in range(tracks.num_agents):
        track = tracks.positions[a][tracks.valid[a]]
        for start in range(len(track)):
            piece = track[start : start + seq_len]
            if len(piece) < min_len:
                break
            padded = np.zeros((seq_len, 2))
            padded[: len(piece)] = piece
            positions.append(padded)
            valid.append(np.arange(seq_len) < len(piece))
    return {"positions": np.array(positions), "valid": np.array(valid)}


def reference_windows(path: Path, seq_len: int = 20, min_ped: int = 1):
    """Social-GAN / Social-STGCNN ``TrajectoryDataset`` semantics (skip 1), as a plain loop:
    slide over the sorted unique frame ids; a pedestrian counts if it is in all ``seq_len``
    frames; a window is kept if *more than* ``min_ped`` pedestrians count.

    Returns a list of (first frame id, [(ped id, [seq_len, 2] positions), ...]) per kept window.
    """
    rows = [[float(v) for v in line.split()] for line in path.read_text().splitlines() if line.strip()]
    frames = sorted({r[0] for r in rows})
    by_frame: dict[float, dict[float, tuple[float, float]]] = {f: {} for f in frames}
    for frame, ped, x, y in rows:
        by_frame[frame][ped] = (x, y)
    out = []
    for idx in range(len(frames) - seq_len + 1):
        window = frames[idx : idx + seq_len]
        peds = sorted({p for f in window for p in by_frame[f]})
        kept = []
        for ped in peds:
            if all(ped in by_frame[f] for f in window):
                kept.append((ped, np.array([by_frame[f][ped] for f in window])))
        if len(kept) > min_ped:
            out.append((window[0], kept))
    return out


# ---------------------------------------------------------------------------------------------
# Real data: SOURCE.md's counts

#: file -> (rows, annotated frames, pedestrian ids, x min, x max, y min, y max), from SOURCE.md.
SOURCE_COUNTS = {
    "biwi_eth": (5492, 876, 360, -7.7, 14.4, -3.2, 13.2),
    "biwi_hotel": (6543, 1168, 389, -3.2, 4.3, -10.3, 4.3),
    "crowds_zara01": (5153, 872, 148, -0.1, 15.5, -0.4, 12.4),
    "crowds_zara02": (9722, 1052, 204, -0.4, 15.6, -0.3, 13.9),
    "crowds_zara03": (5005, 754, 137, -0.3, 15.6, -0.1, 12.7),
    "students001": (21813, 444, 415, -0.5, 15.5, -0.3, 13.9),
    "students003": (17953, 541, 434, -0.2, 15.4, -0.2, 13.9),
    "uni_examples": (2747, 734, 118, -0.4, 15.6, 0.0, 13.9),
}

#: split -> rows (summed over files) of train, val, test, from SOURCE.md.
SPLIT_ROWS = {
    "eth": (56842, 12094, 5492),
    "hotel": (55562, 12323, 6543),
    "univ": (26514, 8148, 39766),
    "zara1": (56201, 13074, 5153),
    "zara2": (52887, 11819, 9722),
}


@pytest.fixture(scope="module")
def eth_ucy(shared_data) -> Path:
    return shared_data("eth_ucy")


@pytest.fixture(scope="module")
def all_data(eth_ucy) -> dict:
    return {s.id: s for s in iter_scenes(eth_ucy / "datasets" / "raw" / "all_data", format="ethucy")}


@pytest.mark.real_data
@pytest.mark.parametrize("name", sorted(SOURCE_COUNTS))
def test_full_scene_files_match_source_md(all_data, name):
    rows, frames, peds, x0, x1, y0, y1 = SOURCE_COUNTS[name]
    tracks = all_data[name].tracks
    assert int(tracks.valid.sum()) == rows  # one valid cell per row
    assert int(tracks.valid.any(axis=0).sum()) == frames  # steps with anyone = annotated frames
    assert tracks.num_agents == peds
    xy = tracks.positions[tracks.valid]
    # Python's round is correctly rounded (4.35 -> 4.3 as SOURCE.md has it; np.round says 4.4).
    got = [round(float(v), 1) for v in (xy[:, 0].min(), xy[:, 0].max(), xy[:, 1].min(), xy[:, 1].max())]
    assert got == [x0, x1, y0, y1]


@pytest.mark.real_data
def test_scene_contract_on_real_file(all_data, eth_ucy):
    scene = all_data["biwi_eth"]
    tracks = scene.tracks
    assert scene.id == "biwi_eth"
    assert scene.source == str(eth_ucy / "datasets" / "raw" / "all_data" / "biwi_eth.txt")
    assert scene.map_features == () and scene.current_index is None
    assert tracks.dt == 0.4 and tracks.ego_index is None
    assert set(tracks.types) == {"pedestrian"}
    assert not tracks.has_extent.any() and not tracks.extents.any()
    assert tracks.ids[0] == "1" and len(set(tracks.ids)) == tracks.num_agents
    # Frames 780 ... 12380 every 10 (with gaps of empty frames): 1161 grid steps.
    assert tracks.num_steps == (12380 - 780) // 10 + 1 == 1161
    # First row of the file: "780 1.0 8.46 3.59".
    assert tracks.valid[0, 0] and np.allclose(tracks.positions[0, 0], [8.46, 3.59])
    assert not tracks.positions[~tracks.valid].any()
    assert not tracks.velocities[~tracks.valid].any()


@pytest.mark.real_data
def test_iter_scenes_finds_the_8_full_files(eth_ucy):
    # Format auto-detection: every .txt there is claimed by this loader, nothing else is.
    folder = eth_ucy / "datasets" / "raw" / "all_data"
    assert {detect_format(p) for p in folder.iterdir()} == {"ethucy"}
    assert detect_format(eth_ucy / "SOURCE.md") is None
    scenes = list(iter_scenes(folder))
    assert [s.id for s in scenes] == sorted(SOURCE_COUNTS)
    assert sum(int(s.tracks.valid.sum()) for s in scenes) == sum(c[0] for c in SOURCE_COUNTS.values())


@pytest.mark.real_data
@pytest.mark.parametrize("scene", ethucy.SCENES)
def test_leave_one_out_rows_per_split_match_source_md(eth_ucy, scene):
    files = ethucy.leave_one_out(eth_ucy, scene)
    assert list(files) == ["train", "val", "test"]
    rows = tuple(sum(int(read_one(f).tracks.valid.sum()) for f in files[split]) for split in ("train", "val", "test"))
    assert rows == SPLIT_ROWS[scene]
    # The held-out scene is only in test; the datasets folder itself is accepted as the root.
    assert files == ethucy.leave_one_out(eth_ucy / "datasets", scene)


@pytest.mark.real_data
def test_leave_one_out_univ_tests_on_both_students_files(eth_ucy):
    test = ethucy.leave_one_out(eth_ucy, "univ")["test"]
    assert [f.name for f in test] == ["students001.txt", "students003.txt"]


def test_leave_one_out_rejects_unknown_scene(tmp_path):
    with pytest.raises(ValueError, match="eth, hotel, univ, zara1, zara2"):
        ethucy.leave_one_out(tmp_path, "zara3")


# ---------------------------------------------------------------------------------------------
# Real data: the window protocol and the constant-velocity baseline


@pytest.mark.real_data
@pytest.mark.parametrize("min_ped", [0, 1])
def test_windows_match_reference_loop_on_eth_test(eth_ucy, min_ped):
    # biwi_eth has gaps of empty frames, so this also checks windows over annotated frames.
    path = ethucy.leave_one_out(eth_ucy, "eth")["test"][0]
    tracks = read_one(path).tracks
    windows = ethucy.sequence_windows(tracks, obs_len=8, pred_len=12, min_peds=min_ped + 1)
    reference = reference_windows(path, seq_len=20, min_ped=min_ped)

    assert len(np.unique(windows["start_step"])) == len(reference)
    assert len(windows["positions"]) == sum(len(kept) for _, kept in reference)
    expected_pos = np.concatenate([np.stack([p for _, p in kept]) for _, kept in reference])
    expected_ids = [str(int(ped)) for _, kept in reference for ped, _ in kept]
    expected_start = [int((frame - 780) // 10) for frame, kept in reference for _ in kept]
    np.testing.assert_array_equal(windows["positions"], expected_pos)
    assert list(tracks.ids[windows["agent_index"]]) == expected_ids
    assert windows["start_step"].tolist() == expected_start


@pytest.mark.real_data
def test_constant_velocity_reproduces_schoeller_et_al(eth_ucy):
    """CVM, Schöller et al. 2020 (README of their code, after their data-loading fix): 0.39 / 0.83
    averaged over the 5 test scenes. Their protocol is not Social-GAN's windows: per-track sliding
    windows of 10..20 positions, errors over the available future. We get 0.3977 / 0.8310; the
    published figures have 2 decimals (0.01 either way covers rounding vs truncation) and their
    JSON copy of univ has one frame fewer than students001 + students003, so 0.01 m it is. The
    second pair of asserts pins our own numbers so a loader change that moves them shows up."""
    results = []
    for scene in ethucy.SCENES:
        parts = [per_track_windows(read_one(f).tracks) for f in ethucy.leave_one_out(eth_ucy, scene)["test"]]
        windows = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        results.append(constant_velocity_ade_fde(windows, obs_len=8))
    ade, fde = np.mean(results, axis=0)
    assert abs(ade - 0.39) <= 0.01 and abs(fde - 0.83) <= 0.01
    assert ade == pytest.approx(0.3977, abs=5e-4) and fde == pytest.approx(0.8310, abs=5e-4)


@pytest.mark.real_data
def test_constant_velocity_on_social_gan_windows(eth_ucy):
    """The same predictor on the Social-GAN protocol (full 12-step futures, windows with > 1
    pedestrian): harder than Schöller's protocol, so higher errors; pinned as a regression."""
    expected = {  # split: (ADE, FDE) metres, measured with this loader
        "eth": (0.995, 2.234),
        "hotel": (0.323, 0.617),
        "univ": (0.524, 1.165),
        "zara1": (0.431, 0.960),
        "zara2": (0.326, 0.728),
    }
    for scene, (ade_ref, fde_ref) in expected.items():
        parts = [
            ethucy.sequence_windows(read_one(f).tracks, min_peds=2)
            for f in ethucy.leave_one_out(eth_ucy, scene)["test"]
        ]
        windows = {"positions": np.concatenate([p["positions"] for p in parts])}
        ade, fde = constant_velocity_ade_fde(windows)
        assert (ade, fde) == pytest.approx((ade_ref, fde_ref), abs=1e-3), scene


# ---------------------------------------------------------------------------------------------
# Synthetic files: the contract


def test_read_source_grid_gaps_ids_and_velocities(tmp_path):
    # Frames 100..130 then an empty gap to 170: steps 0..7, nobody valid at steps 4..6.
    rows = [(f, 1.0, 0.4 * i, 2.0) for i, f in enumerate([100, 110, 120, 130])]
    rows += [(f, 7.0, 1.0, 0.1 * i) for i, f in enumerate([120, 130, 170])]
    tracks = read_one(write(tmp_path, rows_text(rows))).tracks
    assert tracks.num_steps == 8 and tracks.num_agents == 2
    assert list(tracks.ids) == ["1", "7"]
    assert tracks.valid.any(axis=0).tolist() == [True] * 4 + [False] * 3 + [True]
    assert tracks.valid[1].tolist() == [False, False, True, True, False, False, False, True]
    # 0.4 m per 0.4 s step: 1 m/s along x, differentiated by make_tracks.
    np.testing.assert_allclose(tracks.velocities[0, :4], [[1.0, 0.0]] * 4)
    # The gap splits pedestrian 7's run: its last step is isolated, so velocity 0 (no jump over it).
    assert not tracks.velocities[1, 7].any()


def test_read_source_skips_blank_lines_and_accepts_spaces(tmp_path):
    path = write(tmp_path, "0 1 1.0 2.0\n\n10  1  1.5 2.0\n\n")
    tracks = read_one(path).tracks
    assert tracks.valid.tolist() == [[True, True]]


def test_a_txt_file_looks_like_eth_ucy_data_by_its_name_alone(tmp_path):
    assert ethucy.is_source(write(tmp_path, "0\t1.0\t1.5\t2.5\n"))
    assert ethucy.is_source(write(tmp_path, "0 1 1.5 2.5\n", "spaces.txt"))
    assert not ethucy.is_source(write(tmp_path, "0\t1.0\t1.5\t2.5\n", "data.csv"))
    assert not ethucy.is_source(tmp_path)
    # documentation is passed over by the sources' rule, before any format is asked
    readme = write(tmp_path, "# ETH/UCY\nsome text\n", "README.txt")
    assert detect_format(readme) is None and pass_over_reason(readme) == "documentation"
    # a .txt that is not four numbers a row is data that fails, naming the line: never passed over
    for text, name, record in (("0\t1.0\t1.5\n", "three.txt", 1), ("", "empty.txt", None)):
        path = write(tmp_path, text, name)
        assert ethucy.is_source(path) and detect_format(path) == "ethucy"
        with pytest.raises(DataError) as info:
            list(iter_scenes(path))
        assert (info.value.file, info.value.record) == (str(path), record)


def test_sequence_windows_jump_gaps_of_empty_frames(tmp_path):
    # Pedestrian 1 is in the 20 annotated frames 0..90 and 300..390; frames 100..290 are empty.
    # The protocol counts annotated frames, so that is one full window starting at step 0.
    frames = [*range(0, 100, 10), *range(300, 400, 10)]
    rows = [(f, 1.0, float(i), 0.0) for i, f in enumerate(frames)]
    tracks = read_one(write(tmp_path, rows_text(rows))).tracks
    windows = ethucy.sequence_windows(tracks, obs_len=8, pred_len=12, min_peds=1)
    assert windows["positions"].shape == (1, 20, 2)
    assert windows["start_step"].tolist() == [0] and windows["agent_index"].tolist() == [0]
    np.testing.assert_array_equal(windows["positions"][0, :, 0], np.arange(20.0))


def test_sequence_windows_need_every_frame_and_min_peds(tmp_path):
    # 21 frames. Pedestrian 1 in all of them (2 windows); pedestrian 2 in frames 0..19 (1 window);
    # pedestrian 3 misses frame 50, so never enters.
    rows = [(10 * i, 1.0, float(i), 0.0) for i in range(21)]
    rows += [(10 * i, 2.0, float(i), 1.0) for i in range(20)]
    rows += [(10 * i, 3.0, float(i), 2.0) for i in range(21) if i != 5]
    tracks = read_one(write(tmp_path, rows_text(rows))).tracks
    windows = ethucy.sequence_windows(tracks, obs_len=8, pred_len=12, min_peds=1)
    assert windows["start_step"].tolist() == [0, 0, 1]
    assert tracks.ids[windows["agent_index"]].tolist() == ["1", "2", "1"]
    only_crowded = ethucy.sequence_windows(tracks, obs_len=8, pred_len=12, min_peds=2)
    assert only_crowded["start_step"].tolist() == [0, 0]
    short = ethucy.sequence_windows(tracks, obs_len=10, pred_len=12)
    assert short["positions"].shape == (0, 22, 2)


# ---------------------------------------------------------------------------------------------
# Synthetic files: bad input


GOOD = "0\t1.0\t1.0\t2.0\n10\t1.0\t1.5\t2.0\n"


@pytest.mark.parametrize(
    ("third_line", "field", "problem"),
    [
        ("20\t1.0\t2.0", "y", "got 3"),  # short row: the first missing column
        ("20\t1.0", "x", "got 2"),
        ("20\t1.0\t2.0\t2.0\t9", "y", "got 5"),  # too long
        ("20\t1.0\tabc\t2.0", "x", "not a number"),
        ("2O\t1.0\t2.0\t2.0", "frame_id", "not a number"),
        ("20\t1.0\t2.0\tnan", "y", "non-finite"),
        ("20\tinf\t2.0\t2.0", "ped_id", "non-finite"),
        ("20\t1.5\t2.0\t2.0", "ped_id", "not an integer"),
        ("15\t1.0\t2.0\t2.0", "frame_id", "not on the annotation grid"),
        ("20.5\t1.0\t2.0\t2.0", "frame_id", "not on the annotation grid"),
        ("10\t1.0\t2.0\t2.0", "ped_id", "appears twice"),  # duplicate (frame, ped)
    ],
)
def test_bad_rows_name_file_line_and_field(tmp_path, third_line, field, problem):
    # Enough good rows after it that 10 is clearly the grid's step (frame 15 would make it 5).
    tail = "".join(f"{f}\t1.0\t2.5\t2.0\n" for f in (30, 40, 50, 60))
    path = write(tmp_path, GOOD + third_line + "\n" + tail)
    with pytest.raises(DataError, match=problem) as info:
        read_one(path)
    assert info.value.file == str(path)
    assert info.value.record == 3  # 1-based line number
    assert info.value.field == field


def test_line_numbers_count_blank_lines(tmp_path):
    path = write(tmp_path, "\n" + GOOD + "\n20\t1.0\n")
    with pytest.raises(DataError) as info:
        read_one(path)
    assert (info.value.record, info.value.field) == (5, "x")


@pytest.mark.parametrize("text", ["", "\n\n  \n"])
def test_empty_file(tmp_path, text):
    path = write(tmp_path, text)
    with pytest.raises(DataError, match="empty") as info:
        read_one(path)
    assert (info.value.file, info.value.record, info.value.field) == (str(path), None, None)


# ---------------------------------------------------------------------------------------------
# Found by fuzzing (tests/datasets/test_fuzz_loaders.py)


@pytest.mark.parametrize("frame", ["10000000000.0", "1e301"])
def test_a_frame_id_far_off_the_others_is_refused_before_allocating(tmp_path, frame):
    # one stray frame id made a grid of 10**9 empty steps: 730 GB asked of numpy (1e301 overflowed the
    # step index first)
    rows = rows_text([(0, 1, 1.0, 2.0), (10, 1, 1.5, 2.0), (10, 2, 3.0, 4.0)])
    path = write(tmp_path, rows + f"{frame}\t2\t3.0\t4.0\n")
    with pytest.raises(DataError) as info:
        read_one(path)
    assert (info.value.file, info.value.record, info.value.field) == (str(path), 4, "frame_id")
    assert "agent-steps" in info.value.problem
