"""The compiled parts of the Scenario reader: the wire-format decoder and the agent
slots (the map loops are in :mod:`rasterkit.womd._scenario_map`).

Private to :mod:`rasterkit.womd.scenario`, which imports it on first use (numba's
import is slow). The functions are compiled on first use and cached on disk (once
per machine: about 25 s of CPU; loading the cache takes about a second a process).
As numpy operations the per-scene work costs several times the tf.Example path.

:func:`decode` walks a serialized ``waymo.open_dataset.Scenario`` once, with the
protobuf wire rules (any field order, repeated fields merged, unknown fields
skipped, packed or unpacked repeated scalars, the last value of a scalar winning,
oneof: the last member set wins, proto2 closed enums: a value outside the enum is
ignored), and fills flat arrays: a summary row per track (id, type, its byte range,
state counts, validity and centre at the current step: what the slot choice
needs), one row per dynamic map state, traffic signal lane state, map feature, map
point, required prediction, object of interest. Then :func:`choose_slots` orders
the tracks into agent slots and :func:`fill_slots` reads the states of the tracks
that got one straight into the scene's arrays. Doubles travel as
their IEEE bits (uint64), which numpy views as float64 without copying; fixed-size
fields are read with one unaligned little-endian load (byte by byte on a big-endian
host).

Malformed input (truncated varint or field, a length past the end of its message,
wire types 6/7, a field number 0) sets ``meta[M_ERROR]`` and stops, and so does a
group (wire types 3/4, deprecated, never in WOMD records): the caller then asks
protobuf, the authority on what is a valid message (and, for a valid one, decodes
its re-serialization without unknown fields).
Nothing here raises: a ``raise`` in these loops makes numba's code many times slower,
so every helper returns a negative position instead and its caller passes it on.

The caller owns the output arrays (and reuses them from record to record: fresh
memory for every record costs more page faults than the decoding itself). Every
append checks its array's capacity; every counted item takes at least two bytes of
the record (one for an object of interest), so ``len(record) // 2 + 1`` rows always
suffice. Object states are only skimmed by :func:`decode` (a track's states are
read in full only if it gets a slot).
"""

from __future__ import annotations

import sys

import numpy as np
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic

from rasterkit.jit import jit, leaf

# Indices into the ``meta`` array the decoder fills: counts, then scalar fields.
M_TRACKS, M_DMS, M_LANE_STATES, M_FEATURES, M_POINTS, M_TTP, M_OOI = 0, 1, 2, 3, 4, 5, 6
M_TIMESTAMPS, M_SDC, M_HAS_SDC, M_SID_START, M_SID_END, M_CURRENT, M_HAS_CURRENT = range(7, 14)
M_ERROR = 14
N_META = 15

#: ``meta[M_ERROR]``: 0 when the record decoded, else why it stopped.
ERR_MALFORMED, ERR_CAPACITY = 1, 2

# Map feature kinds: the MapFeature oneof field numbers (map.proto).
LANE, ROAD_LINE, ROAD_EDGE, STOP_SIGN, CROSSWALK, SPEED_BUMP, DRIVEWAY = 3, 4, 5, 7, 8, 9, 10

_BAD = -1  # malformed input
_FULL = -2  # capacity exceeded (cannot happen, see the module docstring)


@intrinsic
def _as_float64(typingctx, bits):  # type: ignore[no-untyped-def]
    """The double whose IEEE bits are the uint64 ``bits``."""

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        return builder.bitcast(args[0], ir.DoubleType())

    return types.float64(types.uint64), codegen


@intrinsic
def _as_float32(typingctx, bits):  # type: ignore[no-untyped-def]
    """The float whose IEEE bits are the uint32 ``bits``."""

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.uint32), codegen


@leaf
def _varint(buf, pos, end):  # type: ignore[no-untyped-def]
    """(value, position after it); position -1 when truncated or longer than 10 bytes."""
    result = np.uint64(0)
    shift = 0
    while pos < end and shift < 70:
        byte = buf[pos]
        pos += 1
        if shift < 64:
            result |= np.uint64(byte & 0x7F) << np.uint64(shift)
        if byte < 0x80:
            return result, pos
        shift += 7
    return result, _BAD


