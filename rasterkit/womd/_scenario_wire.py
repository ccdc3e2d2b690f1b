"""The compiled wire-format decoder of Scenario records: :func:`decode` walks a
serialized Scenario once and fills flat arrays (a summary row per track, rows of
dynamic map states, lane states, map features, map points, required predictions,
objects of interest; counts and scalar fields in ``meta``).

Private to the Scenario reader, which imports it on first use
(:mod:`rasterkit.womd.scenario_decode`); beside it :mod:`rasterkit.womd._scenario_tracks`
(the Track summary and agent slots), :mod:`rasterkit.womd._scenario_map` (the map
loops) and :mod:`rasterkit.womd._wire_kernels` (the wire primitives). Nothing here
raises: malformed input sets ``meta[M_ERROR]``. Specification: docs/womd-input.md,
"The compiled Scenario decoder".
"""

from __future__ import annotations

from rasterkit.jit import jit, leaf
from rasterkit.womd._scenario_tracks import track
from rasterkit.womd._wire_kernels import (
    BAD,
    FULL,
    as_int32,
    as_int64,
    delimited,
    fixed,
    skip,
    tag,
    varint,
)

# Indices into the ``meta`` array the decoder fills: counts, then scalar fields.
M_TRACKS, M_DMS, M_LANE_STATES, M_FEATURES, M_POINTS, M_TTP, M_OOI = 0, 1, 2, 3, 4, 5, 6
M_TIMESTAMPS, M_SDC, M_HAS_SDC, M_SID_START, M_SID_END, M_CURRENT, M_HAS_CURRENT = range(7, 14)
M_ERROR = 14
N_META = 15

#: ``meta[M_ERROR]``: 0 when the record decoded, else why it stopped.
ERR_MALFORMED, ERR_CAPACITY = 1, 2

# Map feature kinds: the MapFeature oneof field numbers (map.proto).
LANE, ROAD_LINE, ROAD_EDGE, STOP_SIGN, CROSSWALK, SPEED_BUMP, DRIVEWAY = 3, 4, 5, 7, 8, 9, 10


@leaf
def _point(buf, pos, end, out, row, ncols):  # type: ignore[no-untyped-def]
    """MapPoint: x, y (and z when ``ncols`` is 3) bits into ``out[row]``; fields not
    present are left as they are (a repeated singular message merges)."""
    while pos < end:
        field, wire, pos = tag(buf, pos, end)
        if pos < 0:
            return BAD
        if 1 <= field <= ncols and wire == 1:
            bits, pos = fixed(buf, pos, end, 8)
            out[row, field - 1] = bits
        else:
            pos = skip(buf, pos, end, wire)
        if pos < 0:
            return BAD
    return pos


@leaf
def _lane_state(buf, pos, end, row, lints, lbits):  # type: ignore[no-untyped-def]
    """TrafficSignalLaneState: lane and state into ``lints[row]``, stop point x/y bits."""
    while pos < end:
        field, wire, pos = tag(buf, pos, end)
        if pos < 0:
            return BAD
        if field == 1 and wire == 0:  # lane (int64)
            value, pos = varint(buf, pos, end)
            lints[row, 0] = as_int64(value)
        elif field == 2 and wire == 0:  # state (closed enum 0..8)
            value, pos = varint(buf, pos, end)
            code = as_int32(value)
            if 0 <= code <= 8:
                lints[row, 1] = code
        elif field == 3 and wire == 2:  # stop_point
            sub_end, pos = delimited(buf, pos, end)
            if pos < 0 or _point(buf, pos, sub_end, lbits, row, 2) < 0:
                return BAD
            pos = sub_end
        else:
            pos = skip(buf, pos, end, wire)
        if pos < 0:
            return BAD
    return pos


@leaf
def _dynamic_state(buf, pos, end, row, dms, lints, lbits, meta):  # type: ignore[no-untyped-def]
    """DynamicMapState: the range of its lane states."""
    dms[row, 0] = meta[M_LANE_STATES]
    while pos < end:
        field, wire, pos = tag(buf, pos, end)
        if pos < 0:
            return BAD
        if field == 1 and wire == 2:  # lane_states
            sub_end, pos = delimited(buf, pos, end)
            if pos < 0:
                return BAD
            k = meta[M_LANE_STATES]
            if k >= lints.shape[0]:
                return FULL
            lints[k, 0] = 0
            lints[k, 1] = 0
            lbits[k, 0] = 0
            lbits[k, 1] = 0
            if _lane_state(buf, pos, sub_end, k, lints, lbits) < 0:
                return BAD
            meta[M_LANE_STATES] = k + 1
            pos = sub_end
        else:
            pos = skip(buf, pos, end, wire)
        if pos < 0:
            return BAD
    dms[row, 1] = meta[M_LANE_STATES]
    return pos


