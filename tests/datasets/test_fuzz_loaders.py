"""Every loader fuzzed with mutations of the real shared files: the files truncated and with bytes
flipped, and, on their parsed structure, dropped and retyped fields, NaN / inf, huge and negative
sizes and duplicated ids. The only outcomes allowed are scenes that keep the data contract (finite
values, exactly 0 at invalid steps, unique ids, ...) or a DataError naming the mutated file: never
another exception, a hang (an alarm per example) or a NaN in a returned array. Where a mutation's
outcome is known (a NaN at a valid step must be refused; one at an invalid step must change
nothing) it is asserted too.

Bounded for CI: hypothesis with a fixed seed (derandomize) and EXAMPLES examples per test; the run
time of this file is quoted in docs/data.rst ("Fuzzing the loaders")."""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import os
import pickle
import shutil
import signal
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from navsds.datasets import DataError, iter_scenes
from navsds.datasets import womd_schema as schema
from navsds.datasets.tfrecord import frame_record, iter_records
from navsds.datasets.types import Scene, category_of

pytestmark = pytest.mark.real_data

#: Examples per test: bounded so the whole file stays within the suite's budget; a deeper run by
#: hand: NAVSDS_FUZZ_EXAMPLES=2000 (the same seed, more examples).
EXAMPLES = int(os.environ.get("NAVSDS_FUZZ_EXAMPLES", "50"))
#: Seconds one read may take before it counts as a hang (the slowest real read takes ~0.2 s).
LIMIT_S = 20.0

FUZZ = settings(
    max_examples=EXAMPLES,
    derandomize=True,  # the same examples on every run and machine
    deadline=None,  # the alarm below is the per-example limit: a loaded CI host must not flake
    database=None,  # nothing written into the checkout
    suppress_health_check=list(HealthCheck),
    print_blob=False,
)

NONFINITE = (math.nan, math.inf, -math.inf)

WOMD = "womd_scenario_proto"
SCENARIO_FILE = "motion_data_one_scenario.tfrecord"
EXAMPLE_FILE = "motion_data_one_example.tfrecord"
GPUDRIVE_FILE = "womd_gpudrive_json/tfrecord-00002-of-01000_407.json"
AV2_SCENARIO = "argoverse2/motion_forecasting/0a1e6f0a-1817-4a98-b02e-db8c9327d151"
AV2_LOG = "argoverse2/sensor/adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
SCENARIONET_FILE = "nuscenes_mini_scenarionet/nuscenes_2/0.pkl"
ETHUCY_FILE = "eth_ucy/datasets/hotel/test/biwi_hotel.txt"
#: Lines of the ETH/UCY file kept as the base (the whole file reads in 0.2 s; its first 600 rows,
#: 137 frames of real pedestrians, read in a tenth of that).
ETHUCY_LINES = 600


# --------------------------------------------------------------------------------------------------
# The oracle


class Hang(Exception):
    """A read that ran past :data:`LIMIT_S`."""


@contextlib.contextmanager
def alarm(seconds: float) -> Iterator[None]:
    def ring(signum, frame):
        raise Hang(f"a loader ran past {seconds} s")

    previous = signal.signal(signal.SIGALRM, ring)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def assert_contract(scene: Scene) -> None:
    """The data contract every returned scene keeps, whatever its input."""
    t = scene.tracks
    a, n = t.valid.shape
    assert a >= 1 and n >= 1 and t.valid.dtype == bool
    for name in ("positions", "velocities", "headings", "extents"):
        values = getattr(t, name)
        assert values.dtype == np.float64, name
        assert np.isfinite(values).all(), f"{name}: a non-finite value"
        assert not values[~t.valid].any(), f"{name}: not 0 at an invalid step"
    assert ((t.headings >= -np.pi) & (t.headings < np.pi)).all(), "heading outside [-pi, pi)"
    assert (t.extents >= 0).all(), "negative box size"
    assert np.isfinite(t.dt) and t.dt > 0
    ids = [str(i) for i in t.ids]
    assert len(set(ids)) == a, "duplicate track ids"
    for kind in t.types:
        category_of(kind)
    assert t.ego_index is None or 0 <= t.ego_index < a
    assert t.predict.shape == (a,) and t.predict.dtype == bool
    assert scene.current_index is None or 0 <= scene.current_index < n, f"current_index {scene.current_index}"
    if scene.timestamps is not None:
        assert scene.timestamps.shape == (n,) and np.isfinite(scene.timestamps).all()
    for feature in scene.map_features:
        assert feature.points.ndim == 2 and feature.points.shape[1] == 2 and len(feature.points) >= 1
        assert np.isfinite(feature.points).all(), f"map feature {feature.id}: a non-finite point"
    for key, values in scene.extras.items():
        assert values.shape[0] == a, key
        if values.dtype.kind == "f":
            assert np.isfinite(values).all(), f"extras[{key!r}]: a non-finite value"