@leaf
def _tag(buf, pos, end):  # type: ignore[no-untyped-def]
    """(field number, wire type, position after the tag); position -1 when malformed."""
    tag, pos = _varint(buf, pos, end)
    field = np.int64(tag >> np.uint64(3))
    wire = np.int64(tag & np.uint64(7))
    if pos < 0 or tag > np.uint64(0xFFFFFFFF) or field == 0:
        return 0, 0, _BAD
    return field, wire, pos


@leaf
def _length(buf, pos, end):  # type: ignore[no-untyped-def]
    """(end of a length-delimited value, its start); both -1 when it overruns ``end``."""
    n, pos = _varint(buf, pos, end)
    if pos < 0 or n > np.uint64(end - pos):
        return _BAD, _BAD
    return pos + np.int64(n), pos


@leaf
def _int32(value):  # type: ignore[no-untyped-def]
    low = np.int64(value & np.uint64(0xFFFFFFFF))
    return low - 4294967296 if low >= 2147483648 else low


@leaf
def _int64(value):  # type: ignore[no-untyped-def]
    if value >= np.uint64(9223372036854775808):
        return -np.int64(~value) - 1
    return np.int64(value)


def _unaligned_load(bits: int):  # type: ignore[no-untyped-def]
    """An intrinsic reading ``bits`` little-endian bits at byte ``pos`` of a uint8
    array in one (unaligned) load: protobuf's fixed32/fixed64 layout on a
    little-endian host."""
    int_type = ir.IntType(bits)
    result_type = types.uint64 if bits == 64 else types.uint32

    @intrinsic
    def load(typingctx, array, pos):  # type: ignore[no-untyped-def]
        def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
            data = context.make_array(signature.args[0])(context, builder, args[0]).data
            pointer = builder.bitcast(builder.gep(data, [args[1]]), int_type.as_pointer())
            return builder.load(pointer, align=1)

        return result_type(array, pos), codegen

    return load


if sys.byteorder == "little":
    _load64 = _unaligned_load(64)
    _load32 = _unaligned_load(32)

    @leaf
    def _fixed(buf, pos, end, size):  # type: ignore[no-untyped-def]
        """(little-endian bits of a fixed32/fixed64 value, position after it)."""
        if pos + size > end:
            return np.uint64(0), _BAD
        if size == 8:
            return _load64(buf, pos), pos + 8
        return np.uint64(_load32(buf, pos)), pos + 4

else:  # assemble the bytes

    @leaf
    def _fixed(buf, pos, end, size):  # type: ignore[no-untyped-def]
        """(little-endian bits of a fixed32/fixed64 value, position after it)."""
        if pos + size > end:
            return np.uint64(0), _BAD
        bits = np.uint64(0)
        for k in range(size):
            bits |= np.uint64(buf[pos + k]) << np.uint64(8 * k)
        return bits, pos + size


@leaf
def _skip(buf, pos, end, wire):  # type: ignore[no-untyped-def]
    """Position after the value of a field of wire type ``wire``; -1 for groups
    (wire types 3/4: the caller hands such records to protobuf) and invalid types."""
    if wire == 0:
        _, pos = _varint(buf, pos, end)
    elif wire == 1:
        pos += 8
    elif wire == 2:
        pos, _ = _length(buf, pos, end)
    elif wire == 5:
        pos += 4
    else:
        return _BAD
    if pos > end:
        return _BAD
    return pos


@leaf
def _point(buf, pos, end, out, row, ncols):  # type: ignore[no-untyped-def]
    """MapPoint: x, y (and z when ``ncols`` is 3) bits into ``out[row]``; fields not
    present are left as they are (a repeated singular message merges)."""
    while pos < end:
        field, wire, pos = _tag(buf, pos, end)
        if pos < 0:
            return _BAD
        if 1 <= field <= ncols and wire == 1:
            bits, pos = _fixed(buf, pos, end, 8)
            out[row, field - 1] = bits
        else:
            pos = _skip(buf, pos, end, wire)
        if pos < 0:
            return _BAD
    return pos


