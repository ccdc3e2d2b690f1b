"""Scenario-proto records: schema, decoder, conversion rules, format detection, errors.

Golden values come from outside the parser under test: the real records read with
protobuf's message API and the rules of scenario_conversion.cc written out plainly
here; the expectations of Waymo's own scenario_conversion_test.cc; the real v1.1
tf.Example record (Waymo's converter output), whose layout the rules must leave as
it is; the tf.Example reader on the same synthetic scenes.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import descriptor_pb2

from rasterkit.errors import RecordError
from rasterkit.scene import Scene
from rasterkit.womd import scenario_pb
from rasterkit.womd.formats import UnknownFormatError, detect_format, parse_record
from rasterkit.womd.scenario import (
    CONVERSIONS,
    FieldLengthError,
    FieldValueError,
    MissingFieldError,
    NotAScenarioError,
    ScenarioConversion,
    parse_scenario,
)
from rasterkit.womd.scenario_pb import Scenario
from rasterkit.womd.synthetic import encode_example, make_example, make_features, write_shard
from rasterkit.womd.synthetic_scenario import (
    converted_features,
    encode_scenario,
    make_scenario,
    write_scenario_shard,
)
from rasterkit.womd.tf_example import (
    FeatureLengthError,
    FeatureValueError,
    MissingFeatureError,
    parse_example,
    parse_scene,
)
from rasterkit.womd.tfrecord import iter_records

SRC = "gs://bucket/uncompressed/scenario/training.tfrecord-00003-of-01000"
SHARED_WOMD = Path(__file__).resolve().parents[2].parent / "shared" / "womd"
V11 = CONVERSIONS["1.1"]
CURRENT = 10

# --------------------------------------------------------------------------- helpers


def _real(env: str, name: str) -> bytes:
    value = os.environ.get(env)
    path = Path(value) if value else SHARED_WOMD / name
    if not path.is_file():
        pytest.skip(f"real WOMD Scenario record not found: set {env} or place it at {path}")
    return next(iter_records(path))[1]


@pytest.fixture(scope="module")
def one_scenario() -> bytes:
    """Scenario 637f20cafde22ff8: 83 tracks, 3 to predict, traffic lights."""
    return _real("RASTERKIT_WOMD_SCENARIO", "motion_data_one_scenario.tfrecord")


@pytest.fixture(scope="module")
def big_scenario() -> bytes:
    """Scenario ee519cf571686d19: 257 tracks (more than the 128 slots), 4 to predict."""
    return _real("RASTERKIT_WOMD_SCENARIO_INPUT", "womd_scenario_input.tfrecord")


def assert_same_scene(a: Scene, b: Scene) -> None:
    """Field by field: same dtypes, shapes and values (NaN never occurs in a Scene)."""

    def walk(x: object, y: object, path: str) -> None:
        if dataclasses.is_dataclass(x):
            assert type(x) is type(y), path
            for f in dataclasses.fields(x):
                walk(getattr(x, f.name), getattr(y, f.name), f"{path}.{f.name}")
        elif isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray), path
            assert (x.dtype, x.shape) == (y.dtype, y.shape), (
                path,
                x.dtype,
                y.dtype,
                x.shape,
                y.shape,
            )
            assert np.array_equal(x, y), (path, np.argwhere(x != y)[:5])
        else:
            assert x == y, (path, x, y)

    walk(a, b, "scene")


def _state(x: float = 0.0, y: float = 0.0, valid: bool = True, **kw: float) -> dict:
    fields = dict(center_x=x, center_y=y, center_z=1.0, length=4.5, width=2.0, height=1.6)
    fields.update(heading=0.25, velocity_x=3.0, velocity_y=-1.0, valid=valid)
    fields.update(kw)
    return fields


def small_scenario(n_tracks: int = 4, n_steps: int = 91) -> Scenario:
    """A small valid Scenario: ``n_tracks`` vehicles on a line, one lane, a crosswalk,
    one traffic light; the SDC is track 0, track 1 is to predict."""
    s = Scenario(scenario_id="small", sdc_track_index=0, current_time_index=CURRENT)
    s.timestamps_seconds.extend([0.1 * t for t in range(n_steps)])
    for k in range(n_tracks):
        track = s.tracks.add(id=100 + k, object_type=1)
        for t in range(n_steps):
            track.states.add(**_state(10.0 * k + t * 0.5, 2.0 * k))
    s.tracks_to_predict.add(track_index=1)
    lane = s.map_features.add(id=7).lane
    lane.type = 2
    for x in range(6):
        lane.polyline.add(x=float(x), y=0.0, z=0.0)
    crosswalk = s.map_features.add(id=3).crosswalk
    for x, y in ((0, 0), (4, 0), (4, 3), (0, 3)):
        crosswalk.polygon.add(x=float(x), y=float(y), z=0.0)
    for _ in range(n_steps):
        point = s.dynamic_map_states.add().lane_states.add(lane=7, state=6).stop_point
        point.x, point.y, point.z = 5.0, 0.0, 0.0
    return s


def raises_at(exc_type: type[RecordError], raw: bytes, field: str | None, **kw: object):
    """Parse ``raw`` as record 7 of SRC, expect ``exc_type`` naming shard, record, field."""
    with pytest.raises(exc_type) as info:
        parse_scenario(raw, SRC, 7, **kw)  # type: ignore[arg-type]
    err = info.value
    assert err.source == SRC and err.index == 7
    assert str(err).startswith(f"{SRC} record 7: ")
    if field is not None:
        assert err.field == field, str(err)
        assert field in str(err)
    return err


# --------------------------------------------------------------------------- schema

# (message, field, number, type, label) as in scenario.proto / map.proto.
_SCHEMA = [
    ("Scenario", "scenario_id", 5, "string", "optional"),
    ("Scenario", "timestamps_seconds", 1, "double", "repeated"),
    ("Scenario", "current_time_index", 10, "int32", "optional"),
    ("Scenario", "tracks", 2, "message", "repeated"),
    ("Scenario", "dynamic_map_states", 7, "message", "repeated"),
    ("Scenario", "map_features", 8, "message", "repeated"),
    ("Scenario", "sdc_track_index", 6, "int32", "optional"),
    ("Scenario", "objects_of_interest", 4, "int32", "repeated"),
    ("Scenario", "tracks_to_predict", 11, "message", "repeated"),
    ("Track", "id", 1, "int32", "optional"),
    ("Track", "object_type", 2, "enum", "optional"),
    ("Track", "states", 3, "message", "repeated"),
    ("ObjectState", "center_x", 2, "double", "optional"),
    ("ObjectState", "center_y", 3, "double", "optional"),
    ("ObjectState", "center_z", 4, "double", "optional"),
    ("ObjectState", "length", 5, "float", "optional"),
    ("ObjectState", "width", 6, "float", "optional"),
    ("ObjectState", "height", 7, "float", "optional"),
    ("ObjectState", "heading", 8, "float", "optional"),
    ("ObjectState", "velocity_x", 9, "float", "optional"),
    ("ObjectState", "velocity_y", 10, "float", "optional"),
    ("ObjectState", "valid", 11, "bool", "optional"),
    ("RequiredPrediction", "track_index", 1, "int32", "optional"),
    ("RequiredPrediction", "difficulty", 2, "enum", "optional"),
    ("DynamicMapState", "lane_states", 1, "message", "repeated"),
    ("TrafficSignalLaneState", "lane", 1, "int64", "optional"),
    ("TrafficSignalLaneState", "state", 2, "enum", "optional"),
    ("TrafficSignalLaneState", "stop_point", 3, "message", "optional"),
    ("MapFeature", "id", 1, "int64", "optional"),
    ("MapFeature", "lane", 3, "message", "optional"),
    ("MapFeature", "road_line", 4, "message", "optional"),
    ("MapFeature", "road_edge", 5, "message", "optional"),
    ("MapFeature", "stop_sign", 7, "message", "optional"),
    ("MapFeature", "crosswalk", 8, "message", "optional"),
    ("MapFeature", "speed_bump", 9, "message", "optional"),
    ("MapFeature", "driveway", 10, "message", "optional"),
    ("MapPoint", "x", 1, "double", "optional"),
    ("MapPoint", "y", 2, "double", "optional"),
    ("MapPoint", "z", 3, "double", "optional"),
    ("LaneCenter", "speed_limit_mph", 1, "double", "optional"),
    ("LaneCenter", "type", 2, "enum", "optional"),
    ("LaneCenter", "interpolating", 3, "bool", "optional"),
    ("LaneCenter", "polyline", 8, "message", "repeated"),
    ("LaneCenter", "entry_lanes", 9, "int64", "repeated"),
    ("LaneCenter", "exit_lanes", 10, "int64", "repeated"),
    ("RoadEdge", "type", 1, "enum", "optional"),
    ("RoadEdge", "polyline", 2, "message", "repeated"),
    ("RoadLine", "type", 1, "enum", "optional"),
    ("RoadLine", "polyline", 2, "message", "repeated"),
    ("StopSign", "lane", 1, "int64", "repeated"),
    ("StopSign", "position", 2, "message", "optional"),
    ("Crosswalk", "polygon", 1, "message", "repeated"),
    ("SpeedBump", "polygon", 1, "message", "repeated"),
    ("Driveway", "polygon", 1, "message", "repeated"),
]


def test_schema_matches_the_published_protos() -> None:
    fdp = descriptor_pb2.FieldDescriptorProto
    types = {
        getattr(fdp, f"TYPE_{t.upper()}"): t
        for t in ("string", "double", "float", "int32", "int64", "bool", "enum", "message")
    }
    labels = {fdp.LABEL_OPTIONAL: "optional", fdp.LABEL_REPEATED: "repeated"}
    file = descriptor_pb2.FileDescriptorProto()
    scenario_pb.FILE_DESCRIPTOR.CopyToProto(file)
    assert file.syntax in ("", "proto2")  # proto2 is written as the default, ""
    declared = set()
    packed = set()
    for message in file.message_type:
        for field in message.field:
            declared.add(
                (message.name, field.name, field.number, types[field.type], labels[field.label])
            )
            if field.options.packed:
                packed.add((message.name, field.name))
    assert declared == set(_SCHEMA)
    # Only the lane connections are packed, as the schema says ([packed = true]).
    assert packed == {("LaneCenter", "entry_lanes"), ("LaneCenter", "exit_lanes")}
    assert scenario_pb.MapFeature.DESCRIPTOR.oneofs_by_name["feature_data"].fields


# --------------------------------------------------------------------------- real records


def _message_decode(raw: bytes) -> dict:
    """What the compiled decoder must find, read with protobuf's message API."""
    s = Scenario.FromString(raw)
    points, features = [], []
    for f in s.map_features:
        kind = f.WhichOneof("feature_data")
        data = getattr(f, kind)
        if kind == "stop_sign":
            pts = [data.position]
        else:
            pts = list(data.polyline if hasattr(data, "polyline") else data.polygon)
        sub = data.type if hasattr(data, "type") and data.HasField("type") else -1
        features.append((f.id, scenario_pb.MAP_FEATURE_FIELDS[kind], sub, len(pts)))
        points += [(p.x, p.y, p.z) for p in pts]
    lanes = [
        (ls.lane, ls.state, ls.stop_point.x, ls.stop_point.y)
        for d in s.dynamic_map_states
        for ls in d.lane_states
    ]
    current = [t.states[CURRENT] for t in s.tracks]
    return dict(
        tracks=[
            (
                t.id,
                t.object_type,
                len(t.states),
                sum(x.valid for x in t.states),
                t.states[CURRENT].valid,
            )
            for t in s.tracks
        ],
        current=[(c.center_x, c.center_y) if c.ByteSize() > 11 else (0.0, 0.0) for c in current],
        features=features,
        points=points,
        lanes=lanes,
        ttp=[(r.track_index, r.difficulty) for r in s.tracks_to_predict],
        ooi=list(s.objects_of_interest),
        timestamps=len(s.timestamps_seconds),
        sdc=s.sdc_track_index,
        scenario_id=s.scenario_id,
    )


