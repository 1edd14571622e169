"""Fixtures of the data tests: the conversion of a real GPUDrive scenario to Nocturne's layout, for
the loader's tests and its fuzzing (no Nocturne file is in the shared data)."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import pytest

#: The sentinel both converters write at invalid steps.
SENTINEL = -10000.0


def _nocturne_layout(scenario: dict[str, Any], name: str) -> dict[str, Any]:
    """``scenario`` (GPUDrive's layout) as Nocturne's converter writes the same WOMD scenario.

    What Nocturne writes, as read in facebookresearch/nocturne (scripts/json_generation/
    waymo_scenario_construction.py and cfgs/config.py; read, not copied): a scenario is {"name": the
    output file's name, "objects", "roads", "tl_states"}, with no scenario_id and no metadata. An
    object has per step "position" {x, y} and "velocity" {x, y} (ERR_VAL = -10000 at invalid steps),
    "heading" in degrees (math.degrees of WOMD's radians; -10000 at invalid steps, not converted)
    and "valid"; one "width" and "length" (no height), "goalPosition" {x, y} and "type"; no track id
    and no ego flag (a later Nocturne loader reads an optional "is_av"). Roads are {"geometry":
    [{x, y}], "type"} with no id.
    """

    def xy(point: dict[str, Any]) -> dict[str, Any]:
        return {"x": point["x"], "y": point["y"]}

    objects = [
        {
            "position": [xy(p) for p in obj["position"]],
            "width": obj["width"],
            "length": obj["length"],
            "heading": [
                math.degrees(h) if ok else SENTINEL for h, ok in zip(obj["heading"], obj["valid"], strict=True)
            ],
            "velocity": [xy(v) for v in obj["velocity"]],
            "valid": obj["valid"],
            "goalPosition": xy(obj["goalPosition"]),
            "type": obj["type"],
        }
        for obj in scenario["objects"]
    ]
    roads = [{"geometry": [xy(p) for p in road["geometry"]], "type": road["type"]} for road in scenario["roads"]]
    return {"name": name, "objects": objects, "roads": roads, "tl_states": {}}


@pytest.fixture(scope="session")
def nocturne_layout() -> Callable[[dict[str, Any], str], dict[str, Any]]:
    """``(gpudrive_scenario, name) -> the same scenario in Nocturne's layout`` (see :func:`_nocturne_layout`)."""
    return _nocturne_layout
