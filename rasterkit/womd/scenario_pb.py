"""Our own ``waymo.open_dataset.Scenario`` protobuf classes, built at import time without protoc.

The schema mirrors ``src/waymo_open_dataset/protos/scenario.proto`` and ``map.proto``
of the public waymo-research/waymo-open-dataset repository (proto2) for the fields
rasterkit reads or writes: same field numbers, same types, same labels and the
same packing (proto2 repeated scalars are unpacked unless the schema says
``[packed = true]``, as ``LaneCenter.entry_lanes``/``exit_lanes`` do), so the wire
format is identical and ``Scenario.FromString(raw)`` parses real WOMD records.
Fields left out (lane neighbours and boundaries, ``compressed_frame_laser_data``,
``frame_camera_tokens``...) are kept by protobuf as unknown fields and ignored.

The messages live in their own :class:`~google.protobuf.descriptor_pool.DescriptorPool`
under the package ``rasterkit.womd_scenario``, so they never clash with the Waymo
package's ``waymo.open_dataset.Scenario`` when both are loaded in one process.
No TensorFlow, no Waymo package: protobuf only, like :mod:`rasterkit.womd.example_pb`.
"""

from __future__ import annotations

from google.protobuf import descriptor_pb2, descriptor_pool

from rasterkit.womd.example_pb import add_field, message_class

PACKAGE = "rasterkit.womd_scenario"
FILE_NAME = "rasterkit/womd_scenario/scenario.proto"

_FDP = descriptor_pb2.FieldDescriptorProto
_REP = _FDP.LABEL_REPEATED
_DOUBLE, _FLOAT, _INT32, _INT64 = (
    _FDP.TYPE_DOUBLE,
    _FDP.TYPE_FLOAT,
    _FDP.TYPE_INT32,
    _FDP.TYPE_INT64,
)
_BOOL, _STRING, _MESSAGE, _ENUM = (
    _FDP.TYPE_BOOL,
    _FDP.TYPE_STRING,
    _FDP.TYPE_MESSAGE,
    _FDP.TYPE_ENUM,
)

#: Track.ObjectType (scenario.proto).
OBJECT_TYPES = {
    "TYPE_UNSET": 0,
    "TYPE_VEHICLE": 1,
    "TYPE_PEDESTRIAN": 2,
    "TYPE_CYCLIST": 3,
    "TYPE_OTHER": 4,
}
#: RequiredPrediction.DifficultyLevel (scenario.proto).
DIFFICULTY_LEVELS = {"NONE": 0, "LEVEL_1": 1, "LEVEL_2": 2}
#: TrafficSignalLaneState.State (map.proto).
LANE_STATES = {
    "LANE_STATE_UNKNOWN": 0,
    "LANE_STATE_ARROW_STOP": 1,
    "LANE_STATE_ARROW_CAUTION": 2,
    "LANE_STATE_ARROW_GO": 3,
    "LANE_STATE_STOP": 4,
    "LANE_STATE_CAUTION": 5,
    "LANE_STATE_GO": 6,
    "LANE_STATE_FLASHING_STOP": 7,
    "LANE_STATE_FLASHING_CAUTION": 8,
}
#: LaneCenter.LaneType (map.proto).
LANE_TYPES = {"TYPE_UNDEFINED": 0, "TYPE_FREEWAY": 1, "TYPE_SURFACE_STREET": 2, "TYPE_BIKE_LANE": 3}
#: RoadLine.RoadLineType (map.proto).
ROAD_LINE_TYPES = {
    "TYPE_UNKNOWN": 0,
    "TYPE_BROKEN_SINGLE_WHITE": 1,
    "TYPE_SOLID_SINGLE_WHITE": 2,
    "TYPE_SOLID_DOUBLE_WHITE": 3,
    "TYPE_BROKEN_SINGLE_YELLOW": 4,
    "TYPE_BROKEN_DOUBLE_YELLOW": 5,
    "TYPE_SOLID_SINGLE_YELLOW": 6,
    "TYPE_SOLID_DOUBLE_YELLOW": 7,
    "TYPE_PASSING_DOUBLE_YELLOW": 8,
}
#: RoadEdge.RoadEdgeType (map.proto).
ROAD_EDGE_TYPES = {"TYPE_UNKNOWN": 0, "TYPE_ROAD_EDGE_BOUNDARY": 1, "TYPE_ROAD_EDGE_MEDIAN": 2}