@leaf
def _new_point(pbits, meta):  # type: ignore[no-untyped-def]
    """Append a zeroed point; its row, or -2 when full."""
    p = meta[M_POINTS]
    if p >= pbits.shape[0]:
        return FULL
    pbits[p, 0] = 0
    pbits[p, 1] = 0
    pbits[p, 2] = 0
    meta[M_POINTS] = p + 1
    return p


@leaf
def _feature_data(buf, pos, end, row, kind, feats, pbits, meta):  # type: ignore[no-untyped-def]
    """One member of MapFeature's oneof (a LaneCenter, RoadLine... message)."""
    if kind == LANE:
        type_field, type_max, points_field = 2, 3, 8
    elif kind == ROAD_LINE:
        type_field, type_max, points_field = 1, 8, 2
    elif kind == ROAD_EDGE:
        type_field, type_max, points_field = 1, 2, 2
    elif kind == STOP_SIGN:
        type_field, type_max, points_field = 0, 0, 0
    else:  # Crosswalk, SpeedBump, Driveway: polygon = 1
        type_field, type_max, points_field = 0, 0, 1
    while pos < end:
        field, wire, pos = tag(buf, pos, end)
        if pos < 0:
            return BAD
        if type_field != 0 and field == type_field and wire == 0:
            value, pos = varint(buf, pos, end)
            code = as_int32(value)
            if 0 <= code <= type_max:
                feats[row, 2] = code
        elif points_field != 0 and field == points_field and wire == 2:
            sub_end, pos = delimited(buf, pos, end)
            if pos < 0:
                return BAD
            p = meta[M_POINTS]
            if p >= pbits.shape[0]:
                return FULL
            meta[M_POINTS] = p + 1
            if _full_point(buf, pos, sub_end):
                # The layout protobuf writes for x, y, z all set: read it straight.
                pbits[p, 0], _ = fixed(buf, pos + 1, sub_end, 8)
                pbits[p, 1], _ = fixed(buf, pos + 10, sub_end, 8)
                pbits[p, 2], _ = fixed(buf, pos + 19, sub_end, 8)
            else:
                pbits[p, 0] = 0
                pbits[p, 1] = 0
                pbits[p, 2] = 0
                if _point(buf, pos, sub_end, pbits, p, 3) < 0:
                    return BAD
            pos = sub_end
        elif kind == STOP_SIGN and field == 2 and wire == 2:  # position: the one point
            sub_end, pos = delimited(buf, pos, end)
            if pos < 0 or _point(buf, pos, sub_end, pbits, feats[row, 3], 3) < 0:
                return BAD
            pos = sub_end
        else:  # speed_limit_mph, entry/exit lanes, neighbours, boundaries, stop lanes...
            pos = skip(buf, pos, end, wire)
        if pos < 0:
            return BAD
    return pos


@leaf
def _full_point(buf, pos, end):  # type: ignore[no-untyped-def]
    """Whether the MapPoint at ``pos:end`` is x, y, z in field order (27 bytes)."""
    return end - pos == 27 and buf[pos] == 0x09 and buf[pos + 9] == 0x11 and buf[pos + 18] == 0x19


@leaf
def _feature(buf, pos, end, row, feats, pbits, meta):  # type: ignore[no-untyped-def]
    """MapFeature: id, kind (0: no feature data), subtype (-1: unset), point range."""
    feats[row, 0] = 0
    feats[row, 1] = 0
    feats[row, 2] = -1
    feats[row, 3] = meta[M_POINTS]
    feats[row, 4] = meta[M_POINTS]
    while pos < end:
        field, wire, pos = tag(buf, pos, end)
        if pos < 0:
            return BAD
        if field == 1 and wire == 0:  # id (int64)
            value, pos = varint(buf, pos, end)
            feats[row, 0] = as_int64(value)
        elif wire == 2 and (3 <= field <= 5 or 7 <= field <= 10):
            sub_end, pos = delimited(buf, pos, end)
            if pos < 0:
                return BAD
            if field != feats[row, 1]:  # another oneof member: it replaces the previous
                feats[row, 1] = field
                feats[row, 2] = -1
                meta[M_POINTS] = feats[row, 3]
                if field == STOP_SIGN and _new_point(pbits, meta) < 0:  # its one position
                    return FULL
            status = _feature_data(buf, pos, sub_end, row, field, feats, pbits, meta)
            if status < 0:
                return status
            pos = sub_end
        else:
            pos = skip(buf, pos, end, wire)
        if pos < 0:
            return BAD
    feats[row, 4] = meta[M_POINTS]
    return pos


@leaf
def _required(buf, pos, end, row, ttp):  # type: ignore[no-untyped-def]
    """RequiredPrediction: track_index and difficulty into ``ttp[row]``."""
    ttp[row, 0] = 0
    ttp[row, 1] = 0
    while pos < end:
        field, wire, pos = tag(buf, pos, end)
        if pos < 0:
            return BAD
        if field == 1 and wire == 0:  # track_index (int32)
            value, pos = varint(buf, pos, end)
            ttp[row, 0] = as_int32(value)
        elif field == 2 and wire == 0:  # difficulty (closed enum 0..2)
            value, pos = varint(buf, pos, end)
            code = as_int32(value)
            if 0 <= code <= 2:
                ttp[row, 1] = code
        else:
            pos = skip(buf, pos, end, wire)
        if pos < 0:
            return BAD
    return pos