@pytest.mark.real
@pytest.mark.parametrize("which", ["one_scenario", "big_scenario"])
def test_decoder_reads_what_protobuf_reads(which: str, request: pytest.FixtureRequest) -> None:
    from rasterkit.womd import _scenario_tracks as tr
    from rasterkit.womd import _scenario_wire as w
    from rasterkit.womd.scenario_decode import run_decoder

    raw = request.getfixturevalue(which)
    expected = _message_decode(raw)
    d = run_decoder(raw)
    assert d is not None
    t = d.tracks
    got_tracks = [
        tuple(int(v) for v in row)
        for row in t[:, [tr.T_ID, tr.T_TYPE, tr.T_STATES, tr.T_VALID, tr.T_CURRENT_VALID]]
    ]
    assert got_tracks == [tuple(int(v) for v in row) for row in expected["tracks"]]
    cur = d.tcur.view(np.float64)
    valid_cur = t[:, tr.T_CURRENT_VALID] > 0
    assert np.array_equal(cur[valid_cur], np.array(expected["current"])[valid_cur])
    feats = [tuple(int(v) for v in (r[0], r[1], r[2], r[4] - r[3])) for r in d.feats]
    assert feats == expected["features"]
    assert np.array_equal(d.pbits.view(np.float64), np.array(expected["points"]))
    lanes = [(int(a), int(b)) for a, b in d.lints]
    assert lanes == [(e[0], e[1]) for e in expected["lanes"]]
    stop = d.lbits.view(np.float64)
    assert np.array_equal(stop, np.array([e[2:] for e in expected["lanes"]]).reshape(-1, 2))
    assert [tuple(int(v) for v in r) for r in d.ttp] == expected["ttp"]
    assert d.ooi.tolist() == expected["ooi"]
    assert d.count(w.M_TIMESTAMPS) == expected["timestamps"] == 91
    assert d.count(w.M_SDC) == expected["sdc"]
    assert d.raw[d.count(w.M_SID_START) : d.count(w.M_SID_END)].decode() == expected["scenario_id"]


