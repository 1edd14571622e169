"""Protobuf message classes for the WOMD records (``Scenario`` and ``tf.train.Example``), built at
runtime from our own minimal schema in a private descriptor pool, so that neither TensorFlow, the
waymo package nor protoc is needed and nothing clashes with them in one process (:doc:`/data`)."""

from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

_F = descriptor_pb2.FieldDescriptorProto

#: Track.object_type value -> our lower-case type name.
OBJECT_TYPES: dict[int, str] = {0: "unset", 1: "vehicle", 2: "pedestrian", 3: "cyclist", 4: "other"}

#: MapFeature oneof member -> the name of its point list ("position" is a single MapPoint).
MAP_FEATURE_POINTS: dict[str, str] = {
    "lane": "polyline",
    "road_line": "polyline",
    "road_edge": "polyline",
    "stop_sign": "position",
    "crosswalk": "polygon",
    "speed_bump": "polygon",
    "driveway": "polygon",
}

# (name, number, type, label, message type name or None); labels/types are descriptor_pb2 enums.
_OPT, _REP = _F.LABEL_OPTIONAL, _F.LABEL_REPEATED
_DOUBLE, _FLOAT, _BOOL = _F.TYPE_DOUBLE, _F.TYPE_FLOAT, _F.TYPE_BOOL
_INT32, _INT64, _STRING, _BYTES, _MSG = _F.TYPE_INT32, _F.TYPE_INT64, _F.TYPE_STRING, _F.TYPE_BYTES, _F.TYPE_MESSAGE

_Field = tuple[str, int, int, int, str | None]


def _message(
    file: descriptor_pb2.FileDescriptorProto,
    name: str,
    fields: list[_Field],
    *,
    oneofs: dict[str, list[str]] | None = None,
    packed: tuple[str, ...] = (),
) -> descriptor_pb2.DescriptorProto:
    """Append message ``name`` with ``fields`` to ``file``; ``oneofs`` maps a oneof to its members."""
    msg = file.message_type.add(name=name)
    member_of = {m: i for i, (_, members) in enumerate((oneofs or {}).items()) for m in members}
    for oneof in oneofs or {}:
        msg.oneof_decl.add(name=oneof)
    for fname, number, ftype, label, type_name in fields:
        f = msg.field.add(name=fname, number=number, type=ftype, label=label)
        if type_name is not None:
            f.type_name = f".{file.package}.{type_name}"
        if fname in member_of:
            f.oneof_index = member_of[fname]
        if fname in packed:
            f.options.packed = True
    return msg


def _scenario_file() -> descriptor_pb2.FileDescriptorProto:
    file = descriptor_pb2.FileDescriptorProto(
        name="navsds/womd_scenario.proto", package="waymo.open_dataset", syntax="proto2"
    )
    _message(file, "MapPoint", [("x", 1, _DOUBLE, _OPT, None), ("y", 2, _DOUBLE, _OPT, None),
                                ("z", 3, _DOUBLE, _OPT, None)])
    _message(file, "LaneCenter", [
        ("speed_limit_mph", 1, _DOUBLE, _OPT, None),
        ("type", 2, _INT32, _OPT, None),
        ("interpolating", 3, _BOOL, _OPT, None),
        ("polyline", 8, _MSG, _REP, "MapPoint"),
        ("entry_lanes", 9, _INT64, _REP, None),
        ("exit_lanes", 10, _INT64, _REP, None),
    ], packed=("entry_lanes", "exit_lanes"))
    for name in ("RoadLine", "RoadEdge"):
        _message(file, name, [("type", 1, _INT32, _OPT, None), ("polyline", 2, _MSG, _REP, "MapPoint")])
    _message(file, "StopSign", [("lane", 1, _INT64, _REP, None), ("position", 2, _MSG, _OPT, "MapPoint")])
    for name in ("Crosswalk", "SpeedBump", "Driveway"):
        _message(file, name, [("polygon", 1, _MSG, _REP, "MapPoint")])
    members = [
        ("lane", 3, "LaneCenter"), ("road_line", 4, "RoadLine"), ("road_edge", 5, "RoadEdge"),
        ("stop_sign", 7, "StopSign"), ("crosswalk", 8, "Crosswalk"), ("speed_bump", 9, "SpeedBump"),
        ("driveway", 10, "Driveway"),
    ]
    _message(
        file,
        "MapFeature",
        [("id", 1, _INT64, _OPT, None)] + [(n, num, _MSG, _OPT, t) for n, num, t in members],
        oneofs={"feature_data": [n for n, _, _ in members]},
    )
    _message(file, "TrafficSignalLaneState", [
        ("lane", 1, _INT64, _OPT, None),
        ("state", 2, _INT32, _OPT, None),
        ("stop_point", 3, _MSG, _OPT, "MapPoint"),
    ])
    _message(file, "DynamicMapState", [("lane_states", 1, _MSG, _REP, "TrafficSignalLaneState")])
    _message(file, "ObjectState", [
        ("center_x", 2, _DOUBLE, _OPT, None),
        ("center_y", 3, _DOUBLE, _OPT, None),
        ("center_z", 4, _DOUBLE, _OPT, None),
        ("length", 5, _FLOAT, _OPT, None),
        ("width", 6, _FLOAT, _OPT, None),
        ("height", 7, _FLOAT, _OPT, None),
        ("heading", 8, _FLOAT, _OPT, None),
        ("velocity_x", 9, _FLOAT, _OPT, None),
        ("velocity_y", 10, _FLOAT, _OPT, None),
        ("valid", 11, _BOOL, _OPT, None),
    ])
    _message(file, "Track", [
        ("id", 1, _INT32, _OPT, None),
        ("object_type", 2, _INT32, _OPT, None),
        ("states", 3, _MSG, _REP, "ObjectState"),
    ])
    _message(file, "RequiredPrediction", [
        ("track_index", 1, _INT32, _OPT, None),
        ("difficulty", 2, _INT32, _OPT, None),
    ])
    _message(file, "Scenario", [
        ("timestamps_seconds", 1, _DOUBLE, _REP, None),
        ("tracks", 2, _MSG, _REP, "Track"),
        ("objects_of_interest", 4, _INT32, _REP, None),
        ("scenario_id", 5, _STRING, _OPT, None),
        ("sdc_track_index", 6, _INT32, _OPT, None),
        ("dynamic_map_states", 7, _MSG, _REP, "DynamicMapState"),
        ("map_features", 8, _MSG, _REP, "MapFeature"),
        ("current_time_index", 10, _INT32, _OPT, None),
        ("tracks_to_predict", 11, _MSG, _REP, "RequiredPrediction"),
    ])
    return file