def outcome(path: Path, within: Path | None = None) -> list[Scene] | DataError:
    """The scenes read from ``path`` (each checked against the contract), or the DataError, which
    must name ``path`` (or a file under the source folder ``within``)."""
    try:
        with alarm(LIMIT_S):
            scenes = list(iter_scenes(path))
    except DataError as err:
        named = Path(err.file)
        assert named == path or (within is not None and within in named.parents), f"names {err.file}: {err}"
        return err
    assert scenes
    for scene in scenes:
        assert_contract(scene)
    return scenes


def assert_error(result: list[Scene] | DataError, why: str) -> None:
    assert isinstance(result, DataError), f"accepted {why}"


def assert_unchanged(result: list[Scene] | DataError, base: list[Scene], why: str) -> None:
    """The mutation touched nothing the contract keeps: the same scenes as the original's."""
    assert not isinstance(result, DataError), f"refused {why}: {result}"
    assert len(result) == len(base)
    for got, want in zip(result, base, strict=True):
        for name in ("valid", "positions", "velocities", "headings", "extents", "ids", "types"):
            np.testing.assert_array_equal(getattr(got.tracks, name), getattr(want.tracks, name), err_msg=name)
        assert got.tracks.ego_index == want.tracks.ego_index


# --------------------------------------------------------------------------------------------------
# Byte mutations, the same for every file


@st.composite
def byte_mutations(draw: st.DrawFn, size: int) -> Callable[[bytes], bytes]:
    """Truncation at a drawn offset, or 1-4 bytes replaced (flipped bits or a drawn byte)."""
    if draw(st.booleans()):
        cut = draw(st.integers(0, size - 1))
        return lambda data: data[:cut]
    edits = draw(st.lists(st.tuples(st.integers(0, size - 1), st.integers(1, 255)), min_size=1, max_size=4))

    def flip(data: bytes) -> bytes:
        out = bytearray(data)
        for at, mask in edits:
            out[at] ^= mask
        return bytes(out)

    return flip


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


@pytest.fixture(scope="module")
def av2_copies(shared_data, work) -> dict[str, Path]:
    """Copies of the AV2 scenario and log folders (a source is a folder: mutated files go inside)."""
    out = {}
    for name in (AV2_SCENARIO, AV2_LOG):
        out[name] = work / Path(name).name
        shutil.copytree(shared_data(name), out[name])
    return out


@contextlib.contextmanager
def replaced(path: Path, data: bytes) -> Iterator[Path]:
    """``path`` holding ``data`` for the duration; its original bytes back afterwards."""
    original = path.read_bytes()
    path.write_bytes(data)
    try:
        yield path
    finally:
        path.write_bytes(original)


BYTE_BASES = {
    # name: (file under the shared data, source folder inside the AV2 copies or None)
    "womd-scenario": (f"{WOMD}/{SCENARIO_FILE}", None),
    "womd-example": (f"{WOMD}/{EXAMPLE_FILE}", None),
    "womd-json": (GPUDRIVE_FILE, None),
    "av2-parquet": (AV2_SCENARIO, "scenario_0a1e6f0a-1817-4a98-b02e-db8c9327d151.parquet"),
    "av2-map": (AV2_SCENARIO, "log_map_archive_0a1e6f0a-1817-4a98-b02e-db8c9327d151.json"),
    "av2-annotations": (AV2_LOG, "annotations.feather"),
    "av2-poses": (AV2_LOG, "city_SE3_egovehicle.feather"),
    "scenarionet": (SCENARIONET_FILE, None),
    "ethucy": (ETHUCY_FILE, None),
}


@pytest.mark.parametrize("base", sorted(BYTE_BASES))
def test_truncated_and_flipped_bytes(base, shared_data, work, av2_copies):
    name, inner = BYTE_BASES[base]
    if inner is None:
        source = shared_data(name)
        data = source.read_bytes()
        if base == "ethucy":
            data = b"".join(data.splitlines(keepends=True)[:ETHUCY_LINES])
        target = work / f"bytes_{base}{''.join(source.suffixes)}"
        folder = None
    else:
        folder = av2_copies[name]
        target = folder / inner
        data = target.read_bytes()

    @FUZZ
    @given(byte_mutations(len(data)))
    def check(mutate):
        with replaced(target, mutate(data)) if folder is not None else _written(target, mutate(data)):
            outcome(folder or target, within=folder)

    check()