def reference_slots(s: Scenario, max_agents: int = 128) -> tuple[list[int], int]:
    """AddSdcAndAgentsStateFeatures written out plainly on the message: modeled
    agents (listed, valid at the current step, at most 8) by id, then the others
    valid at the current step by distance to the SDC, then by valid states."""
    modeled: list[int] = []
    for required in s.tracks_to_predict:
        k = required.track_index
        if s.tracks[k].states[CURRENT].valid and k not in modeled and len(modeled) < 8:
            modeled.append(k)
    modeled.sort(key=lambda k: s.tracks[k].id)
    sdc = s.tracks[s.sdc_track_index].states[CURRENT]

    def key(k: int) -> tuple[int, float]:
        state = s.tracks[k].states[CURRENT]
        if state.valid:
            return 0, math.hypot(state.center_x - sdc.center_x, state.center_y - sdc.center_y)
        return 1, -sum(x.valid for x in s.tracks[k].states)

    context = sorted((k for k in range(len(s.tracks)) if k not in modeled), key=key)
    return (modeled + context)[:max_agents], len(modeled)


def check_agents_against_message(scene: Scene, s: Scenario) -> None:
    """Every slot of the scene against the tracks of the message."""
    slots, n_modeled = reference_slots(s)
    a = scene.agents
    assert len(a) == 128
    sdc_id = s.tracks[s.sdc_track_index].id
    interest = set(s.objects_of_interest)
    for slot in range(128):
        if slot >= len(slots):  # padding
            assert a.id[slot] == -1 and a.type[slot] == -1 and not a.valid[slot].any()
            assert not (a.tracks_to_predict[slot] or a.is_sdc[slot] or a.objects_of_interest[slot])
            assert (a.xy[slot] == -1).all() and (a.heading[slot] == -1).all()
            continue
        track = s.tracks[slots[slot]]
        assert a.id[slot] == track.id and a.type[slot] == track.object_type
        assert a.tracks_to_predict[slot] == (slot < n_modeled)
        assert a.is_sdc[slot] == (track.id == sdc_id)
        assert a.objects_of_interest[slot] == (track.id in interest)
        valid = np.array([x.valid for x in track.states])
        assert np.array_equal(a.valid[slot], valid)
        for name, got in (
            ("center_x", a.xy[slot, :, 0]),
            ("center_y", a.xy[slot, :, 1]),
            ("length", a.length[slot]),
            ("width", a.width[slot]),
            ("heading", a.heading[slot]),
            ("velocity_x", a.velocity[slot, :, 0]),
            ("velocity_y", a.velocity[slot, :, 1]),
        ):
            want = np.array([getattr(x, name) for x in track.states], np.float64)
            want = np.where(valid, want.astype(np.float32), np.float32(-1))
            assert np.array_equal(got, want), (slot, name)


