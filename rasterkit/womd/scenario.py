"""Parse WOMD ``Scenario`` records (``uncompressed/scenario/`` shards) into :class:`Scene`.

WOMD ships every split twice: as tf.Example records and as
``waymo.open_dataset.Scenario`` protos. :func:`parse_scenario` reads the second kind
straight into the scene model that :func:`rasterkit.womd.tf_example.parse_scene` builds
from the first, and gives what parse_scene gives for the tf.Example that Waymo's own
converter (``src/waymo_open_dataset/data_conversion/scenario_conversion.cc``,
``ScenarioToExample``) makes of the same Scenario: same agent slots, flags, types
and -1 padding, same roadgraph samples grouped the same way, same traffic-light
slots. Presets, layers and the store downstream see no difference.

Conversion rules (the function of scenario_conversion.cc that each follows):

Agents (``AddSdcAndAgentsStateFeatures``, ``GetModeledAgents``, ``AddStateFeatures``)
    Step t of the scene is ``states[t]`` (``last_timestamps_step`` 90, current step
    90 - 80 = 10; ``current_time_index`` is not read, as there). Modeled agents: the
    ``tracks_to_predict`` entries, in order, whose state at step 10 is valid, at most
    8; they take the first slots, sorted by track id, with ``tracks_to_predict`` set.
    Every other track is a context agent, sorted: valid at step 10 first, by
    distance to the SDC at step 10 (``hypot`` of the double centres); then the
    others by their number of valid states, most first. They fill the slots up to
    128 (``max_num_agents``); the rest are dropped, and free slots are padding (id
    and type -1, all states invalid). Waymo sorts with ``std::sort``, which leaves
    ties in an unspecified order; here ties keep track order. ``is_sdc``: the track
    at ``sdc_track_index``. ``objects_of_interest``: the first track with each id
    listed, valid or not. ``id`` and ``type`` go through float32 as in
    ``state/id`` and ``state/type``; x, y, length, width, heading (``bbox_yaw``) and
    velocity_x/y through float32; a state is valid when ``valid`` is set and the
    track's type is not ``TYPE_UNSET``; invalid states hold -1 everywhere.
Roadgraph (``AddRoadGraphSamples``, ``AddRoadgraphSample``, ``GetMapFeatureType``,
``AddInterpolatedRoadGraphSamples``, ``AddPolygonSamples``, ``AddSampledPolygonSegment``)
    Types: lane 0-3 by lane type; road line 5 + its type (unknown 5, broken single
    white 6 ... passing double yellow 13); road edge 14 + its type (unknown 14,
    boundary 15, median 16); stop sign 17 (its position, one sample); crosswalk 18,
    speed bump 19, driveway 20 (polygons). Ids: the map feature's id. Order and
    budget depend on the WOMD version (:data:`CONVERSIONS`):

    * v1.2 and later (the published converter with its default config): features by
      type priority (lanes, road lines, stop signs, crosswalks, speed bumps, road
      edges, then the rest in map order), polylines re-sampled every 1.0 m from the
      0.5 m source spacing (linear at the ends, Catmull-Rom inside, the last point
      kept unless within 1 cm of the previous sample), polygon sides sampled every
      1.0 m and the ring closed by its first vertex, 30000 samples at most;
    * v1.0/v1.1 (an earlier converter, judged from the layout of the v1.1 tf.Example
      record): features in map order, every source point as is, polygons by their
      vertices and the first vertex again, 20000 samples at most.

    Samples past the budget are dropped (the last feature may be cut short), then
    grouped by id (stable) as for tf.Example records.
Traffic lights (``AddTrafficLightStateFeatures``)
    Step t: the first 16 lane states of ``dynamic_map_states[t]``, in their order,
    take slots 0..15 (lane id, state, stop point x/y, valid); other slots, and steps
    past the end of ``dynamic_map_states``, are invalid with -1 values.

Error policy (as for tf.Example records: a complete Scene or a
:class:`~rasterkit.errors.RecordError` subclass naming the shard ``source``, the
record ``index`` and the field):

=================================================  ======================================
Problem                                            Outcome
=================================================  ======================================
not a protobuf message, a tf.Example, no Scenario  :class:`NotAScenarioError`
field at all
``scenario_id``, ``tracks``, ``map_features`` or   :class:`MissingFieldError`
``timestamps_seconds`` absent (empty)
``timestamps_seconds`` not 91 values (nor 11, the  :class:`FieldLengthError`
testing split's history), a track whose states
are not one per timestamp
``sdc_track_index`` or a ``tracks_to_predict``     :class:`FieldValueError`
``track_index`` outside the tracks
NaN/inf in x, y, length, width, heading,           :class:`FieldValueError` (names the
velocity_x/y of a valid state of an agent in a     track, step and field)
slot (or in x/y at step 10 of any valid track:
the sort key), in a roadgraph sample's x/y, in a
polygon vertex (v1.2 sampling), in a stop point
of a traffic-light slot; ``scenario_id`` not UTF-8;
the id of a track in a slot that float32 (the
precision of ``state/id``) does not hold exactly
(beyond 2**24, e.g. 2**24 + 1)
``object_type`` outside the enum (e.g. 300)        ignored, as protobuf and Waymo's
                                                   converter read a proto2 closed enum;
                                                   a track with no known type is
                                                   ``TYPE_UNSET``: its states invalid
no tracks to predict, fewer than 128 tracks        a normal Scene (Waymo's converter
                                                   makes no example without a modeled
                                                   agent; sample selection decides here)
unknown fields, lidar, camera tokens               ignored
=================================================  ======================================

Values that parse but no real scene has (negative or duplicate ids, a box of 0 m,
coordinates of 1e30, a scenario id with a NUL...) are
:func:`rasterkit.limits.validate_scene`'s to reject; the conversion calls it on
every scene.

A testing-split Scenario (11 steps: history and current only) gives a Scene whose
future is invalid, as the converter pads it. Scenario timestamps are not part of
the scene model (nor are tf.Example timestamps).

Decoding is a compiled walk of the wire format, and the per-scene loops (slot order,
states of the slot tracks, roadgraph sampling and grouping, signal slots) are
compiled too (:mod:`rasterkit.womd._scenario_wire` and
:mod:`rasterkit.womd._scenario_map`, numba, compiled on first use and cached on
disk): protobuf's ``Scenario.FromString`` alone costs about three times the whole
tf.Example path, numpy per field as much again. Records the walker cannot read
(malformed bytes, deprecated groups) go to protobuf, which decides.
"""

