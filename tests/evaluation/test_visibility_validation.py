"""A visibility model checked on data: the confusion counts, box visibility on a hand-made scene under
either rule, and the measured agreement with the AV2 lidar labels and the WOMD scan on the real data."""

import numpy as np
import pytest

from navsds.datasets import iter_scenes
from navsds.datasets.types import Scene, make_tracks
from navsds.evaluation.visibility_validation import box_hidden, confusion, scan_scene, validate_av2
from navsds.models.visibility import LineOfSight, OcclusionPolygons


def test_confusion_counts_hidden_as_positive():
    c = confusion(np.array([1, 1, 0, 0, 0], bool), np.array([1, 0, 0, 0, 1], bool))
    assert (c["tp"], c["fp"], c["tn"], c["fn"], c["n_boxes"]) == (1, 1, 2, 1, 5)
    assert c["accuracy"] == pytest.approx(0.6) and c["balanced_accuracy"] == pytest.approx(0.5 * (0.5 + 2 / 3))


def _scene():
    # ego at the origin, a car at x = 10, a pedestrian behind it and one off to the side
    positions = np.array([[[0.0, 0.0]], [[10.0, 0.0]], [[15.0, 0.2]], [[15.0, 8.0]]])
    tracks = make_tracks(source="test", record=0, positions=positions, valid=np.ones((4, 1), bool),
                         types=["vehicle", "vehicle", "pedestrian", "pedestrian"], ids=list("evpq"), dt=0.1,
                         headings=np.zeros((4, 1)),
                         extents=np.array([[4.5, 1.9, 1.6], [4.5, 1.9, 1.6], [0.6, 0.6, 1.7], [0.6, 0.6, 1.7]]),
                         ego_index=0)
    return Scene(id="hand", tracks=tracks)


def test_box_hidden_behind_a_car_and_not_beside_it():
    hidden = box_hidden(_scene())
    np.testing.assert_array_equal(hidden[:, 0], [False, False, True, False])
    assert not box_hidden(_scene(), OcclusionPolygons(reach=2.0))[2, 0]  # the shadow stops short of the pedestrian
    # eq. 2's shadow has no end: the pedestrian behind the car is hidden whatever the distance
    np.testing.assert_array_equal(box_hidden(_scene(), LineOfSight())[:, 0], [False, False, True, False])


@pytest.mark.parametrize("visibility", [None, LineOfSight()], ids=["polygons", "los"])
def test_scan_names_the_occluder(visibility):
    scan = scan_scene(_scene(), visibility)
    np.testing.assert_array_equal(scan.hidden[:, 0], [True, False])
    assert scan.vehicle_ids[scan.hidden_by[0, 0]].tolist() == ["v"]


@pytest.mark.real_data
@pytest.mark.usefixtures("fully_optimised")
def test_av2_validation_numbers(shared_data):
    scene = next(iter_scenes(shared_data("argoverse2") / "sensor" / "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"))
    result = validate_av2([scene], OcclusionPolygons(reach=20.0))
    assert result["tp"] + result["fp"] + result["tn"] + result["fn"] == result["n_boxes"] == 7251
    # measured: the lidar-empty boxes within 30 m are almost all inside occlusion polygons...
    near = [row for row in result["by_range"] if row["max"] <= 30.0]
    assert sum(r["tp"] for r in near) >= 45 and sum(r["fn"] for r in near) <= 5
    assert all(r["balanced_accuracy"] > 0.8 for r in near)
    # ...while beyond 30 m most lidar-empty boxes are not occluded in 2-D (sparse returns, not shadows)
    far = [row for row in result["by_range"] if row["min"] >= 30.0]
    assert sum(r["fn"] for r in far) > 5 * sum(r["tp"] for r in far)
    # a longer shadow predicts more boxes hidden
    longer = validate_av2([scene], OcclusionPolygons(reach=80.0))
    assert longer["tp"] + longer["fp"] > result["tp"] + result["fp"]
    assert longer["tp"] > result["tp"]


@pytest.mark.real_data
def test_womd_scan_finds_the_pedestrians_that_reappear(shared_data):
    scans = {s.id: scan_scene(s) for s in iter_scenes(shared_data("womd_gpudrive_json"))}
    summary = scans["db4edc9bd0c9d18c"].summary()
    assert summary["hidden_now"] == 3 and summary["hidden_now_visible_later"] == 2
    assert {c["pedestrian"]: c["occluders"] for c in summary["cases"]} == {"133": ["5"], "142": ["71"]}
    assert sum(s.summary()["hidden_now_visible_later"] for s in scans.values()) == 2