@pytest.mark.real
def test_real_scenario_slots(one_scenario: bytes) -> None:
    s = Scenario.FromString(one_scenario)
    scene = parse_scenario(one_scenario, SRC, 0)
    assert scene.scenario_id == "637f20cafde22ff8"
    assert len(s.tracks) == 83 and len(s.tracks_to_predict) == 3
    check_agents_against_message(scene, s)
    a = scene.agents
    # The three tracks to predict take slots 0-2, by id; the SDC (distance 0) is next.
    listed = sorted(s.tracks[r.track_index].id for r in s.tracks_to_predict)
    assert a.id[:3].tolist() == listed and a.tracks_to_predict.sum() == 3
    assert np.flatnonzero(a.is_sdc).tolist() == [3]
    assert a.id[3] == s.tracks[s.sdc_track_index].id
    assert (a.id >= 0).sum() == 83 and (a.id[83:] == -1).all()


@pytest.mark.real
def test_real_scenario_over_128_tracks(big_scenario: bytes) -> None:
    s = Scenario.FromString(big_scenario)
    scene = parse_scenario(big_scenario, SRC, 0)
    assert scene.scenario_id == "ee519cf571686d19"
    assert len(s.tracks) == 257 and len(s.tracks_to_predict) == 4
    check_agents_against_message(scene, s)
    a = scene.agents
    assert (a.id >= 0).all() and len(set(a.id.tolist())) == 128  # 129 tracks dropped
    assert a.tracks_to_predict[:4].all() and a.tracks_to_predict.sum() == 4
    assert sorted(a.id[a.objects_of_interest].tolist()) == sorted(s.objects_of_interest)
    # Context order: valid at step 10 by distance to the SDC, then by valid states.
    sdc = np.flatnonzero(a.is_sdc)[0]
    cur = a.valid[4:, CURRENT]
    n_valid = int(cur.sum())
    assert cur[:n_valid].all() and not cur[n_valid:].any()
    d = np.hypot(*(a.xy[4 : 4 + n_valid, CURRENT] - a.xy[sdc, CURRENT]).T)
    assert (np.diff(d) >= -1e-3).all()
    counts = a.valid[4 + n_valid :].sum(axis=1)
    assert (np.diff(counts) <= 0).all()
    # Every dropped track is "later" than the last slot by the same ordering.
    slots, _ = reference_slots(s, 257)
    assert [s.tracks[k].id for k in slots[:128]] == a.id.tolist()


def _expected_roadgraph(s: Scenario, polyline_step: int | None, polygon_spacing: float) -> dict:
    """{id: (type, xy)} from the message: polylines every point (``polyline_step``
    None) or every ``polyline_step``-th point plus the last one unless within 1 cm
    (Waymo's re-sampling at twice the 0.5 m source spacing lands on the source
    points); polygons by their sides and back to the first vertex."""
    base = {"lane": 0, "road_line": 5, "road_edge": 14}
    out = {}
    for f in s.map_features:
        kind = f.WhichOneof("feature_data")
        data = getattr(f, kind)
        if kind in base:
            rtype = base[kind] + data.type
            p = np.array([(q.x, q.y, q.z) for q in data.polyline])
            if polyline_step is not None and len(p) > 1:
                kept = p[: len(p) - 1 : polyline_step]
                if np.sum((p[-1] - kept[-1]) ** 2) > 1e-4:
                    kept = np.vstack([kept, p[-1]])
                p = kept
        elif kind == "stop_sign":
            rtype, p = 17, np.array([(data.position.x, data.position.y, data.position.z)])
        else:
            rtype = {"crosswalk": 18, "speed_bump": 19, "driveway": 20}[kind]
            v = np.array([(q.x, q.y, q.z) for q in data.polygon])
            samples = []
            for i in range(len(v)):
                start, end = v[i], v[(i + 1) % len(v)]
                if polygon_spacing <= 0:
                    samples.append(start)
                    continue
                n = max(int(1 + np.linalg.norm(end - start) / polygon_spacing), 2)
                samples += [start + (end - start) * j / (n - 1) for j in range(n - 1)]
            p = np.array([*samples, v[0]])
        out[f.id] = (rtype, p[:, :2].astype(np.float32))
    return out


@pytest.mark.real
@pytest.mark.parametrize("which", ["one_scenario", "big_scenario"])
@pytest.mark.parametrize("version", ["1.1", "1.2"])
def test_real_scenario_roadgraph(which: str, version: str, request: pytest.FixtureRequest) -> None:
    raw = request.getfixturevalue(which)
    s = Scenario.FromString(raw)
    rg = parse_scenario(raw, version=version).roadgraph
    step = None if version == "1.1" else 2
    expected = _expected_roadgraph(s, step, CONVERSIONS[version].polygon_sample_spacing)
    assert rg.ids.tolist() == sorted(expected)
    assert len(rg.xy) <= CONVERSIONS[version].max_roadgraph_samples
    for i, pid in enumerate(rg.ids.tolist()):
        rtype, xy = expected[pid]
        assert rg.types[i] == rtype, pid
        got = rg.xy[rg.offsets[i] : rg.offsets[i + 1]]
        assert np.array_equal(got, xy), pid  # interpolation at alpha 0: the source point
    assert set(np.unique(rg.types)) <= set(range(21))