from __future__ import annotations

import importlib
import math
import threading
from dataclasses import dataclass
from types import ModuleType

import numpy as np
from google.protobuf.message import DecodeError

from rasterkit.errors import RecordError
from rasterkit.scene import CURRENT, N_STEPS, Agents, Roadgraph, Scene, TrafficLights
from rasterkit.womd.detect import UnknownFormatError, detect_format
from rasterkit.womd.features import normalize_version
from rasterkit.womd.tf_example import (
    FeatureError,
    FeatureLengthError,
    FeatureValueError,
    MissingFeatureError,
)

__all__ = [
    "CONVERSIONS",
    "DEFAULT_VERSION",
    "FieldLengthError",
    "FieldValueError",
    "MissingFieldError",
    "NotAScenarioError",
    "ScenarioConversion",
    "ScenarioFieldError",
    "conversion_for",
    "parse_scenario",
    "warm_up",
]


# --------------------------------------------------------------------------- errors


class NotAScenarioError(RecordError):
    """The record payload is not a WOMD Scenario (not protobuf, or a tf.Example...)."""


class ScenarioFieldError(FeatureError):
    """A problem with one named field of a Scenario record; ``field`` (also
    ``feature``, as for tf.Example errors) holds its path, e.g. ``tracks[3].states``."""

    @property
    def field(self) -> str | None:
        """The path of the bad field in the Scenario message."""
        return self.feature