#: MapFeature's ``feature_data`` oneof: field name -> field number (map.proto).
MAP_FEATURE_FIELDS = {
    "lane": 3,
    "road_line": 4,
    "road_edge": 5,
    "stop_sign": 7,
    "crosswalk": 8,
    "speed_bump": 9,
    "driveway": 10,
}


def _name(message: str) -> str:
    return f".{PACKAGE}.{message}"


def _enum(msg: descriptor_pb2.DescriptorProto, name: str, values: dict[str, int]) -> None:
    enum = msg.enum_type.add(name=name)
    for value_name, number in values.items():
        enum.value.add(name=value_name, number=number)


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(name=FILE_NAME, package=PACKAGE, syntax="proto2")

    # ---------------------------------------------------------------- map.proto
    point = fdp.message_type.add(name="MapPoint")
    add_field(point, "x", 1, _DOUBLE)
    add_field(point, "y", 2, _DOUBLE)
    add_field(point, "z", 3, _DOUBLE)

    lane_state = fdp.message_type.add(name="TrafficSignalLaneState")
    _enum(lane_state, "State", LANE_STATES)
    add_field(lane_state, "lane", 1, _INT64)
    add_field(lane_state, "state", 2, _ENUM, type_name=_name("TrafficSignalLaneState.State"))
    add_field(lane_state, "stop_point", 3, _MESSAGE, type_name=_name("MapPoint"))

    lane = fdp.message_type.add(name="LaneCenter")
    _enum(lane, "LaneType", LANE_TYPES)
    add_field(lane, "speed_limit_mph", 1, _DOUBLE)
    add_field(lane, "type", 2, _ENUM, type_name=_name("LaneCenter.LaneType"))
    add_field(lane, "interpolating", 3, _BOOL)
    add_field(lane, "polyline", 8, _MESSAGE, _REP, type_name=_name("MapPoint"))
    add_field(lane, "entry_lanes", 9, _INT64, _REP, packed=True)
    add_field(lane, "exit_lanes", 10, _INT64, _REP, packed=True)

    road_edge = fdp.message_type.add(name="RoadEdge")
    _enum(road_edge, "RoadEdgeType", ROAD_EDGE_TYPES)
    add_field(road_edge, "type", 1, _ENUM, type_name=_name("RoadEdge.RoadEdgeType"))
    add_field(road_edge, "polyline", 2, _MESSAGE, _REP, type_name=_name("MapPoint"))

    road_line = fdp.message_type.add(name="RoadLine")
    _enum(road_line, "RoadLineType", ROAD_LINE_TYPES)
    add_field(road_line, "type", 1, _ENUM, type_name=_name("RoadLine.RoadLineType"))
    add_field(road_line, "polyline", 2, _MESSAGE, _REP, type_name=_name("MapPoint"))

    stop_sign = fdp.message_type.add(name="StopSign")
    add_field(stop_sign, "lane", 1, _INT64, _REP)
    add_field(stop_sign, "position", 2, _MESSAGE, type_name=_name("MapPoint"))

    for polygon_message in ("Crosswalk", "SpeedBump", "Driveway"):
        msg = fdp.message_type.add(name=polygon_message)
        add_field(msg, "polygon", 1, _MESSAGE, _REP, type_name=_name("MapPoint"))

    feature = fdp.message_type.add(name="MapFeature")
    feature.oneof_decl.add(name="feature_data")
    add_field(feature, "id", 1, _INT64)
    messages = {
        "lane": "LaneCenter",
        "road_line": "RoadLine",
        "road_edge": "RoadEdge",
        "stop_sign": "StopSign",
        "crosswalk": "Crosswalk",
        "speed_bump": "SpeedBump",
        "driveway": "Driveway",
    }
    for field_name, number in MAP_FEATURE_FIELDS.items():
        add_field(feature, field_name, number, _MESSAGE, type_name=_name(messages[field_name]),
               oneof_index=0)  # fmt: skip

    # ---------------------------------------------------------------- scenario.proto
    state = fdp.message_type.add(name="ObjectState")
    add_field(state, "center_x", 2, _DOUBLE)
    add_field(state, "center_y", 3, _DOUBLE)
    add_field(state, "center_z", 4, _DOUBLE)
    add_field(state, "length", 5, _FLOAT)
    add_field(state, "width", 6, _FLOAT)
    add_field(state, "height", 7, _FLOAT)
    add_field(state, "heading", 8, _FLOAT)
    add_field(state, "velocity_x", 9, _FLOAT)
    add_field(state, "velocity_y", 10, _FLOAT)
    add_field(state, "valid", 11, _BOOL)

    track = fdp.message_type.add(name="Track")
    _enum(track, "ObjectType", OBJECT_TYPES)
    add_field(track, "id", 1, _INT32)
    add_field(track, "object_type", 2, _ENUM, type_name=_name("Track.ObjectType"))
    add_field(track, "states", 3, _MESSAGE, _REP, type_name=_name("ObjectState"))

    dynamic = fdp.message_type.add(name="DynamicMapState")
    add_field(dynamic, "lane_states", 1, _MESSAGE, _REP, type_name=_name("TrafficSignalLaneState"))

    required = fdp.message_type.add(name="RequiredPrediction")
    _enum(required, "DifficultyLevel", DIFFICULTY_LEVELS)
    add_field(required, "track_index", 1, _INT32)
    add_field(
        required, "difficulty", 2, _ENUM, type_name=_name("RequiredPrediction.DifficultyLevel")
    )

    scenario = fdp.message_type.add(name="Scenario")
    scenario.reserved_range.add(start=9, end=10)
    add_field(scenario, "scenario_id", 5, _STRING)
    add_field(scenario, "timestamps_seconds", 1, _DOUBLE, _REP)
    add_field(scenario, "current_time_index", 10, _INT32)
    add_field(scenario, "tracks", 2, _MESSAGE, _REP, type_name=_name("Track"))
    add_field(scenario, "dynamic_map_states", 7, _MESSAGE, _REP, type_name=_name("DynamicMapState"))
    add_field(scenario, "map_features", 8, _MESSAGE, _REP, type_name=_name("MapFeature"))
    add_field(scenario, "sdc_track_index", 6, _INT32)
    add_field(scenario, "objects_of_interest", 4, _INT32, _REP)
    add_field(
        scenario, "tracks_to_predict", 11, _MESSAGE, _REP, type_name=_name("RequiredPrediction")
    )
    return fdp