@pytest.mark.real
def test_real_scenario_traffic_lights(one_scenario: bytes) -> None:
    s = Scenario.FromString(one_scenario)
    tl = parse_scenario(one_scenario).traffic_lights
    assert tl.state.shape == (91, 16)
    for t, step in enumerate(s.dynamic_map_states):
        n = len(step.lane_states)
        assert n == 12  # this scenario's signals, every step
        assert tl.valid[t, :n].all() and not tl.valid[t, n:].any()
        assert tl.lane_id[t, :n].tolist() == [x.lane for x in step.lane_states]
        assert tl.state[t, :n].tolist() == [x.state for x in step.lane_states]
        want = np.array([(x.stop_point.x, x.stop_point.y) for x in step.lane_states], np.float32)
        assert np.array_equal(tl.xy[t, :n], want)
        assert (tl.state[t, n:] == -1).all() and (tl.lane_id[t, n:] == -1).all()
        assert (tl.xy[t, n:] == -1).all()


@pytest.mark.real
def test_budget_and_type_priority(one_scenario: bytes) -> None:
    """v1.2+: lanes fill the budget first; v1.1: map order (road lines and edges come
    first in this map), each sample copied until the budget is spent."""
    s = Scenario.FromString(one_scenario)
    small = dataclasses.replace(CONVERSIONS["1.2"], max_roadgraph_samples=500)
    rg = parse_scenario(one_scenario, conversion=small).roadgraph
    assert len(rg.xy) == 500 and set(rg.types.tolist()) <= {0, 1, 2, 3}
    small11 = dataclasses.replace(V11, max_roadgraph_samples=500)
    rg11 = parse_scenario(one_scenario, conversion=small11).roadgraph
    assert len(rg11.xy) == 500
    first_kind = s.map_features[0].WhichOneof("feature_data")
    assert first_kind in ("road_line", "road_edge")
    assert not set(rg11.types.tolist()) & {0, 1, 2, 3}
    # The features kept are the first in map order; the last one may be cut short.
    kept = {f.id for f in s.map_features}
    order = [f.id for f in s.map_features if f.id in set(rg11.ids.tolist())]
    assert order == [f.id for f in s.map_features][: len(order)] and set(order) <= kept


@pytest.mark.real
def test_real_tf_example_is_laid_out_as_the_rules_say(real_record: Path) -> None:
    """Waymo's own converted record (v1.1): its agent slots and traffic-light slots
    are already in the order the conversion rules give."""
    features = parse_example(next(iter_records(real_record))[1])
    again = converted_features(features)
    for name, values in features.items():
        assert np.array_equal(values, again[name]), name
    assert features["state/tracks_to_predict"][:8].all()


# --------------------------------------------------------------------------- Waymo's tests


def _polyline_scene(points: list[tuple[float, float, float]], conversion: ScenarioConversion):
    s = small_scenario(2)
    del s.map_features[:]
    lane = s.map_features.add(id=2).lane
    for x, y, z in points:
        lane.polyline.add(x=x, y=y, z=z)
    return parse_scenario(s.SerializeToString(), conversion=conversion).roadgraph


_MAP_FEATURE = [(1, 1, 1), (1, 1.5, 1), (1.5, 1.5, 1), (2.20710678119, 2.20710678119, 1),
                (2.20710678119, 2.70710678119, 1)]  # fmt: skip


@pytest.mark.parametrize(
    "spacing, expected",
    [
        # AddInterpolatedRoadgraphSamples.InterpolateEqualToSource
        (0.5, [(1, 1), (1, 1.5), (1.5, 1.5), (2.2071068, 2.2071068), (2.2071068, 2.7071068)]),
        # InterpolateDoubleSource
        (1.0, [(1, 1), (1.5, 1.5), (2.2071068, 2.7071068)]),
        # InterpolateFractional
        (0.75, [(1, 1), (1.20581, 1.48706), (2.20711, 2.20711), (2.20711, 2.70711)]),
    ],
)
def test_interpolation_as_waymos_tests(spacing: float, expected: list) -> None:
    rg = _polyline_scene(_MAP_FEATURE, ScenarioConversion(polyline_sample_spacing=spacing))
    assert rg.ids.tolist() == [2]
    assert np.allclose(rg.xy, np.array(expected, np.float32), atol=1e-4, rtol=0)


def test_crosswalk_as_waymos_test() -> None:
    """ConvertExampleUtils.AddCrosswalk: a 9 x 6 rectangle sampled every 3 m."""
    s = small_scenario(2)
    del s.map_features[:]
    crosswalk = s.map_features.add(id=2).crosswalk
    for x, y in ((0, 0), (9, 0), (9, 6), (0, 6)):
        crosswalk.polygon.add(x=float(x), y=float(y), z=0.0)
    conversion = ScenarioConversion(polygon_sample_spacing=3.0, max_roadgraph_samples=10000)
    rg = parse_scenario(s.SerializeToString(), conversion=conversion).roadgraph
    expected = [(0, 0), (3, 0), (6, 0), (9, 0), (9, 3), (9, 6), (6, 6), (3, 6), (0, 6), (0, 3),
                (0, 0)]  # fmt: skip
    assert rg.types.tolist() == [18]
    assert np.array_equal(rg.xy, np.array(expected, np.float32))


