"""Reading (and synthesizing) Waymo Open Motion Dataset shards, of either record format.

This package is the one place that knows the WOMD formats: TFRecord framing
(:mod:`~rasterkit.womd.tfrecord`), protobuf's wire format (:mod:`~rasterkit.womd.wire`),
the tf.Example schema and feature table (:mod:`~rasterkit.womd.example_pb`,
:mod:`~rasterkit.womd.features`), tf.Example parsing into the format-neutral
:class:`~rasterkit.scene.Scene` (:mod:`~rasterkit.womd.tf_example`; the TensorFlow
reference reader :mod:`~rasterkit.womd.tf_reader` needs ``rasterkit[tf]``), the
Scenario schema and parsing into the same Scene (:mod:`~rasterkit.womd.scenario_pb`,
:mod:`~rasterkit.womd.scenario` and its ``scenario_*`` parts), format detection and
one parser for both (:mod:`~rasterkit.womd.detect`, :mod:`~rasterkit.womd.formats`),
synthetic shards of both formats (:mod:`~rasterkit.womd.synthetic` and its
``synthetic_*`` parts). Specification: docs/womd-input.md.
"""

from __future__ import annotations

from rasterkit.womd.features import (
    ROADGRAPH_SAMPLES,
    FeatureSpec,
    detect_version,
    feature_names,
    feature_specs,
)
from rasterkit.womd.formats import (
    FormatMismatchError,
    ShardFormat,
    UnknownFormatError,
    detect_format,
    parse_record,
)
from rasterkit.womd.scenario import (
    FieldLengthError,
    FieldValueError,
    MissingFieldError,
    NotAScenarioError,
    ScenarioConversion,
    ScenarioFieldError,
    parse_scenario,
)
from rasterkit.womd.synthetic import (
    corrupt_shard,
    encode_example,
    make_example,
    make_features,
    write_example_dataset,
    write_shard,
)
from rasterkit.womd.synthetic_scenario import (
    converted_features,
    encode_scenario,
    make_scenario,
    write_scenario_shard,
)
from rasterkit.womd.tf_example import (
    FeatureError,
    FeatureKindError,
    FeatureLengthError,
    FeatureValueError,
    MissingFeatureError,
    NotAnExampleError,
    parse_example,
    parse_scene,
    scene_from_features,
)
from rasterkit.womd.tf_reader import (
    iter_tf_records,
    tf_feature_description,
    tf_parse_example,
    tf_parse_scene,
)
from rasterkit.womd.tfrecord import (
    DuplicateInputError,
    NoInputError,
    TFRecordWriter,
    count_records,
    iter_inputs,
    iter_records,
    masked_crc32c,
    resolve_inputs,
    write_records,
)

__all__ = [
    "ROADGRAPH_SAMPLES",
    "DuplicateInputError",
    "FeatureError",
    "FeatureKindError",
    "FeatureLengthError",
    "FeatureSpec",
    "FeatureValueError",
    "FieldLengthError",
    "FieldValueError",
    "FormatMismatchError",
    "MissingFeatureError",
    "MissingFieldError",
    "NoInputError",
    "NotAScenarioError",
    "NotAnExampleError",
    "ScenarioConversion",
    "ScenarioFieldError",
    "ShardFormat",
    "TFRecordWriter",
    "UnknownFormatError",
    "converted_features",
    "corrupt_shard",
    "count_records",
    "detect_format",
    "detect_version",
    "encode_example",
    "encode_scenario",
    "feature_names",
    "feature_specs",
    "iter_inputs",
    "iter_records",
    "iter_tf_records",
    "make_example",
    "make_features",
    "make_scenario",
    "masked_crc32c",
    "parse_example",
    "parse_record",
    "parse_scenario",
    "parse_scene",
    "resolve_inputs",
    "scene_from_features",
    "tf_feature_description",
    "tf_parse_example",
    "tf_parse_scene",
    "write_example_dataset",
    "write_records",
    "write_scenario_shard",
    "write_shard",
]