@leaf
def _read_state(buf, pos, end, b64, b32):  # type: ignore[no-untyped-def]
    """One ObjectState of any layout, field by field: center_x/y bits into
    ``b64[0:2]``, length, width, heading, velocity_x/y bits into ``b32[0:5]`` (absent
    fields: 0); returns ``valid`` (0/1), or -1 when malformed. The hot loops read
    WOMD's two layouts (:func:`_full_state`, :func:`_invalid_state`) themselves: a
    call that writes arrays costs more than the read."""
    b64[0] = 0
    b64[1] = 0
    for c in range(5):
        b32[c] = 0
    return _read_state_fields(buf, pos, end, b64, b32)


@leaf
def _read_state_fields(buf, pos, end, b64, b32):  # type: ignore[no-untyped-def]
    """:func:`_read_state` for any layout, field by field (``b64``/``b32`` zeroed)."""
    valid = 0
    while pos < end:
        field, wire, pos = _tag(buf, pos, end)
        if pos < 0:
            return _BAD
        if (field == 2 or field == 3) and wire == 1:  # center_x, center_y
            bits, pos = _fixed(buf, pos, end, 8)
            b64[field - 2] = bits
        elif (field == 5 or field == 6) and wire == 5:  # length, width
            bits, pos = _fixed(buf, pos, end, 4)
            b32[field - 5] = np.uint32(bits)
        elif 8 <= field <= 10 and wire == 5:  # heading, velocity_x, velocity_y
            bits, pos = _fixed(buf, pos, end, 4)
            b32[field - 6] = np.uint32(bits)
        elif field == 11 and wire == 0:  # valid
            value, pos = _varint(buf, pos, end)
            valid = 1 if value != np.uint64(0) else 0
        else:  # center_z, height, unknown fields
            pos = _skip(buf, pos, end, wire)
        if pos < 0:
            return _BAD
    return valid


# WOMD's object states come in two layouts: a valid state with every field set (59
# bytes) and an invalid one with center_z and ``valid: false`` only (11 bytes), each
# with its fields in protobuf's C++ order (by field number) or in the reverse order
# (as some writers do). Their values sit at fixed offsets: the hot loops check the
# tag bytes and read them straight; any other layout is read field by field.
#: Offsets of the 10 tags of a full state, and the tags there, per field order.
_FULL_TAG_AT = np.array(
    [[0, 9, 18, 27, 32, 37, 42, 47, 52, 57], [50, 41, 32, 27, 22, 17, 12, 7, 2, 0]], np.int64
)
_FULL_TAGS = np.array([0x11, 0x19, 0x21, 0x2D, 0x35, 0x3D, 0x45, 0x4D, 0x55, 0x58], np.uint8)
#: Offsets of center_x, center_y (doubles); length, width, heading, velocity_x,
#: velocity_y (floats); valid (one byte), per field order.
_FULL_VALUE_AT = np.array(
    [[1, 10, 28, 33, 43, 48, 53, 58], [51, 42, 28, 23, 13, 8, 3, 1]], np.int64
)


@leaf
def _full_state(buf, pos, end):  # type: ignore[no-untyped-def]
    """The field order (0: C++ order, 1: reverse) of the full state at ``pos:end``,
    or -1 when it is not one."""
    if end - pos != 59:
        return -1
    for order in range(2):
        ok = buf[pos + _FULL_VALUE_AT[order, 7]] < 0x80
        for k in range(10):
            if buf[pos + _FULL_TAG_AT[order, k]] != _FULL_TAGS[k]:
                ok = False
                break
        if ok:
            return order
    return -1


@leaf
def _invalid_state(buf, pos, end):  # type: ignore[no-untyped-def]
    """Whether the state at ``pos:end`` is WOMD's invalid one (center_z, valid false)."""
    if end - pos != 11:
        return False
    forward = buf[pos] == 0x21 and buf[pos + 9] == 0x58 and buf[pos + 10] == 0
    return forward or (buf[pos] == 0x58 and buf[pos + 1] == 0 and buf[pos + 2] == 0x21)


#: Columns of the ``tracks`` array: id, object_type, the Track message's byte range,
#: number of states, number of valid states, valid at the current step (10).
T_ID, T_TYPE, T_START, T_END, T_STATES, T_VALID, T_CURRENT_VALID = 0, 1, 2, 3, 4, 5, 6
CURRENT_STEP = 10