def test_convert_as_waymos_test() -> None:
    """ScenarioToExample.Convert, on 91 steps: tracks 101-104, 103 invalid at the
    current step; SDC 101; to predict 102 and 104; of interest 102 and 103; four
    agent slots; a stop sign (map feature 1) listed before a lane (2); six samples."""
    s = Scenario(scenario_id="123", sdc_track_index=0)
    s.timestamps_seconds.extend([1.0 + t for t in range(91)])
    centres = {101: (0.5, 0.2), 102: (1.5, 1.2), 103: (2.5, 2.2), 104: (2.5, 2.2)}
    for track_id, (x, y) in centres.items():
        track = s.tracks.add(id=track_id, object_type=2 if track_id == 103 else 1)
        for t in range(91):
            valid = track_id != 103 or t == 0
            track.states.add(**_state(x + 0.1 * t, y + 0.1 * t, valid=valid))
    s.map_features.add(id=1).stop_sign.position.CopyFrom(scenario_pb.MapPoint(x=5, y=5, z=3))
    lane = s.map_features.add(id=2).lane
    lane.type = 2
    for y in (1, 2, 3):
        lane.polyline.add(x=1.0, y=float(y), z=1.0)
    for _ in range(91):
        ls = s.dynamic_map_states.add().lane_states.add(lane=2, state=1)
        ls.stop_point.x, ls.stop_point.z = 2.0, 3.0
    s.objects_of_interest.extend([102, 103])
    s.tracks_to_predict.add(track_index=1, difficulty=1)
    s.tracks_to_predict.add(track_index=3, difficulty=2)
    conversion = ScenarioConversion(
        max_num_agents=4,
        max_roadgraph_samples=6,
        polyline_sample_spacing=0,
        polygon_sample_spacing=0,
        max_traffic_lights=2,
    )
    scene = parse_scenario(s.SerializeToString(), conversion=conversion)
    a = scene.agents
    assert scene.scenario_id == "123"
    assert a.id.tolist() == [102, 104, 101, 103]
    assert a.type.tolist() == [1, 1, 1, 2]
    assert a.is_sdc.tolist() == [False, False, True, False]
    assert a.tracks_to_predict.tolist() == [True, True, False, False]
    assert a.objects_of_interest.tolist() == [True, False, False, True]
    assert a.valid[:, CURRENT].tolist() == [True, True, True, False]
    assert a.valid[:, 0].all()
    assert np.allclose(a.xy[:, 0, 0], [1.5, 2.5, 0.5, 2.5])
    assert (a.xy[3, 1:] == -1).all()
    rg = scene.roadgraph  # samples: lane (priority) then stop sign; grouped by id
    assert rg.ids.tolist() == [1, 2] and rg.types.tolist() == [17, 2]
    assert rg.offsets.tolist() == [0, 1, 4]
    assert rg.xy.tolist() == [[5, 5], [1, 1], [1, 2], [1, 3]]
    # Three samples: the lane's (it comes first); in map order, the stop sign and two.
    raw = s.SerializeToString()
    three = dataclasses.replace(conversion, max_roadgraph_samples=3)
    assert parse_scenario(raw, conversion=three).roadgraph.ids.tolist() == [2]
    in_map_order = dataclasses.replace(three, prioritize_types=False)
    rg = parse_scenario(raw, conversion=in_map_order).roadgraph
    assert rg.ids.tolist() == [1, 2] and rg.offsets.tolist() == [0, 1, 3]
    tl = scene.traffic_lights  # AddTrafficLightStateFeatures.Normal
    assert tl.state.shape == (91, 2)
    assert tl.valid[:, 0].all() and not tl.valid[:, 1].any()
    assert (tl.lane_id[:, 0] == 2).all() and (tl.state[:, 0] == 1).all()
    assert (tl.xy[:, 0] == [2, 0]).all() and (tl.xy[:, 1] == -1).all()
    assert (tl.state[:, 1] == -1).all() and (tl.lane_id[:, 1] == -1).all()


# --------------------------------------------------------------------------- synthetic


@pytest.mark.parametrize("seed", [0, 3, 7])
def test_synthetic_scene_both_ways(seed: int) -> None:
    features = make_features(seed)
    from_example = parse_scene(encode_example(converted_features(features)))
    from_scenario = parse_scenario(encode_scenario(features), version="1.1")
    assert_same_scene(from_example, from_scenario)
    assert from_scenario.agents.tracks_to_predict.sum() >= 4
    assert len(from_scenario.roadgraph) > 20 and from_scenario.traffic_lights.valid.any()


def test_synthetic_scene_both_ways_v12() -> None:
    """v1.2 re-samples the map; agents and lights are the same as with v1.1, and each
    0.5 m polyline keeps every other point (plus its end)."""
    features = make_features(4, version="1.2")
    expected = parse_scene(encode_example(converted_features(features)))
    got = parse_scenario(encode_scenario(features))
    assert_same_scene(
        dataclasses.replace(expected, roadgraph=got.roadgraph), got
    )  # agents, lights, id
    a, b = expected.roadgraph, got.roadgraph
    assert a.ids.tolist() == b.ids.tolist() and a.types.tolist() == b.types.tolist()
    for i, rtype in enumerate(a.types.tolist()):
        src = a.xy[a.offsets[i] : a.offsets[i + 1]]
        out = b.xy[b.offsets[i] : b.offsets[i + 1]]
        if rtype in (17, 18, 19):
            continue
        want = src[: len(src) - 1 : 2]
        if len(src) == 1 or np.sum((src[-1].astype(np.float64) - want[-1]) ** 2) > 1e-4:
            want = np.vstack([want, src[-1:]])
        assert np.array_equal(out, want), i


