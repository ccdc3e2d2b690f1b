"""The compiled primitives of protobuf's wire format (varints, tags, length-delimited
and fixed-size values, skipping a field, the casts of their bits), the one definition
that the numba decoders of Scenario records (:mod:`rasterkit.womd._scenario_wire`,
:mod:`rasterkit.womd._scenario_tracks`) share.

Separate from :mod:`rasterkit.womd.wire`, the pure-Python reader that format detection
and the tf.Example scanner share, because Python callers would be slower through
these: a compiled varint called from Python costs about twice the Python one (700 ns
against 330 ns, measured), and numba's import (a quarter of a second or more) is a
cost that tf.Example reading and detection never pay. Compiled code needs its own
dialect too: uint64 values, and no ``raise`` (it makes numba's loops many times
slower), so malformed input gives the position :data:`BAD`. Specification:
docs/womd-input.md, "The compiled Scenario decoder".
"""

from __future__ import annotations

import sys

import numpy as np
from llvmlite import ir
from numba.core import types
from numba.extending import intrinsic

from rasterkit.jit import leaf

__all__ = ["BAD", "FULL", "as_float32", "as_float64", "as_int32", "as_int64", "delimited"]
__all__ += ["fixed", "skip", "tag", "varint"]

#: The position a primitive returns for malformed input.
BAD = -1
#: The status of a decoder whose output array is full (see
#: :mod:`rasterkit.womd._scenario_wire`: it cannot happen with the sure bound).
FULL = -2


@intrinsic
def as_float64(typingctx, bits):  # type: ignore[no-untyped-def]
    """The double whose IEEE bits are the uint64 ``bits``."""

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        return builder.bitcast(args[0], ir.DoubleType())

    return types.float64(types.uint64), codegen


@intrinsic
def as_float32(typingctx, bits):  # type: ignore[no-untyped-def]
    """The float whose IEEE bits are the uint32 ``bits``."""

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        return builder.bitcast(args[0], ir.FloatType())

    return types.float32(types.uint32), codegen


@leaf
def varint(buf, pos, end):  # type: ignore[no-untyped-def]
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
    return result, BAD


@leaf
def tag(buf, pos, end):  # type: ignore[no-untyped-def]
    """(field number, wire type, position after the tag); position -1 when malformed."""
    value, pos = varint(buf, pos, end)
    field = np.int64(value >> np.uint64(3))
    wire = np.int64(value & np.uint64(7))
    if pos < 0 or value > np.uint64(0xFFFFFFFF) or field == 0:
        return 0, 0, BAD
    return field, wire, pos


@leaf
def delimited(buf, pos, end):  # type: ignore[no-untyped-def]
    """(end of a length-delimited value, its start); both -1 when it overruns ``end``."""
    n, pos = varint(buf, pos, end)
    if pos < 0 or n > np.uint64(end - pos):
        return BAD, BAD
    return pos + np.int64(n), pos


@leaf
def as_int32(value):  # type: ignore[no-untyped-def]
    """The int32 of a varint's uint64 (its low 32 bits, two's complement), as
    protobuf reads an int32 or enum field."""
    low = np.int64(value & np.uint64(0xFFFFFFFF))
    return low - 4294967296 if low >= 2147483648 else low


@leaf
def as_int64(value):  # type: ignore[no-untyped-def]
    """The int64 of a varint's uint64 (two's complement), as protobuf reads an int64."""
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
    def fixed(buf, pos, end, size):  # type: ignore[no-untyped-def]
        """(little-endian bits of a fixed32/fixed64 value, position after it)."""
        if pos + size > end:
            return np.uint64(0), BAD
        if size == 8:
            return _load64(buf, pos), pos + 8
        return np.uint64(_load32(buf, pos)), pos + 4

else:  # assemble the bytes

    @leaf
    def fixed(buf, pos, end, size):  # type: ignore[no-untyped-def]
        """(little-endian bits of a fixed32/fixed64 value, position after it)."""
        if pos + size > end:
            return np.uint64(0), BAD
        bits = np.uint64(0)
        for k in range(size):
            bits |= np.uint64(buf[pos + k]) << np.uint64(8 * k)
        return bits, pos + size


@leaf
def skip(buf, pos, end, wire):  # type: ignore[no-untyped-def]
    """Position after the value of a field of wire type ``wire``; -1 for groups
    (wire types 3/4: the caller hands such records to protobuf) and invalid types."""
    if wire == 0:
        _, pos = varint(buf, pos, end)
    elif wire == 1:
        pos += 8
    elif wire == 2:
        pos, _ = delimited(buf, pos, end)
    elif wire == 5:
        pos += 4
    else:
        return BAD
    if pos > end:
        return BAD
    return pos