@contextlib.contextmanager
def _written(path: Path, data: bytes) -> Iterator[Path]:
    path.write_bytes(data)
    yield path


# --------------------------------------------------------------------------------------------------
# WOMD Scenario protos (structure: the parsed proto, mutated, serialised and framed again)


@pytest.fixture(scope="module")
def scenario_base(shared_data):
    path = shared_data(WOMD) / SCENARIO_FILE
    ((_, payload),) = list(iter_records(path))
    base = schema.Scenario()
    base.ParseFromString(payload)
    return base, list(iter_scenes(path))


_STATE_FLOATS = ("center_x", "center_y", "center_z", "length", "width", "height", "heading", "velocity_x", "velocity_y")


@st.composite
def scenario_mutations(draw: st.DrawFn, base: Any) -> tuple[str, Callable[[Any], None]]:
    """(expected outcome, an in-place edit of a Scenario copy)."""
    a = len(base.tracks)
    t = len(base.tracks[0].states)
    i = draw(st.integers(0, a - 1))
    s = draw(st.integers(0, t - 1))
    kind = draw(
        st.sampled_from(
            ["nonfinite", "negative_size", "drop_states", "duplicate_id", "object_type", "sdc", "predict",
             "current", "timestamps", "map_point"]
        )
    )
    if kind == "nonfinite":
        name = draw(st.sampled_from(_STATE_FLOATS))
        value = draw(st.sampled_from(NONFINITE))
        expect = "error" if base.tracks[i].states[s].valid else "unchanged"
        return expect, lambda m: setattr(m.tracks[i].states[s], name, value)
    if kind == "negative_size":
        name = draw(st.sampled_from(("length", "width", "height")))
        expect = "error" if base.tracks[i].states[s].valid else "unchanged"
        return expect, lambda m: setattr(m.tracks[i].states[s], name, -draw_size)
    if kind == "drop_states":
        keep = draw(st.integers(0, t - 1))
        return "error", lambda m: m.tracks[i].ClearField("states") or m.tracks[i].states.extend(
            base.tracks[i].states[:keep]
        )
    if kind == "duplicate_id":
        j = draw(st.integers(0, a - 1).filter(lambda j: j != i))
        return "error", lambda m: setattr(m.tracks[j], "id", m.tracks[i].id)
    if kind == "object_type":
        code = draw(st.sampled_from((-1, 5, 99, 2**31 - 1)))
        return "error", lambda m: setattr(m.tracks[i], "object_type", code)
    if kind == "sdc":
        index = draw(st.sampled_from((-1, a, 2**31 - 1, -(2**31))))
        return "error", lambda m: setattr(m, "sdc_track_index", index)
    if kind == "predict":
        index = draw(st.sampled_from((-1, a, 2**31 - 1)))
        return "error", lambda m: m.tracks_to_predict.add(track_index=index)
    if kind == "current":
        index = draw(st.sampled_from((-1, t, 10**6, -(2**31))))
        return "error", lambda m: setattr(m, "current_time_index", index)
    if kind == "timestamps":
        value = draw(st.sampled_from((*NONFINITE, 1e300, -1e300)))
        k = draw(st.integers(0, len(base.timestamps_seconds) - 1))
        return "any", lambda m: m.timestamps_seconds.__setitem__(k, value)
    f = draw(st.integers(0, len(base.map_features) - 1))
    value = draw(st.sampled_from(NONFINITE))

    def map_point(m):
        feature = m.map_features[f]
        data = getattr(feature, feature.WhichOneof("feature_data"))
        points = data.polyline if hasattr(data, "polyline") else data.polygon if hasattr(data, "polygon") else None
        if points is not None and len(points):
            points[0].x = value
        else:
            data.position.x = value

    return "error", map_point


draw_size = 3.5  # metres: a plausible size, negated


def test_scenario_fields(scenario_base, work):
    base, scenes = scenario_base
    target = work / "fields_scenario.tfrecord"

    @FUZZ
    @given(scenario_mutations(base))
    def check(mutation):
        expect, edit = mutation
        message = schema.Scenario()
        message.CopyFrom(base)
        edit(message)
        target.write_bytes(frame_record(message.SerializeToString()))
        result = outcome(target)
        if expect == "error":
            assert_error(result, "a bad field")
        elif expect == "unchanged":
            assert_unchanged(result, scenes, "a value at an invalid step")

    check()