@jit
def decode(buf, meta, tracks, tcur, b64, b32, dms, lints, lbits, feats, pbits, ttp, ooi):  # type: ignore[no-untyped-def]
    """Decode a serialized Scenario (a uint8 array) into the given arrays (see the
    module): the counts go to ``meta`` (zeroed here), the rows to the others, each
    sized by the caller; ``b64``/``b32`` are scratch. Sets ``meta[M_ERROR]`` (and
    returns it): 0, or ERR_MALFORMED, or ERR_CAPACITY when an array is too small
    (call again with larger ones: ``len(buf) // 2 + 1`` rows, ``len(buf) + 1`` for
    ``ooi``, always suffice)."""
    meta[:] = 0
    meta[M_SID_START] = -1
    meta[M_SID_END] = -1
    status = _scenario(buf, meta, tracks, tcur, b64, b32, dms, lints, lbits, feats, pbits, ttp, ooi)
    if status == FULL:
        meta[M_ERROR] = ERR_CAPACITY
    elif status < 0:
        meta[M_ERROR] = ERR_MALFORMED
    return meta[M_ERROR]


@leaf
def _scenario(buf, meta, tracks, tcur, b64, b32, dms, lints, lbits, feats, pbits, ttp, ooi):  # type: ignore[no-untyped-def]
    """The top-level Scenario fields; the position where it stopped (negative: error)."""
    n = buf.shape[0]
    pos = 0
    while pos < n:
        field, wire, pos = tag(buf, pos, n)
        if pos < 0:
            return BAD
        if field == 1 and wire == 1:  # timestamps_seconds, unpacked
            pos += 8
            if pos > n:
                return BAD
            meta[M_TIMESTAMPS] += 1
        elif field == 1 and wire == 2:  # timestamps_seconds, packed
            sub_end, pos = delimited(buf, pos, n)
            if pos < 0 or (sub_end - pos) % 8:
                return BAD
            meta[M_TIMESTAMPS] += (sub_end - pos) // 8
            pos = sub_end
        elif wire == 2 and (field == 2 or field == 7 or field == 8 or field == 11):
            sub_end, pos = delimited(buf, pos, n)
            if pos < 0:
                return BAD
            if field == 2:  # tracks
                row = meta[M_TRACKS]
                if row >= tracks.shape[0]:
                    return FULL
                status = track(buf, pos, sub_end, row, tracks, tcur, b64, b32)
                meta[M_TRACKS] = row + 1
            elif field == 7:  # dynamic_map_states
                row = meta[M_DMS]
                if row >= dms.shape[0]:
                    return FULL
                status = _dynamic_state(buf, pos, sub_end, row, dms, lints, lbits, meta)
                meta[M_DMS] = row + 1
            elif field == 8:  # map_features
                row = meta[M_FEATURES]
                if row >= feats.shape[0]:
                    return FULL
                status = _feature(buf, pos, sub_end, row, feats, pbits, meta)
                meta[M_FEATURES] = row + 1
            else:  # tracks_to_predict
                row = meta[M_TTP]
                if row >= ttp.shape[0]:
                    return FULL
                status = _required(buf, pos, sub_end, row, ttp)
                meta[M_TTP] = row + 1
            if status < 0:
                return status
            pos = sub_end
        elif field == 4 and (wire == 0 or wire == 2):  # objects_of_interest
            sub_end = pos  # unpacked: one value, read below
            if wire == 2:  # packed: values up to the end of the field
                sub_end, pos = delimited(buf, pos, n)
                if pos < 0:
                    return BAD
            while wire == 0 or pos < sub_end:
                value, pos = varint(buf, pos, n if wire == 0 else sub_end)
                if pos < 0:
                    return BAD
                k = meta[M_OOI]
                if k >= ooi.shape[0]:
                    return FULL
                ooi[k] = as_int32(value)
                meta[M_OOI] = k + 1
                if wire == 0:
                    break
        elif field == 5 and wire == 2:  # scenario_id
            sub_end, pos = delimited(buf, pos, n)
            if pos < 0:
                return BAD
            meta[M_SID_START] = pos
            meta[M_SID_END] = sub_end
            pos = sub_end
        elif (field == 6 or field == 10) and wire == 0:  # sdc_track_index, current_time_index
            value, pos = varint(buf, pos, n)
            if field == 6:
                meta[M_SDC] = as_int32(value)
                meta[M_HAS_SDC] = 1
            else:
                meta[M_CURRENT] = as_int32(value)
                meta[M_HAS_CURRENT] = 1
        else:  # lidar, camera tokens, unknown fields
            pos = skip(buf, pos, n, wire)
        if pos < 0:
            return BAD
    return pos