def _example_file() -> descriptor_pb2.FileDescriptorProto:
    file = descriptor_pb2.FileDescriptorProto(
        name="navsds/tf_example.proto", package="tensorflow", syntax="proto3"
    )
    _message(file, "BytesList", [("value", 1, _BYTES, _REP, None)])
    # proto3 packs repeated scalars by default; the explicit flag documents the wire format.
    _message(file, "FloatList", [("value", 1, _FLOAT, _REP, None)], packed=("value",))
    _message(file, "Int64List", [("value", 1, _INT64, _REP, None)], packed=("value",))
    kinds = [("bytes_list", 1, "BytesList"), ("float_list", 2, "FloatList"), ("int64_list", 3, "Int64List")]
    _message(file, "Feature", [(n, num, _MSG, _OPT, t) for n, num, t in kinds],
             oneofs={"kind": [n for n, _, _ in kinds]})
    features = _message(file, "Features", [("feature", 1, _MSG, _REP, "Features.FeatureEntry")])
    # A map<string, Feature> is, on the wire, a repeated nested key/value message flagged map_entry.
    entry = features.nested_type.add(name="FeatureEntry")
    entry.options.map_entry = True
    entry.field.add(name="key", number=1, type=_STRING, label=_OPT)
    entry.field.add(name="value", number=2, type=_MSG, label=_OPT, type_name=".tensorflow.Feature")
    _message(file, "Example", [("features", 1, _MSG, _OPT, "Features")])
    return file


POOL = descriptor_pool.DescriptorPool()
POOL.Add(_scenario_file())
POOL.Add(_example_file())


def _cls(full_name: str) -> type:
    return message_factory.GetMessageClass(POOL.FindMessageTypeByName(full_name))


MapPoint = _cls("waymo.open_dataset.MapPoint")
MapFeature = _cls("waymo.open_dataset.MapFeature")
TrafficSignalLaneState = _cls("waymo.open_dataset.TrafficSignalLaneState")
DynamicMapState = _cls("waymo.open_dataset.DynamicMapState")
ObjectState = _cls("waymo.open_dataset.ObjectState")
Track = _cls("waymo.open_dataset.Track")
RequiredPrediction = _cls("waymo.open_dataset.RequiredPrediction")
Scenario = _cls("waymo.open_dataset.Scenario")

BytesList = _cls("tensorflow.BytesList")
FloatList = _cls("tensorflow.FloatList")
Int64List = _cls("tensorflow.Int64List")
Feature = _cls("tensorflow.Feature")
Features = _cls("tensorflow.Features")
Example = _cls("tensorflow.Example")

__all__ = [
    "MAP_FEATURE_POINTS",
    "OBJECT_TYPES",
    "POOL",
    "BytesList",
    "DynamicMapState",
    "Example",
    "Feature",
    "Features",
    "FloatList",
    "Int64List",
    "MapFeature",
    "MapPoint",
    "ObjectState",
    "RequiredPrediction",
    "Scenario",
    "Track",
    "TrafficSignalLaneState",
]