class MissingFieldError(ScenarioFieldError, MissingFeatureError):
    """A required field is absent (or an empty repeated field)."""


class FieldLengthError(ScenarioFieldError, FeatureLengthError):
    """A repeated field has another number of elements than the scene needs."""


class FieldValueError(ScenarioFieldError, FeatureValueError):
    """A field holds a value the scene cannot use (NaN/inf, an index out of range)."""


# --------------------------------------------------------------------------- config


@dataclass(frozen=True)
class ScenarioConversion:
    """The parameters of the Scenario -> tf.Example conversion.

    The fields of Waymo's ``MotionExampleConversionConfig`` (conversion_config.proto)
    that matter to the scene, with its defaults, plus two that describe the earlier
    converter of WOMD v1.0/v1.1: ``polyline_sample_spacing=None`` copies every source
    point of a polyline instead of re-sampling it, and ``prioritize_types=False``
    keeps map features in map order instead of lanes first. As in the published
    converter, a ``polyline_sample_spacing`` <= 0 means the source spacing, and a
    ``polygon_sample_spacing`` <= 0 samples polygons by their vertices only.
    """

    max_num_agents: int = 128
    max_num_modeled_agents: int = 8
    max_traffic_lights: int = 16
    max_roadgraph_samples: int = 30000
    source_polyline_spacing: float = 0.5
    polyline_sample_spacing: float | None = 1.0
    polygon_sample_spacing: float = 1.0
    prioritize_types: bool = True


_V11 = ScenarioConversion(
    max_roadgraph_samples=20000,
    polyline_sample_spacing=None,
    polygon_sample_spacing=0.0,
    prioritize_types=False,
)
_V12 = ScenarioConversion()

#: The conversion that made each WOMD version's tf.Example records from its Scenarios.
CONVERSIONS: dict[str, ScenarioConversion] = {
    "1.0": _V11,
    "1.1": _V11,
    "1.2": _V12,
    "1.2.1": _V12,
    "1.3": _V12,
}
#: The version :func:`parse_scenario` follows when none is given: a Scenario record
#: does not say which release it belongs to, and v1.2+ is the published converter.
DEFAULT_VERSION = "1.2"


def conversion_for(version: str | None) -> ScenarioConversion:
    """The :class:`ScenarioConversion` of a WOMD version (``None``: :data:`DEFAULT_VERSION`)."""
    return CONVERSIONS[normalize_version(DEFAULT_VERSION if version is None else version)]


# --------------------------------------------------------------------------- decoding

_COMPILED: dict[str, ModuleType] = {}


def _compiled(name: str) -> ModuleType:
    """The compiled module ``rasterkit.womd.<name>``, imported on first use (numba's
    import is slow, and tf.Example conversions never need it). Threads that ask at
    once wait for one import: the import system locks each module while it loads."""
    module = _COMPILED.get(name)
    if module is None:
        module = _COMPILED[name] = importlib.import_module(f"rasterkit.womd.{name}")
    return module


def _wire() -> ModuleType:
    """The wire-format decoder and the agent slot loops."""
    return _compiled("_scenario_wire")


def _map_loops() -> ModuleType:
    """The roadgraph and traffic-light loops."""
    return _compiled("_scenario_map")


def warm_up() -> None:
    """Compile the decoder now (or load it from numba's disk cache), rather than on
    the first record: worker processes forked afterwards inherit it."""
    parse_scenario(_warm_up_record())


class _Scratch(threading.local):
    """Per-thread output arrays of the decoder, reused from record to record."""

    size = -1
    arrays: tuple[np.ndarray, ...] = ()


_SCRATCH = _Scratch()