POOL = descriptor_pool.DescriptorPool()
FILE_DESCRIPTOR = POOL.Add(_file_descriptor())


def _cls(name: str):  # type: ignore[no-untyped-def]
    return message_class(POOL.FindMessageTypeByName(f"{PACKAGE}.{name}"))


MapPoint = _cls("MapPoint")
TrafficSignalLaneState = _cls("TrafficSignalLaneState")
LaneCenter = _cls("LaneCenter")
RoadEdge = _cls("RoadEdge")
RoadLine = _cls("RoadLine")
StopSign = _cls("StopSign")
Crosswalk = _cls("Crosswalk")
SpeedBump = _cls("SpeedBump")
Driveway = _cls("Driveway")
MapFeature = _cls("MapFeature")
ObjectState = _cls("ObjectState")
Track = _cls("Track")
DynamicMapState = _cls("DynamicMapState")
RequiredPrediction = _cls("RequiredPrediction")
Scenario = _cls("Scenario")

__all__ = [
    "DIFFICULTY_LEVELS",
    "LANE_STATES",
    "LANE_TYPES",
    "MAP_FEATURE_FIELDS",
    "OBJECT_TYPES",
    "ROAD_EDGE_TYPES",
    "ROAD_LINE_TYPES",
    "Crosswalk",
    "Driveway",
    "DynamicMapState",
    "LaneCenter",
    "MapFeature",
    "MapPoint",
    "ObjectState",
    "RequiredPrediction",
    "RoadEdge",
    "RoadLine",
    "Scenario",
    "SpeedBump",
    "StopSign",
    "Track",
    "TrafficSignalLaneState",
]