@leaf
def _track(buf, pos, end, row, tracks, tcur, b64, b32):  # type: ignore[no-untyped-def]
    """A Track's summary (the ``tracks`` columns, and in ``tcur[row]`` the bits of
    center_x/y at the current step): all the slot choice needs. The states of the
    tracks that get a slot are read afterwards (:func:`fill_slots`)."""
    tracks[row, T_ID] = 0
    tracks[row, T_TYPE] = 0
    tracks[row, T_START] = pos
    tracks[row, T_END] = end
    tcur[row, 0] = 0
    tcur[row, 1] = 0
    n_states = 0
    n_valid = 0
    current = 0
    while pos < end:
        field, wire, pos = _tag(buf, pos, end)
        if pos < 0:
            return _BAD
        if field == 1 and wire == 0:  # id (int32)
            value, pos = _varint(buf, pos, end)
            tracks[row, T_ID] = _int32(value)
        elif field == 2 and wire == 0:  # object_type (closed enum 0..4)
            value, pos = _varint(buf, pos, end)
            code = _int32(value)
            if 0 <= code <= 4:
                tracks[row, T_TYPE] = code
        elif field == 3 and wire == 2:  # states
            sub_end, pos = _length(buf, pos, end)
            if pos < 0:
                return _BAD
            order = _full_state(buf, pos, sub_end)
            if order >= 0:
                valid = 1 if buf[pos + _FULL_VALUE_AT[order, 7]] != 0 else 0
                if n_states == CURRENT_STEP:
                    tcur[row, 0], _ = _fixed(buf, pos + _FULL_VALUE_AT[order, 0], sub_end, 8)
                    tcur[row, 1], _ = _fixed(buf, pos + _FULL_VALUE_AT[order, 1], sub_end, 8)
            elif _invalid_state(buf, pos, sub_end):
                valid = 0
                if n_states == CURRENT_STEP:
                    tcur[row, 0] = 0
                    tcur[row, 1] = 0
            else:
                valid = _read_state(buf, pos, sub_end, b64, b32)
                if valid < 0:
                    return _BAD
                if n_states == CURRENT_STEP:
                    tcur[row, 0] = b64[0]
                    tcur[row, 1] = b64[1]
            if n_states == CURRENT_STEP:
                current = valid
            n_valid += valid
            n_states += 1
            pos = sub_end
        else:
            pos = _skip(buf, pos, end, wire)
        if pos < 0:
            return _BAD
    tracks[row, T_STATES] = n_states
    tracks[row, T_VALID] = n_valid
    tracks[row, T_CURRENT_VALID] = current
    return pos


@jit
def choose_slots(tracks, tcur, modeled, sdc, slots):  # type: ignore[no-untyped-def]
    """Fill ``slots`` (-1: padding) as AddSdcAndAgentsStateFeatures orders tracks: the
    ``modeled`` ones (already sorted by id), then the others valid at the current
    step by distance to the SDC there (``hypot`` of the double centres, ``tcur``),
    then the rest by number of valid states, most first; ties keep track order (a
    stable sort: ``std::sort`` leaves them unspecified). Returns the first track
    valid at the current step whose centre is not finite (as float32), or -1."""
    n_tracks = tracks.shape[0]
    is_modeled = np.zeros(n_tracks, np.bool_)
    for m in modeled:
        is_modeled[m] = True
    sx = _as_float64(tcur[sdc, 0])
    sy = _as_float64(tcur[sdc, 1])
    near = np.empty(n_tracks, np.int64)
    distance = np.empty(n_tracks, np.float64)
    rest = np.empty(n_tracks, np.int64)
    fewer = np.empty(n_tracks, np.int64)
    n_near = 0
    n_rest = 0
    for t in range(n_tracks):
        valid_now = tracks[t, T_CURRENT_VALID] != 0
        x = y = 0.0
        if valid_now:
            x = _as_float64(tcur[t, 0])
            y = _as_float64(tcur[t, 1])
            if not (np.isfinite(np.float32(x)) and np.isfinite(np.float32(y))):
                return t
        if is_modeled[t]:
            continue
        if valid_now:
            near[n_near] = t
            distance[n_near] = np.hypot(x - sx, y - sy)
            n_near += 1
        else:
            rest[n_rest] = t
            fewer[n_rest] = -tracks[t, T_VALID]
            n_rest += 1
    slots[:] = -1
    k = 0
    for m in modeled:
        if k < slots.shape[0]:
            slots[k] = m
            k += 1
    for i in np.argsort(distance[:n_near], kind="mergesort"):
        if k < slots.shape[0]:
            slots[k] = near[i]
            k += 1
    for i in np.argsort(fewer[:n_rest], kind="mergesort"):
        if k < slots.shape[0]:
            slots[k] = rest[i]
            k += 1
    return -1