def test_write_scenario_shard_matches_write_shard(tmp_path: Path) -> None:
    examples = write_shard(tmp_path / "tf_example.tfrecord", 2, seed=5)
    scenarios = write_scenario_shard(tmp_path / "scenario.tfrecord", 2, seed=5)
    pairs = zip(iter_records(examples), iter_records(scenarios), strict=True)
    for index, ((_, ex), (_, sc)) in enumerate(pairs):
        assert detect_format(ex) == "tf_example" and detect_format(sc) == "scenario"
        want = parse_scene(encode_example(converted_features(parse_example(ex))))
        got = parse_record(sc, source=scenarios, index=index, version="1.1")
        assert_same_scene(want, got)


def test_parse_record_dispatches(tmp_path: Path) -> None:
    ex, sc = make_example(2), make_scenario(2)
    assert_same_scene(parse_record(ex), parse_scene(ex))
    assert_same_scene(parse_record(sc), parse_scenario(sc))
    assert_same_scene(parse_record(sc, format="scenario", version="1.1"),
                      parse_scenario(sc, version="1.1"))  # fmt: skip
    with pytest.raises(NotAScenarioError, match=r"tf\.Example"):
        parse_record(ex, format="scenario", source=SRC, index=1)
    with pytest.raises(RecordError):
        parse_record(sc, format="tf_example")
    with pytest.raises(ValueError, match="format"):
        parse_record(sc, format="proto")
    with pytest.raises(UnknownFormatError) as info:
        parse_record(b"\xff\xff\xff", source=SRC, index=4)
    assert info.value.source == SRC and info.value.index == 4


# --------------------------------------------------------------------------- detection


@pytest.mark.real
def test_detect_real_records(one_scenario: bytes, big_scenario: bytes, real_record: Path) -> None:
    assert detect_format(one_scenario) == "scenario"
    assert detect_format(big_scenario) == "scenario"
    assert detect_format(next(iter_records(real_record))[1]) == "tf_example"


@pytest.mark.parametrize(
    "raw",
    [
        b"",
        b"\x07",
        b"\xff" * 12,
        bytes(range(64)),
        b"\x08\x01",
        b"\x0a\x05abc",
        np.random.default_rng(0).bytes(4096),
    ],
    ids=["empty", "tag only", "0xff", "0..63", "varint field 1", "short", "random"],
)
def test_detect_garbage(raw: bytes) -> None:
    with pytest.raises(UnknownFormatError) as info:
        detect_format(raw, source=SRC, index=2)
    assert info.value.source == SRC and info.value.index == 2


def test_detect_layouts() -> None:
    s = small_scenario()
    assert detect_format(s.SerializeToString()) == "scenario"
    # Packed timestamps (field 1, length-delimited, like a tf.Example's one field).
    packed = _packed_timestamps(s)
    assert packed[0] == 0x0A and detect_format(packed) == "scenario"
    assert_same_scene(parse_scenario(packed), parse_scenario(s.SerializeToString()))
    # A tf.Example, also merged with itself (two "features" fields).
    ex = make_example(1)
    assert detect_format(ex) == "tf_example" and detect_format(ex + ex) == "tf_example"
    assert detect_format(b"\x0a\x00") == "tf_example"  # an empty tf.Example
    assert detect_format(Scenario(scenario_id="x").SerializeToString()) == "scenario"


def _packed_timestamps(s: Scenario) -> bytes:
    """``s`` with timestamps_seconds written packed, first."""
    values = np.array(s.timestamps_seconds, "<f8").tobytes()
    rest = Scenario()
    rest.CopyFrom(s)
    del rest.timestamps_seconds[:]
    return b"\x0a" + _varint(len(values)) + values + rest.SerializeToString()


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        out.append((n & 0x7F) | (0x80 if n > 0x7F else 0))
        n >>= 7
        if not n:
            return bytes(out)


# --------------------------------------------------------------------------- wire layouts


def test_any_layout_reads_the_same() -> None:
    """States with some fields unset, fields in another order, unknown fields, a
    deprecated group, merged tracks: the same scene as protobuf's own reading."""
    s = small_scenario()
    partial = s.tracks[2].states[CURRENT + 1]
    partial.Clear()
    partial.center_x, partial.center_y, partial.valid = 1.5, -2.5, True
    base = parse_scenario(s.SerializeToString())
    assert base.agents.length[2 + 0, CURRENT + 1] == 0  # absent: proto2 default
    raw = s.SerializeToString()
    unknown = b"\xa8\x06\x05" + b"\xb2\x06\x03abc"  # fields 101 (varint), 102 (bytes)
    assert_same_scene(parse_scenario(unknown + raw), base)
    group = b"\xab\x06" + b"\x08\x01" + b"\xac\x06"  # group 101 { 1: 1 }
    assert_same_scene(parse_scenario(group + raw), base)
    # Tracks split in two messages merge (repeated fields concatenate).
    first, second = Scenario(), Scenario()
    first.CopyFrom(s)
    del first.tracks[2:]
    second.tracks.extend(s.tracks[2:])
    assert_same_scene(parse_scenario(first.SerializeToString() + second.SerializeToString()), base)


def test_testing_split_history_only() -> None:
    """11 steps (history and current): the future is padded invalid, as the converter
    pads it."""
    s = small_scenario(n_steps=CURRENT + 1)
    scene = parse_scenario(s.SerializeToString())
    assert scene.agents.valid.shape == (128, 91)
    assert scene.agents.valid[:4, : CURRENT + 1].all() and not scene.agents.valid[:, 11:].any()
    assert scene.traffic_lights.valid[: CURRENT + 1, 0].all()
    assert not scene.traffic_lights.valid[CURRENT + 1 :].any()