def _allocate(n: int, guaranteed: bool) -> tuple[np.ndarray, ...]:
    """Decoder arrays for a record of ``n`` bytes: sized from WOMD's layouts (a track
    takes 1 kB or more, a map point 29 bytes...), or to the bound that always holds
    (every item takes two bytes or more)."""
    w = _wire()
    if guaranteed:
        rows = dict.fromkeys(("tracks", "dms", "lanes", "feats", "points", "ttp"), n // 2 + 1)
        rows["ooi"] = n + 1
    else:
        rows = dict(
            tracks=n // 512 + 64,
            dms=n // 64 + 128,
            lanes=n // 16 + 128,
            feats=n // 16 + 128,
            points=n // 16 + 256,
            ttp=n // 64 + 32,
            ooi=n // 16 + 32,
        )
    return (
        np.zeros(w.N_META, np.int64),
        np.empty((rows["tracks"], 7), np.int64),
        np.empty((rows["tracks"], 2), np.uint64),
        np.empty(2, np.uint64),
        np.empty(5, np.uint32),
        np.empty((rows["dms"], 2), np.int64),
        np.empty((rows["lanes"], 2), np.int64),
        np.empty((rows["lanes"], 2), np.uint64),
        np.empty((rows["feats"], 5), np.int64),
        np.empty((rows["points"], 3), np.uint64),
        np.empty((rows["ttp"], 2), np.int64),
        np.empty(rows["ooi"], np.int64),
    )


@dataclass
class _Decoded:
    """The decoder's arrays, trimmed to their counts (views into the scratch arrays:
    valid until the next record of this thread)."""

    raw: bytes
    buf: np.ndarray  # the record as uint8
    meta: np.ndarray
    tracks: np.ndarray  # (T, 7) see _scenario_wire.T_*
    tcur: np.ndarray  # (T, 2) uint64 bits of center_x, center_y at the current step
    b64: np.ndarray  # scratch of fill_slots
    b32: np.ndarray
    dms: np.ndarray  # (D, 2) first lane state, end
    lints: np.ndarray  # (L, 2) lane id, state
    lbits: np.ndarray  # (L, 2) uint64 bits of stop_point x, y
    feats: np.ndarray  # (F, 5) id, kind, subtype (-1 unset), first point, end
    pbits: np.ndarray  # (P, 3) uint64 bits of x, y, z
    ttp: np.ndarray  # (R, 2) track_index, difficulty
    ooi: np.ndarray  # (O,) object ids

    def count(self, key: int) -> int:
        return int(self.meta[key])


def _run_decoder(raw: bytes) -> _Decoded | None:
    """Decode with the compiled walker; None when it cannot read the record."""
    w = _wire()
    n = len(raw)
    buf = np.frombuffer(raw, np.uint8)
    if _SCRATCH.size < n:
        size = max(n, int(_SCRATCH.size * 1.25))
        _SCRATCH.arrays = _allocate(size, guaranteed=False)
        _SCRATCH.size = size
    arrays = _SCRATCH.arrays
    status = w.decode(buf, *arrays)
    if status == w.ERR_CAPACITY:  # denser than any WOMD record: the sure bound, once
        arrays = _allocate(n, guaranteed=True)
        status = w.decode(buf, *arrays)
    if status != 0:
        return None
    meta, tracks, tcur, b64, b32, *rest = arrays
    counts = (w.M_DMS, w.M_LANE_STATES, w.M_LANE_STATES, w.M_FEATURES, w.M_POINTS, w.M_TTP)
    trimmed = [a[: meta[k]] for a, k in zip(rest, (*counts, w.M_OOI))]
    n_tracks = meta[w.M_TRACKS]
    return _Decoded(raw, buf, meta, tracks[:n_tracks], tcur[:n_tracks], b64, b32, *trimmed)


def _decode(raw: bytes, source: str | None, index: int | None) -> _Decoded:
    """The decoded record, or :class:`NotAScenarioError`. Records the compiled walker
    cannot read go to protobuf: an error there means the bytes are no Scenario; a
    message protobuf accepts is re-serialized without unknown fields and decoded."""
    if not isinstance(raw, bytes):
        raw = bytes(raw)
    decoded = _run_decoder(raw)
    if decoded is not None:
        return decoded
    from rasterkit.womd.scenario_pb import Scenario

    try:
        message = Scenario.FromString(raw)
    except (DecodeError, TypeError) as exc:
        raise NotAScenarioError(_not_a_scenario(raw, f"protobuf: {exc}"), source, index) from None
    message.DiscardUnknownFields()
    decoded = _run_decoder(message.SerializeToString())
    if decoded is None:  # cannot happen: protobuf writes what it accepts canonically
        raise NotAScenarioError("record could not be decoded as a Scenario", source, index)
    return decoded


def _not_a_scenario(raw: bytes, detail: str) -> str:
    try:
        kind = detect_format(raw)
    except UnknownFormatError:
        kind = None
    if kind == "tf_example":
        return "record is a tf.Example, not a Scenario (a tf_example shard?)"
    return f"record is not a WOMD Scenario ({detail})"


# --------------------------------------------------------------------------- scene


def _scenario_id(d: _Decoded, source: str | None, index: int | None) -> str:
    w = _wire()
    start, end = d.count(w.M_SID_START), d.count(w.M_SID_END)
    if start < 0:
        raise MissingFieldError("missing field scenario_id", source, index, feature="scenario_id")
    value = d.raw[start:end]
    try:
        return value.decode("utf-8")
    except UnicodeDecodeError:
        raise FieldValueError(
            f"scenario_id {value!r} is not UTF-8", source, index, feature="scenario_id"
        ) from None


def _steps(d: _Decoded, source: str | None, index: int | None) -> int:
    """The number of steps of every track (91, or 11 for the testing split)."""
    w = _wire()
    n = d.count(w.M_TIMESTAMPS)
    field = "timestamps_seconds"
    if n == 0:
        raise MissingFieldError(f"missing field {field}", source, index, feature=field)
    if n not in (N_STEPS, CURRENT + 1):
        raise FieldLengthError(
            f"{field} has {n} values, expected {N_STEPS} (or {CURRENT + 1}, history only)",
            source,
            index,
            feature=field,
        )
    counts = d.tracks[:, w.T_STATES]
    bad = np.flatnonzero(counts != n)
    if bad.size:
        t = int(bad[0])
        raise FieldLengthError(
            f"tracks[{t}].states has {int(counts[t])} states (track id "
            f"{int(d.tracks[t, w.T_ID])}), expected {n}, one per timestamps_seconds; "
            f"{bad.size} such track(s)",
            source,
            index,
            feature=f"tracks[{t}].states",
        )
    return n


def _modeled(
    d: _Decoded,
    cur_valid: np.ndarray,
    conv: ScenarioConversion,
    source: str | None,
    index: int | None,
) -> list[int]:
    """GetModeledAgents: listed tracks valid at the current step, at most 8, by id."""
    n_tracks = d.tracks.shape[0]
    modeled: list[int] = []
    for r, track in enumerate(d.ttp[:, 0].tolist()):
        if not 0 <= track < n_tracks:
            raise FieldValueError(
                f"tracks_to_predict[{r}].track_index is {track}, not one of the {n_tracks} tracks",
                source,
                index,
                feature=f"tracks_to_predict[{r}].track_index",
            )
        if cur_valid[track] and track not in modeled and len(modeled) < conv.max_num_modeled_agents:
            modeled.append(track)
    ids = d.tracks[:, 0]
    return sorted(modeled, key=lambda t: ids[t])


def _agents(d: _Decoded, conv: ScenarioConversion, source: str | None, index: int | None) -> Agents:
    """AddSdcAndAgentsStateFeatures: the agent slots and their states."""
    w = _wire()
    n_tracks = d.tracks.shape[0]
    ids = d.tracks[:, w.T_ID]
    types = d.tracks[:, w.T_TYPE]
    sdc = d.count(w.M_SDC)
    if not 0 <= sdc < n_tracks:
        raise FieldValueError(
            f"sdc_track_index is {sdc}, not one of the {n_tracks} tracks",
            source,
            index,
            feature="sdc_track_index",
        )

    # The slots: modeled agents, then context agents by distance to the SDC...
    cur_valid = d.tracks[:, w.T_CURRENT_VALID] > 0
    modeled = _modeled(d, cur_valid, conv, source, index)
    n_slots = conv.max_num_agents
    slots = np.empty(n_slots, np.int64)
    bad = w.choose_slots(d.tracks, d.tcur, np.array(modeled, np.int64), sdc, slots)
    if bad >= 0:
        cur = d.tcur[bad].view(np.float64)
        c = 0 if not np.isfinite(np.float32(cur[0])) else 1
        field = f"tracks[{bad}].states[{CURRENT}].{_STATE_FIELDS[c]}"
        raise FieldValueError(
            f"non-finite value {cur[c]} in {field} (a valid state)", source, index, feature=field
        )

    # ... and their states (padding slots and TYPE_UNSET tracks: all invalid, -1).
    shape = (n_slots, N_STEPS)
    xy, velocity = np.empty((*shape, 2), np.float32), np.empty((*shape, 2), np.float32)
    length, width, heading = (np.empty(shape, np.float32) for _ in range(3))
    valid = np.empty(shape, bool)
    bad_at = w.fill_slots(
        d.buf, d.tracks, slots, xy, valid, length, width, heading, velocity, d.b64, d.b32
    )
    if bad_at >= 0:
        slot, step, c = bad_at // 1000, bad_at % 1000 // 10, bad_at % 10
        field = f"tracks[{int(slots[slot])}].states[{step}].{_STATE_FIELDS[c]}"
        value = (xy[slot, step, c] if c < 2 else velocity[slot, step, c - 5] if c > 4
                 else (length, width, heading)[c - 2][slot, step])  # fmt: skip
        raise FieldValueError(
            f"non-finite value {value} in {field} (a valid state)", source, index, feature=field
        )
    used = slots >= 0
    rows = np.where(used, slots, 0)
    slot_ids = _float32_ids(ids, rows, used, source, index)
    interest = np.zeros(n_tracks, bool)
    for object_id in d.ooi.tolist():
        match = np.flatnonzero(ids == object_id)
        if match.size:
            interest[match[0]] = True
    return Agents(
        xy=xy,
        valid=valid,
        length=length,
        width=width,
        heading=heading,
        velocity=velocity,
        id=np.where(used, slot_ids, np.float32(-1)).astype(np.int64),
        type=np.where(used, types[rows], -1).astype(np.int64),
        tracks_to_predict=used & (np.arange(n_slots) < len(modeled)),
        objects_of_interest=used & interest[rows],
        is_sdc=used & (rows == sdc),
    )


def _float32_ids(
    ids: np.ndarray, rows: np.ndarray, used: np.ndarray, source: str | None, index: int | None
) -> np.ndarray:
    """The track ids of the slots as float32 (the precision of ``state/id``, as in
    Waymo's converter); :class:`FieldValueError` for an id that float32 does not hold
    exactly (some beyond 2**24 in magnitude, e.g. 2**24 + 1), which the cast would change."""
    slot_ids = ids[rows].astype(np.float32)
    changed = used & (slot_ids.astype(np.int64) != ids[rows])
    if changed.any():
        track = int(rows[np.flatnonzero(changed)[0]])
        field = f"tracks[{track}].id"
        raise FieldValueError(
            f"track id {int(ids[track])} in {field} is not exactly a float32 (the precision "
            f"of the scene's state/id): the cast would make it {int(np.float32(ids[track]))}",
            source,
            index,
            feature=field,
        )
    return slot_ids


def _traffic_lights(
    d: _Decoded, conv: ScenarioConversion, source: str | None, index: int | None
) -> TrafficLights:
    """AddTrafficLightStateFeatures: the first lane states of each step."""
    n_slots = conv.max_traffic_lights
    state = np.full((N_STEPS, n_slots), -1, np.int64)
    lane = np.full((N_STEPS, n_slots), -1, np.int64)
    valid = np.zeros((N_STEPS, n_slots), bool)
    xy = np.full((N_STEPS, n_slots, 2), -1.0, np.float32)
    if d.lints.shape[0]:
        stop = d.lbits.view(np.float64)
        bad = _map_loops().fill_traffic_lights(d.dms, d.lints, stop, state, lane, valid, xy)
        if bad >= 0:
            step, slot, c = bad // 1000, bad % 1000 // 10, bad % 10
            field = f"dynamic_map_states[{step}].lane_states[{slot}].stop_point." + "xy"[c]
            raise FieldValueError(
                f"non-finite value {stop[d.dms[step, 0] + slot, c]} in {field}",
                source,
                index,
                feature=field,
            )
    return TrafficLights(state=state, lane_id=lane, valid=valid, xy=xy)


_STATE_FIELDS = ("center_x", "center_y", "length", "width", "heading", "velocity_x", "velocity_y")

_IS_POLYGON = np.isin(np.arange(11), (8, 9, 10))  # crosswalk, speed bump, driveway
# GetFeaturePriorityList: lanes, road lines, stop signs, crosswalks, speed bumps,
# road edges; then every other kind (driveways) in map order; features without
# data last (they give no sample).
_NO_DATA = 7
_PRIORITY_RANK = np.full(11, 6, np.int64)
_PRIORITY_RANK[[3, 4, 7, 8, 9, 5]] = np.arange(6)
_PRIORITY_RANK[0] = _NO_DATA
_KIND_NAMES = {
    3: ("lane", "polyline"),
    4: ("road_line", "polyline"),
    5: ("road_edge", "polyline"),
    7: ("stop_sign", "position"),
    8: ("crosswalk", "polygon"),
    9: ("speed_bump", "polygon"),
    10: ("driveway", "polygon"),
}


def _roadgraph(
    d: _Decoded, conv: ScenarioConversion, source: str | None, index: int | None
) -> Roadgraph:
    """AddRoadGraphSamples: the samples of the map features in conversion order,
    within the budget, grouped by id."""
    feats = d.feats
    if conv.prioritize_types:  # GetFeaturePriorityList, then the rest in map order
        rank = _PRIORITY_RANK[feats[:, 1]]
        order = np.argsort(rank, kind="stable")[: int(np.count_nonzero(rank < _NO_DATA))]
    else:
        order = np.flatnonzero(feats[:, 1])
    if order.size == 0:
        return Roadgraph.empty()
    points = d.pbits.view(np.float64)
    kinds = feats[order, 1]
    first = feats[order, 3]
    polygon = _IS_POLYGON[kinds]
    if conv.polygon_sample_spacing > 0 and not np.isfinite(points).all():
        _check_polygon_vertices(d, order[polygon], source, index)
    if conv.polyline_sample_spacing is None:
        spacing = 0.0  # every source point
    elif conv.polyline_sample_spacing <= 0:
        spacing = conv.source_polyline_spacing
    else:
        spacing = conv.polyline_sample_spacing
    xy, n_samples, bad = _map_loops().sample_roadgraph(
        points, first, feats[order, 4] - first, polygon, conv.source_polyline_spacing,
        spacing, conv.polygon_sample_spacing, conv.max_roadgraph_samples,
    )  # fmt: skip
    if bad >= 0:
        _raise_bad_point(d, int(order[bad]), source, index)
    if xy.shape[0] == 0:
        return Roadgraph.empty()
    xy, offsets, ids, types = _map_loops().group_roadgraph(xy, n_samples, feats, order)
    return Roadgraph(xy=xy, offsets=offsets, ids=ids, types=types)


def _feature_field(d: _Decoded, f: int) -> tuple[str, str]:
    name, points = _KIND_NAMES[int(d.feats[f, 1])]
    return f"map_features[{f}].{name}", points


def _raise_bad_point(d: _Decoded, f: int, source: str | None, index: int | None) -> None:
    """The first non-finite x/y of map feature ``f`` (a sample of it is not finite)."""
    prefix, points = _feature_field(d, f)
    xyz = d.pbits[d.feats[f, 3] : d.feats[f, 4]].view(np.float64)
    bad = np.argwhere(~np.isfinite(xyz[:, :2].astype(np.float32)))
    if bad.size:
        k, c = (int(v) for v in bad[0])
        field = f"{prefix}.{points}" + ("" if points == "position" else f"[{k}]") + "." + "xy"[c]
        value = xyz[k, c]
    else:  # finite points whose interpolation overflows
        field, value = f"{prefix}.{points}", math.inf
    raise FieldValueError(
        f"non-finite value {value} in {field} (feature id {int(d.feats[f, 0])}): a roadgraph "
        "sample of it is not finite",
        source,
        index,
        feature=field,
    )


def _check_polygon_vertices(
    d: _Decoded, polygons: np.ndarray, source: str | None, index: int | None
) -> None:
    """Polygon sides are sampled by their 3D length: every vertex coordinate must be
    finite (the converter's behaviour is undefined otherwise)."""
    for f in polygons.tolist():
        xyz = d.pbits[d.feats[f, 3] : d.feats[f, 4]].view(np.float64)
        if not np.isfinite(xyz).all():
            k, c = (int(v) for v in np.argwhere(~np.isfinite(xyz))[0])
            prefix, points = _feature_field(d, f)
            field = f"{prefix}.{points}[{k}]." + "xyz"[c]
            raise FieldValueError(
                f"non-finite value {xyz[k, c]} in {field} (feature id {int(d.feats[f, 0])})",
                source,
                index,
                feature=field,
            )


def parse_scenario(
    raw: bytes,
    source: str | None = None,
    index: int | None = None,
    *,
    version: str | None = None,
    conversion: ScenarioConversion | None = None,
) -> Scene:
    """Decode one WOMD Scenario record straight into a :class:`Scene`.

    The scene is what :func:`~rasterkit.womd.tf_example.parse_scene` gives for the
    tf.Example Waymo's converter makes of this Scenario (module docstring).
    ``version`` (e.g. ``"1.1"``, ``"1.2"``; default :data:`DEFAULT_VERSION`) picks
    the conversion of that WOMD release (:data:`CONVERSIONS`); ``conversion`` gives
    one explicitly instead. ``source``/``index`` (shard and record position) are
    carried into every error. Raises the errors of the module table.
    """
    conv = conversion if conversion is not None else conversion_for(version)
    d = _decode(raw, source, index)
    w = _wire()
    n_tracks, n_features = d.count(w.M_TRACKS), d.count(w.M_FEATURES)
    if (
        n_tracks == 0
        and n_features == 0
        and d.count(w.M_SID_START) < 0
        and d.count(w.M_DMS) == 0
        and d.count(w.M_TTP) == 0
    ):
        raise NotAScenarioError(_not_a_scenario(d.raw, "no Scenario field"), source, index)
    scenario_id = _scenario_id(d, source, index)
    for count, field in ((n_tracks, "tracks"), (n_features, "map_features")):
        if count == 0:
            raise MissingFieldError(f"missing field {field}", source, index, feature=field)
    _steps(d, source, index)
    return Scene(
        scenario_id=scenario_id,
        agents=_agents(d, conv, source, index),
        roadgraph=_roadgraph(d, conv, source, index),
        traffic_lights=_traffic_lights(d, conv, source, index),
    )


def _warm_up_record() -> bytes:
    """A tiny valid Scenario (one track, one lane), for :func:`warm_up`."""
    from rasterkit.womd.scenario_pb import Scenario

    message = Scenario(scenario_id="warm-up", sdc_track_index=0)
    message.timestamps_seconds.extend([0.1 * t for t in range(N_STEPS)])
    track = message.tracks.add(id=1, object_type=1)
    for t in range(N_STEPS):
        track.states.add(center_x=t, center_y=0.0, length=4, width=2, valid=True)
    lane = message.map_features.add(id=1).lane
    for x in range(4):
        lane.polyline.add(x=float(x), y=0.0, z=0.0)
    message.dynamic_map_states.add().lane_states.add(lane=1, state=6)
    return message.SerializeToString()