@jit
def fill_slots(buf, tracks, slots, xy, valid, length, width, heading, velocity, b64, b32):  # type: ignore[no-untyped-def]
    """Read the states of the track in each agent slot (``slots[a]``, -1: padding)
    into the scene's arrays: ``xy``/``velocity`` (A, steps, 2) and ``length``,
    ``width``, ``heading`` (A, steps) get the float32 values of valid states, -1
    elsewhere; ``valid`` (A, steps) their validity. Tracks of TYPE_UNSET stay
    invalid. ``b64``/``b32`` are scratch arrays. Returns ``slot * 1000 + step * 10 +
    field`` (fields: x, y, length, width, heading, velocity_x, velocity_y) of the
    first non-finite value of a valid state, or -1."""
    n_slots, n_steps = valid.shape
    for a in range(n_slots):
        for k in range(n_steps):
            valid[a, k] = False
            xy[a, k, 0] = -1.0
            xy[a, k, 1] = -1.0
            length[a, k] = -1.0
            width[a, k] = -1.0
            heading[a, k] = -1.0
            velocity[a, k, 0] = -1.0
            velocity[a, k, 1] = -1.0
    values = np.empty(7, np.float32)
    first_bad = -1
    for a in range(n_slots):
        t = slots[a]
        if t < 0 or tracks[t, T_TYPE] == 0:
            continue
        pos = tracks[t, T_START]
        end = tracks[t, T_END]
        k = 0
        while pos < end and k < n_steps:
            field, wire, pos = _tag(buf, pos, end)
            if field != 3 or wire != 2:  # read once already: sound
                pos = _skip(buf, pos, end, wire)
                continue
            sub_end, pos = _length(buf, pos, end)
            ok = False
            order = _full_state(buf, pos, sub_end)
            if order >= 0:
                if buf[pos + _FULL_VALUE_AT[order, 7]] != 0:
                    ok = True
                    for c in range(2):
                        bits, _ = _fixed(buf, pos + _FULL_VALUE_AT[order, c], sub_end, 8)
                        values[c] = np.float32(_as_float64(bits))
                    for c in range(2, 7):
                        bits, _ = _fixed(buf, pos + _FULL_VALUE_AT[order, c], sub_end, 4)
                        values[c] = _as_float32(np.uint32(bits))
            elif not _invalid_state(buf, pos, sub_end) and (
                _read_state(buf, pos, sub_end, b64, b32) == 1
            ):
                ok = True
                for c in range(2):
                    values[c] = np.float32(_as_float64(b64[c]))
                for c in range(5):
                    values[2 + c] = _as_float32(b32[c])
            if ok:
                valid[a, k] = True
                xy[a, k, 0] = values[0]
                xy[a, k, 1] = values[1]
                length[a, k] = values[2]
                width[a, k] = values[3]
                heading[a, k] = values[4]
                velocity[a, k, 0] = values[5]
                velocity[a, k, 1] = values[6]
                if first_bad < 0:
                    for c in range(7):
                        if not np.isfinite(values[c]):
                            first_bad = a * 1000 + k * 10 + c
                            break
            k += 1
            pos = sub_end
    return first_bad


@leaf
def _lane_state(buf, pos, end, row, lints, lbits):  # type: ignore[no-untyped-def]
    """TrafficSignalLaneState: lane and state into ``lints[row]``, stop point x/y bits."""
    while pos < end:
        field, wire, pos = _tag(buf, pos, end)
        if pos < 0:
            return _BAD
        if field == 1 and wire == 0:  # lane (int64)
            value, pos = _varint(buf, pos, end)
            lints[row, 0] = _int64(value)
        elif field == 2 and wire == 0:  # state (closed enum 0..8)
            value, pos = _varint(buf, pos, end)
            code = _int32(value)
            if 0 <= code <= 8:
                lints[row, 1] = code
        elif field == 3 and wire == 2:  # stop_point
            sub_end, pos = _length(buf, pos, end)
            if pos < 0 or _point(buf, pos, sub_end, lbits, row, 2) < 0:
                return _BAD
            pos = sub_end
        else:
            pos = _skip(buf, pos, end, wire)
        if pos < 0:
            return _BAD
    return pos


