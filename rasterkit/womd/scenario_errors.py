"""The errors of Scenario records: :class:`~rasterkit.errors.RecordError` subclasses
that also are the tf.Example reader's, so that a caller catches one kind for both
formats. Which problem raises which: docs/womd-input.md, "Scenario records".
"""

from __future__ import annotations

from rasterkit.errors import RecordError
from rasterkit.womd.tf_example import (
    FeatureError,
    FeatureLengthError,
    FeatureValueError,
    MissingFeatureError,
)

__all__ = [
    "FieldLengthError",
    "FieldValueError",
    "MissingFieldError",
    "NotAScenarioError",
    "ScenarioFieldError",
]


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
