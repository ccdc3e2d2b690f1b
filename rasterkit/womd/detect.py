"""Which of WOMD's two record formats a record is, from its bytes alone.

Below both readers (:mod:`rasterkit.womd.tf_example`, :mod:`rasterkit.womd.scenario`)
and :mod:`rasterkit.womd.formats`, which reads either format: the Scenario reader
uses it to say that a record it cannot read is a tf.Example. It looks at the first
:data:`MAX_FIELDS` top-level wire fields only (microseconds).

Specification (how it decides): docs/womd-input.md, "Format detection".
"""

from __future__ import annotations

from typing import Literal

from rasterkit.errors import RecordError
from rasterkit.womd.wire import WireError, read_fields

__all__ = ["FORMATS", "INPUT_FORMATS", "MAX_FIELDS", "RecordFormat", "UnknownFormatError"]
__all__ += ["detect_format"]

RecordFormat = Literal["tf_example", "scenario"]
#: The record formats, as :func:`detect_format` names them.
FORMATS: tuple[str, ...] = ("tf_example", "scenario")
#: What a reader may be told a shard holds: a format, or ``"auto"`` (detected).
INPUT_FORMATS: tuple[str, ...] = ("auto", *FORMATS)
#: The most top-level fields :func:`detect_format` reads before deciding.
MAX_FIELDS = 16

# Top-level Scenario fields (scenario.proto) and their wire types.
_SCENARIO_FIELDS = {
    (1, 1),  # timestamps_seconds (double, unpacked)
    (2, 2),  # tracks
    (4, 0),  # objects_of_interest (int32, unpacked)
    (4, 2),  # objects_of_interest (packed)
    (5, 2),  # scenario_id
    (6, 0),  # sdc_track_index
    (7, 2),  # dynamic_map_states
    (8, 2),  # map_features
    (10, 0),  # current_time_index
    (11, 2),  # tracks_to_predict
    (12, 2),  # compressed_frame_laser_data
    (13, 2),  # frame_camera_tokens
}


class UnknownFormatError(RecordError):
    """A record that is neither a tf.Example nor a Scenario."""


def _features_content(raw: bytes, start: int, end: int) -> bool:
    """Whether ``raw[start:end]`` begins like a Features message (a map entry) or is
    empty."""
    if start == end:
        return True
    try:
        (first,) = read_fields(raw, 1, start, end)
    except WireError:
        return False
    return first[:2] == (1, 2)


def detect_format(
    raw: bytes, *, source: str | None = None, index: int | None = None
) -> RecordFormat:
    """``"tf_example"`` or ``"scenario"``: the format of one WOMD record (see the
    module for how it decides). Raises :class:`UnknownFormatError`, naming
    ``source`` and ``index``, for a record of neither format."""
    raw = bytes(raw)
    try:
        fields = read_fields(raw, MAX_FIELDS)
    except WireError as exc:
        raise UnknownFormatError(
            f"record is neither a tf.Example nor a Scenario (not protobuf: {exc})", source, index
        ) from None
    if not fields:
        raise UnknownFormatError("empty record: neither a tf.Example nor a Scenario", source, index)
    if all((f[0], f[1]) == (1, 2) for f in fields):
        if all(_features_content(raw, f[2], f[3]) for f in fields):
            return "tf_example"
    elif any((f[0], f[1]) in _SCENARIO_FIELDS for f in fields):
        return "scenario"
    raise UnknownFormatError(
        "record is neither a tf.Example nor a Scenario (top-level fields "
        + ", ".join(f"{f[0]}/wire type {f[1]}" for f in fields[:4])
        + ")",
        source,
        index,
    )