@leaf
def _dynamic_state(buf, pos, end, row, dms, lints, lbits, meta):  # type: ignore[no-untyped-def]
    """DynamicMapState: the range of its lane states."""
    dms[row, 0] = meta[M_LANE_STATES]
    while pos < end:
        field, wire, pos = _tag(buf, pos, end)
        if pos < 0:
            return _BAD
        if field == 1 and wire == 2:  # lane_states
            sub_end, pos = _length(buf, pos, end)
            if pos < 0:
                return _BAD
            k = meta[M_LANE_STATES]
            if k >= lints.shape[0]:
                return _FULL
            lints[k, 0] = 0
            lints[k, 1] = 0
            lbits[k, 0] = 0
            lbits[k, 1] = 0
            if _lane_state(buf, pos, sub_end, k, lints, lbits) < 0:
                return _BAD
            meta[M_LANE_STATES] = k + 1
            pos = sub_end
        else:
            pos = _skip(buf, pos, end, wire)
        if pos < 0:
            return _BAD
    dms[row, 1] = meta[M_LANE_STATES]
    return pos


@leaf
def _new_point(pbits, meta):  # type: ignore[no-untyped-def]
    """Append a zeroed point; its row, or -2 when full."""
    p = meta[M_POINTS]
    if p >= pbits.shape[0]:
        return _FULL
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
        field, wire, pos = _tag(buf, pos, end)
        if pos < 0:
            return _BAD
        if type_field != 0 and field == type_field and wire == 0:
            value, pos = _varint(buf, pos, end)
            code = _int32(value)
            if 0 <= code <= type_max:
                feats[row, 2] = code
        elif points_field != 0 and field == points_field and wire == 2:
            sub_end, pos = _length(buf, pos, end)
            if pos < 0:
                return _BAD
            p = meta[M_POINTS]
            if p >= pbits.shape[0]:
                return _FULL
            meta[M_POINTS] = p + 1
            if _full_point(buf, pos, sub_end):
                # The layout protobuf writes for x, y, z all set: read it straight.
                pbits[p, 0], _ = _fixed(buf, pos + 1, sub_end, 8)
                pbits[p, 1], _ = _fixed(buf, pos + 10, sub_end, 8)
                pbits[p, 2], _ = _fixed(buf, pos + 19, sub_end, 8)
            else:
                pbits[p, 0] = 0
                pbits[p, 1] = 0
                pbits[p, 2] = 0
                if _point(buf, pos, sub_end, pbits, p, 3) < 0:
                    return _BAD
            pos = sub_end
        elif kind == STOP_SIGN and field == 2 and wire == 2:  # position: the one point
            sub_end, pos = _length(buf, pos, end)
            if pos < 0 or _point(buf, pos, sub_end, pbits, feats[row, 3], 3) < 0:
                return _BAD
            pos = sub_end
        else:  # speed_limit_mph, entry/exit lanes, neighbours, boundaries, stop lanes...
            pos = _skip(buf, pos, end, wire)
        if pos < 0:
            return _BAD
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
        field, wire, pos = _tag(buf, pos, end)
        if pos < 0:
            return _BAD
        if field == 1 and wire == 0:  # id (int64)
            value, pos = _varint(buf, pos, end)
            feats[row, 0] = _int64(value)
        elif wire == 2 and (3 <= field <= 5 or 7 <= field <= 10):
            sub_end, pos = _length(buf, pos, end)
            if pos < 0:
                return _BAD
            if field != feats[row, 1]:  # another oneof member: it replaces the previous
                feats[row, 1] = field
                feats[row, 2] = -1
                meta[M_POINTS] = feats[row, 3]
                if field == STOP_SIGN and _new_point(pbits, meta) < 0:  # its one position
                    return _FULL
            status = _feature_data(buf, pos, sub_end, row, field, feats, pbits, meta)
            if status < 0:
                return status
            pos = sub_end
        else:
            pos = _skip(buf, pos, end, wire)
        if pos < 0:
            return _BAD
    feats[row, 4] = meta[M_POINTS]
    return pos


