"""Which of WOMD's two record formats a record is, and one parser for both.

WOMD ships every split twice, as ``tf_example`` shards (``tf.train.Example``
records, read by :func:`rasterkit.womd.tf_example.parse_scene`) and ``scenario`` shards
(``waymo.open_dataset.Scenario`` protos, read by
:func:`rasterkit.womd.scenario.parse_scenario`). :func:`detect_format` tells them
apart from the record bytes alone, and :func:`parse_record` reads either into the
same :class:`~rasterkit.scene.Scene`. :class:`ShardFormat` holds one shard to one
format (detected on its first record, or given), as the conversion and the shard
loader read shards.

How detection decides: :mod:`rasterkit.womd.detect`.
"""

from __future__ import annotations

from rasterkit.errors import RecordError
from rasterkit.scene import Scene
from rasterkit.womd.detect import (
    FORMATS,
    INPUT_FORMATS,
    MAX_FIELDS,
    RecordFormat,
    UnknownFormatError,
    detect_format,
)
from rasterkit.womd.features import normalize_version
from rasterkit.womd.scenario import DEFAULT_VERSION, parse_scenario
from rasterkit.womd.tf_example import parse_scene

__all__ = ["FORMATS", "INPUT_FORMATS", "MAX_FIELDS", "FormatMismatchError", "RecordFormat"]
__all__ += ["ShardFormat", "UnknownFormatError", "conversion_version", "detect_format"]
__all__ += ["parse_record"]

_FORMAT_NAMES = {"tf_example": "tf.Example", "scenario": "Scenario"}


class FormatMismatchError(RecordError):
    """A record of the other format than its shard's (detected on the shard's first
    record, or given): a bad record, as one that does not parse."""


def parse_record(
    raw: bytes,
    *,
    format: str = "auto",
    source: str | None = None,
    index: int | None = None,
    version: str | None = None,
) -> Scene:
    """One WOMD record, of either format, as a :class:`~rasterkit.scene.Scene`.

    ``format``: ``"auto"`` (:func:`detect_format`), ``"tf_example"``
    (:func:`~rasterkit.womd.tf_example.parse_scene`) or ``"scenario"``
    (:func:`~rasterkit.womd.scenario.parse_scenario`). ``source``/``index`` locate
    errors; ``version`` is the WOMD version: for tf.Example records the roadgraph
    size (detected when None), for Scenario records the conversion to follow
    (:data:`~rasterkit.womd.scenario.DEFAULT_VERSION` when None). Raises the
    :class:`~rasterkit.errors.RecordError` subclasses of the chosen parser, or
    :class:`UnknownFormatError`.
    """
    if format == "auto":
        format = detect_format(raw, source=source, index=index)
    if format == "tf_example":
        return parse_scene(raw, source=source, index=index, version=version)
    if format == "scenario":
        return parse_scenario(raw, source, index, version=version)
    raise ValueError(f"format must be 'auto', 'tf_example' or 'scenario', got {format!r}")


class ShardFormat:
    """The record format of one shard, held for all of its records.

    ``format="auto"``: the first record that :func:`detect_format` decides (the
    shard's first record, unless that one is bad) sets the shard's format; every later
    record is parsed in it, and a record of the other format is a
    :class:`FormatMismatchError`. ``"tf_example"``/``"scenario"``: every record is
    parsed in that format, with no detection; a record that fails to parse and is
    detected to be of the other format is a :class:`FormatMismatchError` that says so.
    Detection thus costs one look at the first record (microseconds) and nothing on
    the records that parse. ``version`` is :func:`parse_record`'s.
    """

    def __init__(
        self, format: str = "auto", *, version: str | None = None, source: str | None = None
    ) -> None:
        if format not in INPUT_FORMATS:
            raise ValueError(f"format must be one of {', '.join(INPUT_FORMATS)}, got {format!r}")
        self.given = format
        self.version = version
        self.source = source
        #: The shard's format, once known (at once when given).
        self.format: str | None = None if format == "auto" else format
        #: The record it was detected on (None when given, or not yet known).
        self.detected_at: int | None = None

    def parse(self, raw: bytes, index: int) -> Scene:
        """Record ``index`` of the shard as a Scene (raises a
        :class:`~rasterkit.errors.RecordError` naming shard and record)."""
        if self.format is None:
            self.format = detect_format(raw, source=self.source, index=index)
            self.detected_at = index
        try:
            return parse_record(
                raw, format=self.format, source=self.source, index=index, version=self.version
            )
        except RecordError as exc:
            mismatch = self._mismatch(raw, index)
            if mismatch is None:
                raise
            raise mismatch from exc

    def _mismatch(self, raw: bytes, index: int) -> FormatMismatchError | None:
        """The error for a record of another format than the shard's, if it is one."""
        try:
            actual = detect_format(raw)
        except UnknownFormatError:
            return None
        if actual == self.format:
            return None
        held = _FORMAT_NAMES[self.format or ""]
        if self.detected_at is not None:
            why = (
                f"record is a {_FORMAT_NAMES[actual]}, but this shard holds {held} records "
                f"(detected on record {self.detected_at}); a shard holds one format"
            )
        else:
            why = (
                f"record is a {_FORMAT_NAMES[actual]}, not a {held} (--input-format "
                f"{self.given} was given): use --input-format {actual} or auto"
            )
        return FormatMismatchError(why, self.source, index)

    def provenance(self) -> dict[str, str]:
        """What a store records of the shard's format: ``{"format": "scenario",
        "womd_version": V}`` (the conversion rules followed) for Scenario shards,
        nothing for tf.Example shards (as before Scenario input existed) or a shard
        whose format never became known."""
        if self.format != "scenario":
            return {}
        return {"format": "scenario", "womd_version": conversion_version(self.version)}


def conversion_version(version: str | None) -> str:
    """The WOMD version whose Scenario conversion :func:`parse_record` follows for
    ``version`` (None: :data:`~rasterkit.womd.scenario.DEFAULT_VERSION`), normalized."""
    return normalize_version(DEFAULT_VERSION if version is None else version)
