"""The TensorFlow reference reader: ``TFRecordDataset`` + ``tf.io.parse_single_example``.

It is the yardstick the fast path (:mod:`rasterkit.womd.tfrecord` and
:mod:`rasterkit.womd.tf_example`) is tested against, with the same feature table
(:mod:`rasterkit.womd.features`, as TensorFlow's by :func:`tf_feature_description`).
TensorFlow is imported lazily and only needed here (the ``rasterkit[tf]`` extra).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from types import ModuleType
from typing import Any

import numpy as np

from rasterkit.womd.features import detect_version, feature_specs, normalize_version

__all__ = [
    "import_tensorflow",
    "iter_tf_records",
    "tf_feature_description",
    "tf_parse_example",
    "tf_parse_scene",
]


def import_tensorflow() -> ModuleType:
    """Import and return ``tensorflow``, or raise a helpful :class:`ImportError`."""
    try:
        import tensorflow as tf
    except ImportError as exc:
        raise ImportError(
            "the TensorFlow reference reader needs tensorflow: pip install rasterkit[tf] "
            f"(or tensorflow-cpu) ({exc})"
        ) from exc
    return tf


def tf_feature_description(version: str = "1.1") -> dict[str, Any]:
    """The feature table as ``tf.io.FixedLenFeature`` objects, for ``tf.io.parse_single_example``.

    Imports TensorFlow, so it needs the ``rasterkit[tf]`` extra.
    """
    tf = import_tensorflow()
    tf_dtype = {"float": tf.float32, "int64": tf.int64, "bytes": tf.string}
    description: dict[str, Any] = {}
    for spec in feature_specs(normalize_version(version)):
        if spec.required:
            description[spec.name] = tf.io.FixedLenFeature(list(spec.shape), tf_dtype[spec.kind])
        else:
            description[spec.name] = tf.io.FixedLenFeature(
                list(spec.shape), tf_dtype[spec.kind], default_value=spec.default_array()
            )
    return description


def _tf_detect_version(raw: bytes) -> str:
    tf = import_tensorflow()
    parsed = tf.io.parse_single_example(
        raw, {"roadgraph_samples/xyz": tf.io.VarLenFeature(tf.float32)}
    )
    n = int(parsed["roadgraph_samples/xyz"].values.shape[0])
    version = detect_version(n // 3) if n % 3 == 0 else None
    if version is None:
        raise ValueError(f"roadgraph_samples/xyz has {n} values: no known WOMD version")
    return version


def tf_parse_example(raw: bytes, *, version: str | None = None) -> dict[str, np.ndarray]:
    """Parse one record with ``tf.io.parse_single_example``; ``{name: numpy array}``.

    Float features come back float32, int64 features int64, ``scenario/id`` as an
    object array of bytes, all in the shapes of the feature table. ``version`` is
    detected from the record (with TensorFlow) unless given. TensorFlow's own errors
    (``tf.errors.InvalidArgumentError``) propagate unchanged.
    """
    tf = import_tensorflow()
    version = normalize_version(version) if version is not None else _tf_detect_version(raw)
    parsed: dict[str, Any] = tf.io.parse_single_example(raw, tf_feature_description(version))
    out: dict[str, np.ndarray] = {}
    for name, tensor in parsed.items():
        value = tensor.numpy()
        if tensor.dtype == tf.string:
            value = np.asarray(value, dtype=object)
        out[name] = np.asarray(value)
    return out


def tf_parse_scene(raw: bytes, *, version: str | None = None):  # type: ignore[no-untyped-def]
    """A :class:`~rasterkit.scene.Scene` built from the TensorFlow-parsed features."""
    from rasterkit.womd.tf_example import scene_from_features

    return scene_from_features(tf_parse_example(raw, version=version))


def iter_tf_records(path: str | os.PathLike[str]) -> Iterator[tuple[int, bytes]]:
    """Stream ``(index, payload)`` of one shard with ``tf.data.TFRecordDataset``."""
    tf = import_tensorflow()
    dataset = tf.data.TFRecordDataset([os.fspath(path)])
    for index, record in enumerate(dataset):
        yield index, record.numpy()