# --------------------------------------------------------------------------------------------------
# WOMD tf.Example records


@pytest.fixture(scope="module")
def example_base(shared_data):
    path = shared_data(WOMD) / EXAMPLE_FILE
    ((_, payload),) = list(iter_records(path))
    base = schema.Example()
    base.ParseFromString(payload)
    return base, list(iter_scenes(path))


_EXAMPLE_REQUIRED = [
    "state/id",
    "state/type",
    "scenario/id",
    *(f"state/{part}/{name}" for part in ("past", "current", "future")
      for name in ("x", "y", "z", "length", "width", "height", "bbox_yaw", "velocity_x", "velocity_y", "valid")),
]


@st.composite
def example_mutations(draw: st.DrawFn, base: Any) -> tuple[str, Callable[[Any], None]]:
    features = base.features.feature
    ids = np.asarray(features["state/id"].float_list.value)
    kept = np.flatnonzero(ids != -1)
    kind = draw(st.sampled_from(["drop", "retype", "resize", "nonfinite", "duplicate_id", "type_code", "sdc"]))
    if kind == "drop":
        key = draw(st.sampled_from(sorted(features)))
        expect = "error" if key in _EXAMPLE_REQUIRED else "any"
        return expect, lambda m: m.features.feature.pop(key)
    if kind == "retype":
        key = draw(st.sampled_from(_EXAMPLE_REQUIRED))

        def retype(m):
            feature = m.features.feature[key]
            values = list(getattr(feature, feature.WhichOneof("kind")).value)
            feature.Clear()
            if key == "scenario/id":
                feature.float_list.value.extend([1.0])
            elif isinstance(values[0], float):
                feature.int64_list.value.extend(int(v) if math.isfinite(v) else 0 for v in values)
            else:
                feature.float_list.value.extend(float(v) for v in values)

        return "error", retype
    if kind == "resize":
        key = draw(st.sampled_from([k for k in _EXAMPLE_REQUIRED if k != "scenario/id"]))
        grow = draw(st.booleans())

        def resize(m):
            feature = m.features.feature[key]
            values = getattr(feature, feature.WhichOneof("kind")).value
            if grow:
                values.append(values[0])
            else:
                del values[-1]

        return "error", resize
    if kind == "nonfinite":
        part = draw(st.sampled_from(("past", "current", "future")))
        name = draw(st.sampled_from(("x", "y", "z", "length", "bbox_yaw", "velocity_x")))
        values = features[f"state/{part}/{name}"].float_list.value
        k = draw(st.integers(0, len(values) - 1))
        value = draw(st.sampled_from(NONFINITE))
        valid = features[f"state/{part}/valid"].int64_list.value[k] != 0
        expect = "error" if valid else "unchanged"
        return expect, lambda m: m.features.feature[f"state/{part}/{name}"].float_list.value.__setitem__(k, value)
    if kind == "duplicate_id":
        i, j = draw(st.lists(st.sampled_from(kept.tolist()), min_size=2, max_size=2, unique=True))
        return "error", lambda m: m.features.feature["state/id"].float_list.value.__setitem__(j, ids[i])
    if kind == "type_code":
        i = draw(st.sampled_from(kept.tolist()))
        code = draw(st.sampled_from((-1.0, 5.0, 1.5, math.nan, math.inf)))
        return "error", lambda m: m.features.feature["state/type"].float_list.value.__setitem__(i, code)
    i, j = draw(st.lists(st.sampled_from(kept.tolist()), min_size=2, max_size=2, unique=True))

    def two_sdcs(m):
        flags = m.features.feature["state/is_sdc"].int64_list.value
        flags[i] = 1
        flags[j] = 1

    return "error", two_sdcs


def test_example_features(example_base, work):
    base, scenes = example_base
    target = work / "fields_example.tfrecord"

    @FUZZ
    @given(example_mutations(base))
    def check(mutation):
        expect, edit = mutation
        message = schema.Example()
        message.CopyFrom(base)
        edit(message)
        target.write_bytes(frame_record(message.SerializeToString()))
        result = outcome(target)
        if expect == "error":
            assert_error(result, "a bad feature")
        elif expect == "unchanged":
            assert_unchanged(result, scenes, "a value at an invalid step")

    check()


# --------------------------------------------------------------------------------------------------
# WOMD JSON, GPUDrive and Nocturne layouts


