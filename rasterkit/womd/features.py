"""The WOMD tf.Example feature description: the one table of names, dtypes and shapes.

Every WOMD feature rasterkit reads is declared here, once, and both parsers use it
(:func:`rasterkit.womd.tf_example.parse_example` and, through
:func:`rasterkit.womd.tf_reader.tf_feature_description`,
:func:`rasterkit.womd.tf_reader.tf_parse_example`). The roadgraph size depends on the
WOMD version (:func:`detect_version`). Specification: docs/womd-input.md, "The
tf.Example feature table".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cache
from typing import Any, Literal

import numpy as np

N_AGENTS = 128
N_TL = 16
N_PAST = 10
N_CURRENT = 1
N_FUTURE = 80

#: Roadgraph sample count per WOMD version (tf.Example format).
ROADGRAPH_SAMPLES: dict[str, int] = {
    "1.0": 20000,
    "1.1": 20000,
    "1.2": 30000,
    "1.2.1": 30000,
    "1.3": 30000,
}
#: The version :func:`detect_version` answers for each roadgraph sample count.
VERSION_BY_SAMPLES: dict[int, str] = {20000: "1.1", 30000: "1.2"}

Kind = Literal["float", "int64", "bytes"]
#: The tf.train.Feature oneof field that holds each kind.
PROTO_KIND: dict[str, str] = {"float": "float_list", "int64": "int64_list", "bytes": "bytes_list"}
NUMPY_DTYPE: dict[str, Any] = {"float": np.float32, "int64": np.int64, "bytes": object}

# (name, kind) of the per-step agent state features, state/{past,current,future}/<name>.
AGENT_STEP_FIELDS: tuple[tuple[str, Kind], ...] = (
    ("x", "float"),
    ("y", "float"),
    ("z", "float"),
    ("bbox_yaw", "float"),
    ("length", "float"),
    ("width", "float"),
    ("height", "float"),
    ("velocity_x", "float"),
    ("velocity_y", "float"),
    ("vel_yaw", "float"),
    ("speed", "float"),
    ("valid", "int64"),
    ("timestamp_micros", "int64"),
)
# (name, kind) of the per-step, per-signal traffic-light features.
TL_STEP_FIELDS: tuple[tuple[str, Kind], ...] = (
    ("state", "int64"),
    ("valid", "int64"),
    ("x", "float"),
    ("y", "float"),
    ("z", "float"),
    ("id", "int64"),
)
#: The three time segments and their step counts, in time order.
SEGMENTS: tuple[tuple[str, int], ...] = (
    ("past", N_PAST),
    ("current", N_CURRENT),
    ("future", N_FUTURE),
)


@dataclass(frozen=True)
class FeatureSpec:
    """One fixed-length feature: name, kind (float/int64/bytes), shape, and optionality.

    ``required`` features must be present; an absent optional one is filled with
    ``default`` (as TensorFlow's ``FixedLenFeature(default_value=...)`` does).
    """

    name: str
    kind: Kind
    shape: tuple[int, ...]
    required: bool = True
    default: float | int | bytes | None = None
    #: Number of values in the flat list.
    size: int = field(init=False, repr=False)
    #: The numpy dtype of the parsed array (float32, int64, or object for bytes).
    dtype: np.dtype = field(init=False, repr=False)
    #: The ``tf.train.Feature`` oneof field that must hold the values.
    proto_kind: str = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "size", math.prod(self.shape))
        object.__setattr__(self, "dtype", np.dtype(NUMPY_DTYPE[self.kind]))
        object.__setattr__(self, "proto_kind", PROTO_KIND[self.kind])

    def default_array(self) -> np.ndarray:
        """The array an absent optional feature parses to."""
        if self.default is None:
            raise ValueError(f"feature {self.name} is required and has no default")
        return np.full(self.shape, self.default, dtype=self.dtype)


def normalize_version(version: str) -> str:
    """``"v1.2"``/``"1.2"`` -> ``"1.2"``; raises ``ValueError`` for an unknown version."""
    v = str(version).strip().lower().removeprefix("v")
    if v not in ROADGRAPH_SAMPLES:
        known = ", ".join(ROADGRAPH_SAMPLES)
        raise ValueError(f"unknown WOMD version {version!r} (known: {known})")
    return v


def roadgraph_samples(version: str) -> int:
    """Number of roadgraph samples of a WOMD version's tf.Example format."""
    return ROADGRAPH_SAMPLES[normalize_version(version)]


def detect_version(n_roadgraph_samples: int) -> str | None:
    """The version of a record with that many roadgraph samples, or None if none fits.

    Records of v1.0 and v1.1 are indistinguishable (both 20000 samples): "1.1" is
    answered for them, "1.2" for 30000 samples (v1.2 and later).
    """
    return VERSION_BY_SAMPLES.get(int(n_roadgraph_samples))


@cache
def feature_specs(version: str = "1.1") -> tuple[FeatureSpec, ...]:
    """Every feature rasterkit reads, for one WOMD version, in a fixed order."""
    n = roadgraph_samples(version)
    specs: list[FeatureSpec] = [
        FeatureSpec("roadgraph_samples/xyz", "float", (n, 3)),
        FeatureSpec("roadgraph_samples/dir", "float", (n, 3)),
        FeatureSpec("roadgraph_samples/type", "int64", (n, 1)),
        FeatureSpec("roadgraph_samples/id", "int64", (n, 1)),
        FeatureSpec("roadgraph_samples/valid", "int64", (n, 1)),
        FeatureSpec("scenario/id", "bytes", (1,)),
        FeatureSpec("state/id", "float", (N_AGENTS,)),
        FeatureSpec("state/type", "float", (N_AGENTS,)),
        FeatureSpec("state/is_sdc", "int64", (N_AGENTS,)),
        FeatureSpec("state/tracks_to_predict", "int64", (N_AGENTS,)),
        FeatureSpec("state/objects_of_interest", "int64", (N_AGENTS,)),
        FeatureSpec("state/difficulty_level", "int64", (N_AGENTS,), required=False, default=0),
    ]
    for segment, steps in SEGMENTS:
        for name, kind in AGENT_STEP_FIELDS:
            specs.append(FeatureSpec(f"state/{segment}/{name}", kind, (N_AGENTS, steps)))
    for segment, steps in SEGMENTS:
        for name, kind in TL_STEP_FIELDS:
            specs.append(FeatureSpec(f"traffic_light_state/{segment}/{name}", kind, (steps, N_TL)))
        specs.append(
            FeatureSpec(f"traffic_light_state/{segment}/timestamp_micros", "int64", (steps,))
        )
    return tuple(specs)


def feature_names(version: str = "1.1") -> list[str]:
    """The names of every feature rasterkit reads."""
    return [spec.name for spec in feature_specs(normalize_version(version))]
