"""Reading protobuf's wire format in Python: varints and the fields of a message.

The one pure-Python reader of the wire format, shared by format detection
(:mod:`rasterkit.womd.detect`) and the tf.Example wire scanner
(:mod:`rasterkit.womd.tf_example`). The compiled Scenario decoder has its own
primitives (:mod:`rasterkit.womd._wire_kernels`; its docstring says why).
"""

from __future__ import annotations

__all__ = [
    "FIXED32",
    "FIXED64",
    "LENGTH_DELIMITED",
    "VARINT",
    "WireError",
    "read_field",
    "read_fields",
    "read_varint",
]

#: Wire types (groups, 3 and 4, never occur in WOMD records and are not read).
VARINT, FIXED64, LENGTH_DELIMITED, FIXED32 = 0, 1, 2, 5


class WireError(ValueError):
    """Bytes that are not protobuf's wire format: a truncated or overlong varint, a
    field number 0, a group or invalid wire type, a field past the end of the bytes
    read."""


def read_varint(buf: bytes, pos: int, end: int) -> tuple[int, int]:
    """The varint at ``buf[pos:end]`` and the position after it. Raises
    :class:`WireError` when it is truncated or longer than 10 bytes."""
    if pos < end:
        byte = buf[pos]
        if byte < 0x80:  # the common case: one byte
            return byte, pos + 1
        result, shift = byte & 0x7F, 7
        pos += 1
        while pos < end and shift <= 63:
            byte = buf[pos]
            pos += 1
            result |= (byte & 0x7F) << shift
            if byte < 0x80:
                return result, pos
            shift += 7
    raise WireError("truncated or overlong varint")


def read_field(buf: bytes, pos: int, end: int) -> tuple[int, int, int, int]:
    """The field whose tag is at ``buf[pos:end]``: (number, wire type, value start,
    value end); a length-delimited value starts after its length. Raises
    :class:`WireError` for a field number 0, a group or invalid wire type, or a
    value past ``end``."""
    tag, pos = read_varint(buf, pos, end)
    number, wire = tag >> 3, tag & 7
    if number == 0:
        raise WireError("field number 0")
    start = pos
    if wire == VARINT:
        _, pos = read_varint(buf, pos, end)
    elif wire == FIXED64:
        pos += 8
    elif wire == LENGTH_DELIMITED:
        length, start = read_varint(buf, pos, end)
        pos = start + length
    elif wire == FIXED32:
        pos += 4
    else:  # groups (never in WOMD records) and invalid wire types
        raise WireError(f"wire type {wire}")
    if pos > end:
        raise WireError("field past the end of the record")
    return number, wire, start, pos


def read_fields(
    buf: bytes, limit: int, pos: int = 0, end: int | None = None
) -> list[tuple[int, int, int, int]]:
    """The first ``limit`` fields (:func:`read_field`'s tuples) of the message in
    ``buf[pos:end]`` (all of ``buf`` by default)."""
    out = []
    end = len(buf) if end is None else end
    while pos < end and len(out) < limit:
        field = read_field(buf, pos, end)
        out.append(field)
        pos = field[3]
    return out