#: Keys whose loss a layout must refuse (the others it may do without).
_JSON_REQUIRED = {
    "gpudrive": {"top": {"scenario_id", "objects", "roads", "metadata"},
                 "object": {"position", "velocity", "heading", "valid", "length", "width", "height", "type", "id"},
                 "road": {"type", "geometry"}},
    "nocturne": {"top": {"objects", "roads"},
                 "object": {"position", "velocity", "heading", "valid", "length", "width", "type"},
                 "road": {"type", "geometry"}},
}
_PER_STEP = {"position": ("x", "y"), "velocity": ("x", "y"), "heading": None, "valid": None}
_OTHER_TYPES = ("text", True, None, [1.0], {"x": 1.0}, 10**400)


@st.composite
def json_mutations(draw: st.DrawFn, base: dict[str, Any], layout: str) -> tuple[str, Callable[[dict], None]]:
    """(expected outcome, an in-place edit of a copy of ``base``)."""
    objects = base["objects"]
    i = draw(st.integers(0, len(objects) - 1))
    t = len(objects[i]["valid"])
    s = draw(st.integers(0, t - 1))
    valid = objects[i]["valid"][s]
    required = _JSON_REQUIRED[layout]
    kinds = ["drop_top", "drop_object", "drop_road", "retype", "nonfinite", "size", "steps", "index"]
    kinds += ["duplicate_id"] if layout == "gpudrive" else []
    kind = draw(st.sampled_from(kinds))
    if kind == "drop_top":
        key = draw(st.sampled_from(sorted(base)))
        return ("error" if key in required["top"] else "any"), lambda d: d.pop(key)
    if kind == "drop_object":
        key = draw(st.sampled_from(sorted(objects[i])))
        return ("error" if key in required["object"] else "any"), lambda d: d["objects"][i].pop(key)
    if kind == "drop_road":
        j = draw(st.integers(0, len(base["roads"]) - 1))
        key = draw(st.sampled_from(sorted(base["roads"][j])))
        return ("error" if key in required["road"] else "any"), lambda d: d["roads"][j].pop(key)
    if kind == "retype":
        value = draw(st.sampled_from(_OTHER_TYPES))
        field = draw(st.sampled_from(["position", "velocity", "heading", "valid", "length", "width", "type", "top"]))
        if field == "top":
            key = draw(st.sampled_from(sorted(required["top"])))
            return "error", lambda d: d.__setitem__(key, value)
        if field in ("length", "width", "type"):
            return "error", lambda d: d["objects"][i].__setitem__(field, value)
        keys = _PER_STEP[field]
        if keys is None:
            # a heading or valid flag of another type; a null heading at an invalid step is no harm,
            # and true is no other type for a valid flag
            harmless = (value is None and field == "heading" and not valid) or (field == "valid" and value is True)
            expect = "any" if harmless else "error"
            return expect, lambda d: d["objects"][i][field].__setitem__(s, value)
        key = draw(st.sampled_from(keys))
        expect = "any" if value is None and not valid else "error"
        return expect, lambda d: d["objects"][i][field][s].__setitem__(key, value)
    if kind == "nonfinite":
        value = draw(st.sampled_from(NONFINITE))
        field = draw(st.sampled_from(["position", "velocity", "heading"]))
        expect = "error" if valid else "unchanged"
        if field == "heading":
            return expect, lambda d: d["objects"][i]["heading"].__setitem__(s, value)
        key = draw(st.sampled_from(("x", "y")))
        return expect, lambda d: d["objects"][i][field][s].__setitem__(key, value)
    if kind == "size":
        field = draw(st.sampled_from(["length", "width"] + (["height"] if layout == "gpudrive" else [])))
        value = draw(st.sampled_from((-1.0, -1e300, *NONFINITE)))
        return "error", lambda d: d["objects"][i].__setitem__(field, value)
    if kind == "steps":
        field = draw(st.sampled_from(sorted(_PER_STEP)))
        cut = draw(st.sampled_from((0, t - 1, t + 1, 10 * t)))

        def steps(d):
            seq = d["objects"][i][field]
            d["objects"][i][field] = (seq * (cut // t + 1))[:cut]

        # another step count than the other fields and objects have
        return "error", steps
    if kind == "index":
        index = draw(st.sampled_from((-1, len(objects), 10**12, 1.5, "0", True)))
        if layout == "nocturne":
            # the ego flag of Nocturne's later loaders: a non-bool, or two of them, is refused
            j = (i + 1) % len(objects)
            flag = index if not isinstance(index, int) or isinstance(index, bool) else True
            return "error", lambda d: (
                d["objects"][i].__setitem__("is_av", True),
                d["objects"][j].__setitem__("is_av", flag),
            )
        target = draw(st.sampled_from(("sdc", "predict")))
        if target == "sdc":
            return "error", lambda d: d["metadata"].__setitem__("sdc_track_index", index)
        return "error", lambda d: d["metadata"]["tracks_to_predict"].append({"track_index": index, "difficulty": 0})
    j = draw(st.integers(0, len(objects) - 1).filter(lambda j: j != i))
    return "error", lambda d: d["objects"][j].__setitem__("id", d["objects"][i]["id"])


@pytest.fixture(scope="module")
def json_bases(shared_data, work, nocturne_layout):
    path = shared_data(GPUDRIVE_FILE)
    gpudrive = json.loads(path.read_text())
    nocturne = nocturne_layout(gpudrive, "scenario.json")
    out = {}
    for layout, data in (("gpudrive", gpudrive), ("nocturne", nocturne)):
        original = work / f"base_{layout}.json"
        original.write_text(json.dumps(data))
        out[layout] = (json.dumps(data), data, list(iter_scenes(original)))
    return out


@pytest.mark.parametrize("layout", ["gpudrive", "nocturne"])
def test_json_fields(layout, json_bases, work):
    text, base, scenes = json_bases[layout]
    target = work / f"fields_{layout}.json"

    @FUZZ
    @given(json_mutations(base, layout))
    def check(mutation):
        expect, edit = mutation
        data = json.loads(text)
        edit(data)
        target.write_text(json.dumps(data))
        result = outcome(target)
        if expect == "error":
            assert_error(result, "a bad field")
        elif expect == "unchanged":
            assert_unchanged(result, scenes, "a value at an invalid step")

    check()


# --------------------------------------------------------------------------------------------------
# Argoverse 2: motion-forecasting parquet, sensor-log feathers


def _set(table: pa.Table, name: str, values: Any, type: pa.DataType | None = None) -> pa.Table:
    column = pa.array(values, type=type)
    return table.set_column(table.schema.get_field_index(name), name, column)


@st.composite
def table_mutations(
    draw: st.DrawFn,
    table: pa.Table,
    required: set[str],
    floats: list[str],
    keys: dict[str, list[Any]],
    used: np.ndarray | None = None,
) -> tuple[str, Callable[[pa.Table], pa.Table]]:
    """(expected outcome, a function of the table): ``keys``: integer columns and bad values for
    them; ``used``: [rows] bool, the rows a scene is made of (None: all): a bad value elsewhere may pass."""
    n = table.num_rows
    r = draw(st.integers(0, n - 1))
    kind = draw(st.sampled_from(["drop", "retype", "nonfinite", "null", "key", "duplicate_row"]))
    if kind == "drop":
        name = draw(st.sampled_from(table.column_names))
        return ("error" if name in required else "any"), lambda tb: tb.drop_columns([name])
    if kind == "retype":
        name = draw(st.sampled_from(sorted(required)))

        def retype(tb):
            column = tb.column(name)
            if pa.types.is_string(column.type):
                return _set(tb, name, np.arange(n, dtype=np.int64))
            return _set(tb, name, [str(v) for v in column.to_pylist()])

        # a string column of integers reads back as labels: whether they make a scene depends on the column
        return "any" if pa.types.is_string(table.column(name).type) else "error", retype
    if kind == "duplicate_row":
        return "error", lambda tb: pa.concat_tables([tb, tb.slice(r, 1)])

    def at_row(name: str, value: Any, every: bool = False) -> Callable[[pa.Table], pa.Table]:
        def edit(tb):
            column = tb.column(name)
            values = [value if every or k == r else v for k, v in enumerate(column.to_pylist())]
            return _set(tb, name, values, column.type)

        return edit

    if kind == "nonfinite":
        edit = at_row(draw(st.sampled_from(floats)), draw(st.sampled_from(NONFINITE)))
    elif kind == "null":
        edit = at_row(draw(st.sampled_from(sorted(required))), None)
    else:
        name = draw(st.sampled_from(sorted(keys)))
        # a per-file count (num_timestamps) is changed in every row, any other value in one
        edit = at_row(name, draw(st.sampled_from(keys[name])), every=name == "num_timestamps")
    return ("error" if used is None or used[r] else "any"), edit


def _av2_check(folder: Path, name: str, mutation, write: Callable[[pa.Table, io.BytesIO], None], base: pa.Table):
    expect, edit = mutation
    buffer = io.BytesIO()
    write(edit(base), buffer)
    with replaced(folder / name, buffer.getvalue()):
        result = outcome(folder, within=folder)
    if expect == "error":
        assert_error(result, "a bad column")


def test_av2_scenario_columns(av2_copies):
    folder = av2_copies[AV2_SCENARIO]
    name = "scenario_0a1e6f0a-1817-4a98-b02e-db8c9327d151.parquet"
    table = pq.read_table(folder / name)
    required = {"track_id", "object_type", "object_category", "timestep", "position_x", "position_y", "heading",
                "velocity_x", "velocity_y", "scenario_id"}
    floats = ["position_x", "position_y", "heading", "velocity_x", "velocity_y"]
    keys = {
        "timestep": [-1, 110, 10**12, -(2**62)],
        "object_category": [-1, 2**40],
        "num_timestamps": [0, -5, 10**12, 2**62],
    }

    @FUZZ
    @given(table_mutations(table, required, floats, keys))
    def check(mutation):
        _av2_check(folder, name, mutation, lambda tb, out: pq.write_table(tb, out), table)

    check()


def test_av2_sensor_columns(av2_copies):
    folder = av2_copies[AV2_LOG]
    annotations = feather.read_table(folder / "annotations.feather")
    poses = feather.read_table(folder / "city_SE3_egovehicle.feather")
    required = {"timestamp_ns", "track_uuid", "category", "length_m", "width_m", "height_m", "qw", "qx", "qy", "qz",
                "tx_m", "ty_m", "tz_m", "num_interior_pts"}
    floats = ["length_m", "width_m", "height_m", "qw", "qx", "tx_m", "ty_m", "tz_m"]
    keys = {"timestamp_ns": [-1, 2**62, 0], "num_interior_pts": [-7, -1]}
    ann = table_mutations(annotations, required, floats, {**keys, "length_m": [-2.0, -1e300]})
    # the log has an ego pose every ~10 ms and a sweep every 100 ms: most pose rows are no scene's
    used = np.isin(poses.column("timestamp_ns").to_numpy(), annotations.column("timestamp_ns").to_numpy())
    pose = table_mutations(
        poses, set(poses.column_names), ["qw", "qx", "qy", "qz", "tx_m", "ty_m"], {"timestamp_ns": [-1, 2**62]}, used
    )

    @FUZZ
    @given(st.one_of(ann.map(lambda m: ("annotations.feather", annotations, m)),
                     pose.map(lambda m: ("city_SE3_egovehicle.feather", poses, m))))
    def check(case):
        name, base, mutation = case
        _av2_check(folder, name, mutation, lambda tb, out: feather.write_feather(tb, out), base)

    check()


# --------------------------------------------------------------------------------------------------
# ScenarioNet pickles (structure: the unpickled dict, mutated and pickled again)


@pytest.fixture(scope="module")
def scenarionet_base(shared_data):
    from navsds.datasets.scenarionet import restricted_load

    path = shared_data(SCENARIONET_FILE)
    return restricted_load(path), list(iter_scenes(path))


@st.composite
def scenarionet_mutations(draw: st.DrawFn, base: dict[str, Any]) -> tuple[str, Callable[[dict], None]]:
    ids = list(base["tracks"])
    i = draw(st.sampled_from(ids))
    state = base["tracks"][i]["state"]
    t = len(state["valid"])
    s = draw(st.integers(0, t - 1))
    valid = bool(state["valid"][s])
    kind = draw(st.sampled_from(["drop", "retype", "nonfinite", "size", "metadata", "flags"]))
    if kind == "drop":
        where = draw(st.sampled_from(["top", "metadata", "track", "state"]))
        if where == "top":
            key = draw(st.sampled_from(sorted(base)))
            expect = "error" if key in {"metadata", "tracks", "map_features"} else "any"
            return expect, lambda d: d.pop(key)
        if where == "metadata":
            key = draw(st.sampled_from(sorted(base["metadata"])))
            expect = "error" if key in {"sdc_id", "sample_rate"} else "any"
            return expect, lambda d: d["metadata"].pop(key)
        if where == "track":
            key = draw(st.sampled_from(sorted(base["tracks"][i])))
            return ("error" if key in {"type", "state"} else "any"), lambda d: d["tracks"][i].pop(key)
        key = draw(st.sampled_from(sorted(state)))
        return "error", lambda d: d["tracks"][i]["state"].pop(key)
    if kind == "retype":
        key = draw(st.sampled_from(["position", "velocity", "heading", "valid", "length"]))
        value = draw(st.sampled_from(("text", None, {"a": 1}, 7, [["x"]])))
        return "error", lambda d: d["tracks"][i]["state"].__setitem__(key, value)
    if kind == "nonfinite":
        key = draw(st.sampled_from(["position", "velocity", "heading", "length", "width"]))
        value = draw(st.sampled_from(NONFINITE))

        def nonfinite(d):
            arr = d["tracks"][i]["state"][key]
            arr[s] = value

        return ("error" if valid else "unchanged"), nonfinite
    if kind == "size":
        key = draw(st.sampled_from(["position", "velocity", "heading", "valid", "length"]))
        cut = draw(st.sampled_from((0, t - 1, t + 1)))

        def size(d):
            arr = d["tracks"][i]["state"][key]
            d["tracks"][i]["state"][key] = np.resize(arr, (cut, *arr.shape[1:]))

        return "error", size
    if kind == "metadata":
        key = draw(st.sampled_from(["sdc_id", "sample_rate"]))
        value = draw(st.sampled_from((-0.1, 0.0, math.nan, math.inf, "0.1", None, "no such id")))
        return "error", lambda d: d["metadata"].__setitem__(key, value)
    value = draw(st.sampled_from((0.5, 2.0, -1.0, math.nan)))

    def flags(d):
        arr = d["tracks"][i]["state"]["valid"].astype(np.float64)
        arr[s] = value
        d["tracks"][i]["state"]["valid"] = arr

    return "error", flags


def test_scenarionet_fields(scenarionet_base, work):
    base, scenes = scenarionet_base
    target = work / "fields_scenarionet.pkl"

    @FUZZ
    @given(scenarionet_mutations(base))
    def check(mutation):
        expect, edit = mutation
        data = copy.deepcopy(base)
        edit(data)
        target.write_bytes(pickle.dumps(data, protocol=4))
        result = outcome(target)
        if expect == "error":
            assert_error(result, "a bad field")
        elif expect == "unchanged":
            assert_unchanged(result, scenes, "a value at an invalid step")

    check()


# --------------------------------------------------------------------------------------------------
# ETH/UCY text rows


@st.composite
def ethucy_mutations(draw: st.DrawFn, rows: list[list[str]]) -> tuple[str, Callable[[list[list[str]]], None]]:
    r = draw(st.integers(0, len(rows) - 1))
    c = draw(st.integers(0, 3))
    kind = draw(st.sampled_from(["drop", "retype", "nonfinite", "huge_frame", "duplicate", "fraction", "extra"]))
    if kind == "drop":
        return "error", lambda rs: rs[r].pop(c)
    if kind == "retype":
        token = draw(st.sampled_from(("abc", "0x1f", "1,5", "--1", "True")))
        return "error", lambda rs: rs[r].__setitem__(c, token)
    if kind == "nonfinite":
        token = draw(st.sampled_from(("nan", "inf", "-inf", "1e400", "-1e999")))
        return "error", lambda rs: rs[r].__setitem__(c, token)
    if kind == "huge_frame":
        stride = float(rows[1][0]) - float(rows[0][0]) or 10.0
        value = draw(st.sampled_from((10**9, 10**15, 10**300)))
        return "error", lambda rs: rs[r].__setitem__(0, f"{float(rows[0][0]) + stride * value:.1f}")
    if kind == "duplicate":
        return "error", lambda rs: rs.insert(r, list(rs[r]))
    if kind == "fraction":
        return "error", lambda rs: rs[r].__setitem__(1, rs[r][1] + ".5")
    return "error", lambda rs: rs[r].append("1.0")


def test_ethucy_rows(shared_data, work):
    lines = shared_data(ETHUCY_FILE).read_text().splitlines()[:ETHUCY_LINES]
    rows = [line.split() for line in lines]
    target = work / "fields_ethucy.txt"

    @FUZZ
    @given(ethucy_mutations(rows))
    def check(mutation):
        expect, edit = mutation
        mutated = [list(row) for row in rows]
        edit(mutated)
        target.write_text("".join("\t".join(row) + "\n" for row in mutated))
        result = outcome(target)
        if expect == "error":
            assert_error(result, "a bad row")

    check()


def test_the_fuzz_bases_read_as_the_real_files_do(shared_data, json_bases, scenario_base, example_base):
    # the oracle's "unchanged" compares with these: they must be the real scenes, contract and all
    for scenes in (scenario_base[1], example_base[1], json_bases["gpudrive"][2], json_bases["nocturne"][2]):
        assert len(scenes) == 1
        assert_contract(scenes[0])
    assert os.path.getsize(shared_data(GPUDRIVE_FILE)) > 10**6
