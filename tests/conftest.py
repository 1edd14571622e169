"""Shared fixtures. Real-data tests take the ``shared_data`` fixture: it resolves $NAVSDS_DATA
(default ../shared/data beside the checkout) and skips with the missing folder's name, except
when NAVSDS_REQUIRE_DATA=1 (set by .ci/run), where a missing folder fails the test instead.
``nocturne_layout`` converts a real GPUDrive scenario to Nocturne's JSON layout (no Nocturne file
is in the shared data)."""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]

# On the tests' small data XLA's compile is two thirds of the run's time on 2 cores (measured over the
# whole suite), so its expensive LLVM passes are skipped: the same programs, the same results to
# rounding, a fifth off the run. The benchmarks (bench/) and the command line compile fully; set
# JAX_DISABLE_MOST_OPTIMIZATIONS=0 to run the tests on fully optimised programs.
#
# One persistent XLA compilation cache for the whole run, read and written by every xdist worker and
# inherited (through the environment, hence set before jax is imported) by the notebook kernels and
# the command-line subprocesses. Many tests fit the same model at the same shapes in another
# process, or through a freshly built jitted closure. It lives in pytest's cache folder, so a clean
# clone starts cold; the file lock keeps the workers' reads and writes apart and bounds its size.
_COMPILE_SETTINGS = {  # environment variable: (default, type of jax's option of the same name)
    "JAX_DISABLE_MOST_OPTIMIZATIONS": ("1", lambda v: v.lower() not in ("0", "false")),
    "JAX_COMPILATION_CACHE_DIR": (str(REPO / ".pytest_cache" / "jax-compilation"), str),
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": ("0.1", float),  # default 1 s: most are quicker
    "JAX_COMPILATION_CACHE_MAX_SIZE": (str(2 * 2**30), int),  # bytes
}
for _name, (_default, _) in _COMPILE_SETTINGS.items():
    os.environ.setdefault(_name, _default)

import jax  # noqa: E402
import pytest  # noqa: E402

# and in this process even if a plugin imported jax before this file set the environment
_COMPILE_OPTIONS = {name.lower(): parse(os.environ[name]) for name, (_, parse) in _COMPILE_SETTINGS.items()}
for _option, _value in _COMPILE_OPTIONS.items():
    jax.config.update(_option, _value)

# Inference tests compare closed forms with Monte Carlo and check monotone objectives to float
# precision; they run in double precision (the library itself works in whatever JAX is set to).
jax.config.update("jax_enable_x64", True)


def _data_root() -> Path:
    return Path(os.environ.get("NAVSDS_DATA", REPO.parent / "shared" / "data")).resolve()


@pytest.fixture(scope="session")
def shared_data():
    """A function ``folder -> Path`` inside the real data root, skipping (or failing in CI) if absent."""

    def get(folder: str) -> Path:
        path = _data_root() / folder
        if not path.exists():
            message = f"real data folder missing: {path} (set NAVSDS_DATA)"
            if os.environ.get("NAVSDS_REQUIRE_DATA") == "1":
                pytest.fail(message)
            pytest.skip(message)
        return path

    return get


@pytest.fixture
def fully_optimised():
    """XLA's full optimisation for the programs a test compiles: for the few tests whose running, not
    their compiling, is the cost (big enumerations, many-sweep fits), which the skipped passes slow."""
    jax.config.update("jax_disable_most_optimizations", False)
    yield
    jax.config.update("jax_disable_most_optimizations", _COMPILE_OPTIONS["jax_disable_most_optimizations"])


# --------------------------------------------------------------------------------------------------
# Nocturne's JSON layout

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
