"""The compiled agent-slot loops of the Scenario reader: a Track's summary (what the
slot choice needs), the slot order, the states of the tracks in the slots.

Private to :mod:`rasterkit.womd.scenario` (through :mod:`rasterkit.womd.scenario_decode`),
beside the wire-format decoder (:mod:`rasterkit.womd._scenario_wire`, which calls
:func:`track` for every Track). Specification: docs/womd-input.md, "The compiled
Scenario decoder".
"""

from __future__ import annotations

import numpy as np

from rasterkit.jit import jit, leaf
from rasterkit.womd._wire_kernels import (
    BAD,
    as_float32,
    as_float64,
    as_int32,
    delimited,
    fixed,
    skip,
    tag,
    varint,
)

__all__ = ["CURRENT_STEP", "T_CURRENT_VALID", "T_END", "T_ID", "T_START", "T_STATES", "T_TYPE"]
__all__ += ["T_VALID", "choose_slots", "fill_slots", "track"]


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
        field, wire, pos = tag(buf, pos, end)
        if pos < 0:
            return BAD
        if (field == 2 or field == 3) and wire == 1:  # center_x, center_y
            bits, pos = fixed(buf, pos, end, 8)
            b64[field - 2] = bits
        elif (field == 5 or field == 6) and wire == 5:  # length, width
            bits, pos = fixed(buf, pos, end, 4)
            b32[field - 5] = np.uint32(bits)
        elif 8 <= field <= 10 and wire == 5:  # heading, velocity_x, velocity_y
            bits, pos = fixed(buf, pos, end, 4)
            b32[field - 6] = np.uint32(bits)
        elif field == 11 and wire == 0:  # valid
            value, pos = varint(buf, pos, end)
            valid = 1 if value != np.uint64(0) else 0
        else:  # center_z, height, unknown fields
            pos = skip(buf, pos, end, wire)
        if pos < 0:
            return BAD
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
def track(buf, pos, end, row, tracks, tcur, b64, b32):  # type: ignore[no-untyped-def]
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
        field, wire, pos = tag(buf, pos, end)
        if pos < 0:
            return BAD
        if field == 1 and wire == 0:  # id (int32)
            value, pos = varint(buf, pos, end)
            tracks[row, T_ID] = as_int32(value)
        elif field == 2 and wire == 0:  # object_type (closed enum 0..4)
            value, pos = varint(buf, pos, end)
            code = as_int32(value)
            if 0 <= code <= 4:
                tracks[row, T_TYPE] = code
        elif field == 3 and wire == 2:  # states
            sub_end, pos = delimited(buf, pos, end)
            if pos < 0:
                return BAD
            order = _full_state(buf, pos, sub_end)
            if order >= 0:
                valid = 1 if buf[pos + _FULL_VALUE_AT[order, 7]] != 0 else 0
                if n_states == CURRENT_STEP:
                    tcur[row, 0], _ = fixed(buf, pos + _FULL_VALUE_AT[order, 0], sub_end, 8)
                    tcur[row, 1], _ = fixed(buf, pos + _FULL_VALUE_AT[order, 1], sub_end, 8)
            elif _invalid_state(buf, pos, sub_end):
                valid = 0
                if n_states == CURRENT_STEP:
                    tcur[row, 0] = 0
                    tcur[row, 1] = 0
            else:
                valid = _read_state(buf, pos, sub_end, b64, b32)
                if valid < 0:
                    return BAD
                if n_states == CURRENT_STEP:
                    tcur[row, 0] = b64[0]
                    tcur[row, 1] = b64[1]
            if n_states == CURRENT_STEP:
                current = valid
            n_valid += valid
            n_states += 1
            pos = sub_end
        else:
            pos = skip(buf, pos, end, wire)
        if pos < 0:
            return BAD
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
    sx = as_float64(tcur[sdc, 0])
    sy = as_float64(tcur[sdc, 1])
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
            x = as_float64(tcur[t, 0])
            y = as_float64(tcur[t, 1])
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
            field, wire, pos = tag(buf, pos, end)
            if field != 3 or wire != 2:  # read once already: sound
                pos = skip(buf, pos, end, wire)
                continue
            sub_end, pos = delimited(buf, pos, end)
            ok = False
            order = _full_state(buf, pos, sub_end)
            if order >= 0:
                if buf[pos + _FULL_VALUE_AT[order, 7]] != 0:
                    ok = True
                    for c in range(2):
                        bits, _ = fixed(buf, pos + _FULL_VALUE_AT[order, c], sub_end, 8)
                        values[c] = np.float32(as_float64(bits))
                    for c in range(2, 7):
                        bits, _ = fixed(buf, pos + _FULL_VALUE_AT[order, c], sub_end, 4)
                        values[c] = as_float32(np.uint32(bits))
            elif not _invalid_state(buf, pos, sub_end) and (
                _read_state(buf, pos, sub_end, b64, b32) == 1
            ):
                ok = True
                for c in range(2):
                    values[c] = np.float32(as_float64(b64[c]))
                for c in range(5):
                    values[2 + c] = as_float32(b32[c])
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