@leaf
def _required(buf, pos, end, row, ttp):  # type: ignore[no-untyped-def]
    """RequiredPrediction: track_index and difficulty into ``ttp[row]``."""
    ttp[row, 0] = 0
    ttp[row, 1] = 0
    while pos < end:
        field, wire, pos = _tag(buf, pos, end)
        if pos < 0:
            return _BAD
        if field == 1 and wire == 0:  # track_index (int32)
            value, pos = _varint(buf, pos, end)
            ttp[row, 0] = _int32(value)
        elif field == 2 and wire == 0:  # difficulty (closed enum 0..2)
            value, pos = _varint(buf, pos, end)
            code = _int32(value)
            if 0 <= code <= 2:
                ttp[row, 1] = code
        else:
            pos = _skip(buf, pos, end, wire)
        if pos < 0:
            return _BAD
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
    if status == _FULL:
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
        field, wire, pos = _tag(buf, pos, n)
        if pos < 0:
            return _BAD
        if field == 1 and wire == 1:  # timestamps_seconds, unpacked
            pos += 8
            if pos > n:
                return _BAD
            meta[M_TIMESTAMPS] += 1
        elif field == 1 and wire == 2:  # timestamps_seconds, packed
            sub_end, pos = _length(buf, pos, n)
            if pos < 0 or (sub_end - pos) % 8:
                return _BAD
            meta[M_TIMESTAMPS] += (sub_end - pos) // 8
            pos = sub_end
        elif wire == 2 and (field == 2 or field == 7 or field == 8 or field == 11):
            sub_end, pos = _length(buf, pos, n)
            if pos < 0:
                return _BAD
            if field == 2:  # tracks
                row = meta[M_TRACKS]
                if row >= tracks.shape[0]:
                    return _FULL
                status = _track(buf, pos, sub_end, row, tracks, tcur, b64, b32)
                meta[M_TRACKS] = row + 1
            elif field == 7:  # dynamic_map_states
                row = meta[M_DMS]
                if row >= dms.shape[0]:
                    return _FULL
                status = _dynamic_state(buf, pos, sub_end, row, dms, lints, lbits, meta)
                meta[M_DMS] = row + 1
            elif field == 8:  # map_features
                row = meta[M_FEATURES]
                if row >= feats.shape[0]:
                    return _FULL
                status = _feature(buf, pos, sub_end, row, feats, pbits, meta)
                meta[M_FEATURES] = row + 1
            else:  # tracks_to_predict
                row = meta[M_TTP]
                if row >= ttp.shape[0]:
                    return _FULL
                status = _required(buf, pos, sub_end, row, ttp)
                meta[M_TTP] = row + 1
            if status < 0:
                return status
            pos = sub_end
        elif field == 4 and (wire == 0 or wire == 2):  # objects_of_interest
            sub_end = pos  # unpacked: one value, read below
            if wire == 2:  # packed: values up to the end of the field
                sub_end, pos = _length(buf, pos, n)
                if pos < 0:
                    return _BAD
            while wire == 0 or pos < sub_end:
                value, pos = _varint(buf, pos, n if wire == 0 else sub_end)
                if pos < 0:
                    return _BAD
                k = meta[M_OOI]
                if k >= ooi.shape[0]:
                    return _FULL
                ooi[k] = _int32(value)
                meta[M_OOI] = k + 1
                if wire == 0:
                    break
        elif field == 5 and wire == 2:  # scenario_id
            sub_end, pos = _length(buf, pos, n)
            if pos < 0:
                return _BAD
            meta[M_SID_START] = pos
            meta[M_SID_END] = sub_end
            pos = sub_end
        elif (field == 6 or field == 10) and wire == 0:  # sdc_track_index, current_time_index
            value, pos = _varint(buf, pos, n)
            if field == 6:
                meta[M_SDC] = _int32(value)
                meta[M_HAS_SDC] = 1
            else:
                meta[M_CURRENT] = _int32(value)
                meta[M_HAS_CURRENT] = 1
        else:  # lidar, camera tokens, unknown fields
            pos = _skip(buf, pos, n, wire)
        if pos < 0:
            return _BAD
    return pos


# --------------------------------------------------------------------------- scene loops
#
# The per-scene loops of the conversion, compiled as well: as numpy operations they
# cost more than the decoding.