def test_unset_type_and_invalid_interest() -> None:
    s = small_scenario()
    s.tracks[3].object_type = 0  # TYPE_UNSET: all its states invalid
    s.tracks[2].states[CURRENT].valid = False
    s.objects_of_interest.append(102)  # not valid at the current step: still flagged
    a = parse_scenario(s.SerializeToString()).agents
    slot = {int(i): k for k, i in enumerate(a.id.tolist())}
    assert a.type[slot[103]] == 0 and not a.valid[slot[103]].any()
    assert a.objects_of_interest[slot[102]] and a.objects_of_interest.sum() == 1
    assert a.tracks_to_predict.tolist()[:1] == [True] and a.id[0] == 101


# --------------------------------------------------------------------------- errors


def test_not_a_scenario() -> None:
    for raw in (b"\xff\xfe\xfd", b"\x0a\x80", b"", b"\x12\x05\x0a\x03abc"[:4]):
        raises_at(NotAScenarioError, raw, None)
    err = raises_at(NotAScenarioError, make_example(0), None)
    assert "tf.Example" in str(err)


@pytest.mark.parametrize("field", ["scenario_id", "tracks", "map_features", "timestamps_seconds"])
def test_missing_fields(field: str) -> None:
    s = small_scenario()
    s.ClearField(field)
    err = raises_at(MissingFieldError, s.SerializeToString(), field)
    assert isinstance(err, MissingFeatureError)  # what tf.Example input raises


def test_track_states_not_91() -> None:
    s = small_scenario()
    del s.tracks[2].states[-1]
    err = raises_at(FieldLengthError, s.SerializeToString(), "tracks[2].states")
    assert "90 states" in str(err) and isinstance(err, FeatureLengthError)
    s = small_scenario()
    del s.timestamps_seconds[-1]
    raises_at(FieldLengthError, s.SerializeToString(), "timestamps_seconds")
    s = small_scenario(n_steps=CURRENT + 1)
    for _ in range(80):
        s.tracks[1].states.add(valid=False)
    raises_at(FieldLengthError, s.SerializeToString(), "tracks[1].states")


@pytest.mark.parametrize(
    "name, value, field",
    [
        ("center_x", math.nan, "tracks[1].states[20].center_x"),
        ("center_y", math.inf, "tracks[1].states[20].center_y"),
        ("heading", -math.inf, "tracks[1].states[20].heading"),
        ("length", math.nan, "tracks[1].states[20].length"),
        ("velocity_y", math.nan, "tracks[1].states[20].velocity_y"),
        ("center_x", 1e300, "tracks[1].states[20].center_x"),  # inf as float32
    ],
)
def test_non_finite_agent_state(name: str, value: float, field: str) -> None:
    s = small_scenario()
    setattr(s.tracks[1].states[20], name, value)
    err = raises_at(FieldValueError, s.SerializeToString(), field)
    assert isinstance(err, FeatureValueError)
    s.tracks[1].states[20].valid = False  # invalid states may hold anything
    parse_scenario(s.SerializeToString())


def test_non_finite_sort_key_and_dropped_tracks() -> None:
    s = small_scenario(130)
    s.tracks[129].states[CURRENT].center_y = math.nan  # a sort key: always checked
    raises_at(FieldValueError, s.SerializeToString(), f"tracks[129].states[{CURRENT}].center_y")
    s = small_scenario(130)
    s.tracks[129].states[5].heading = math.nan  # the farthest track: dropped, unchecked
    assert 129 + 100 not in parse_scenario(s.SerializeToString()).agents.id.tolist()


def test_non_finite_map_and_light() -> None:
    s = small_scenario()
    s.map_features[0].lane.polyline[3].x = math.nan
    raises_at(
        FieldValueError, s.SerializeToString(), "map_features[0].lane.polyline[3].x", version="1.1"
    )
    raises_at(FieldValueError, s.SerializeToString(), "map_features[0].lane.polyline[3].x")
    s = small_scenario()
    s.map_features[1].crosswalk.polygon[2].z = math.inf  # sampled by 3D side length
    raises_at(FieldValueError, s.SerializeToString(), "map_features[1].crosswalk.polygon[2].z")
    parse_scenario(s.SerializeToString(), version="1.1")  # vertices only: z unused
    s = small_scenario()
    s.dynamic_map_states[30].lane_states[0].stop_point.y = math.nan
    raises_at(
        FieldValueError, s.SerializeToString(), "dynamic_map_states[30].lane_states[0].stop_point.y"
    )


def test_bad_indices_and_id() -> None:
    s = small_scenario()
    s.sdc_track_index = 4
    raises_at(FieldValueError, s.SerializeToString(), "sdc_track_index")
    s = small_scenario()
    s.tracks_to_predict.add(track_index=9)
    raises_at(FieldValueError, s.SerializeToString(), "tracks_to_predict[1].track_index")
    raw = small_scenario().SerializeToString()
    bad_id = raw.replace(b"\x2a\x05small", b"\x2a\x05sm\xffll")
    raises_at(FieldValueError, bad_id, "scenario_id")


def test_warm_up() -> None:
    from rasterkit.womd.scenario import warm_up

    warm_up()


def test_error_relocates() -> None:
    s = small_scenario()
    s.ClearField("tracks")
    with pytest.raises(MissingFieldError) as info:
        parse_scenario(s.SerializeToString())
    moved = info.value.at(SRC, 3)
    assert isinstance(moved, MissingFieldError) and moved.field == "tracks"
    assert str(moved).startswith(f"{SRC} record 3: ")
