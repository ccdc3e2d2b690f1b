"""Parse WOMD tf.Example records into feature arrays and :class:`~rasterkit.scene.Scene`.

:func:`parse_example` decodes a record into exactly the features of
:mod:`rasterkit.womd.features` (bit-for-bit what ``tf.io.parse_single_example``
gives), :func:`scene_from_features` turns such a dict into the scene model, and
:func:`parse_scene` does both. Only tf.Example records: Scenario records are
:mod:`rasterkit.womd.scenario`'s.

Specification (decoding, the error policy and its table, agent slots):
docs/womd-input.md, "tf.Example records".
"""

from __future__ import annotations

from collections.abc import Collection

import numpy as np
from google.protobuf.message import DecodeError

from rasterkit.errors import RecordError
from rasterkit.scene import Agents, Roadgraph, Scene, TrafficLights
from rasterkit.womd.example_pb import BytesList, Example, Int64List
from rasterkit.womd.features import (
    SEGMENTS,
    FeatureSpec,
    detect_version,
    feature_specs,
    normalize_version,
)
from rasterkit.womd.wire import WireError, read_varint

__all__ = [
    "SCENE_FEATURES",
    "FeatureError",
    "FeatureKindError",
    "FeatureLengthError",
    "FeatureValueError",
    "MissingFeatureError",
    "NotAnExampleError",
    "parse_example",
    "parse_scene",
    "scene_from_features",
]


class NotAnExampleError(RecordError):
    """The record payload is not a tf.Example (protobuf decode error, or no features)."""


class FeatureError(RecordError):
    """A problem with one named feature of a record; ``feature`` holds its name."""

    def __init__(
        self,
        message: str,
        source: str | None = None,
        index: int | None = None,
        *,
        feature: str | None = None,
    ):
        super().__init__(message, source, index)
        self.feature = feature

    def at(self, source: str, index: int | None) -> FeatureError:
        """The same error, located in ``source`` at record ``index``."""
        return type(self)(self.reason, source, index, feature=self.feature)


class MissingFeatureError(FeatureError):
    """A required feature is absent."""


class FeatureKindError(FeatureError):
    """A feature holds another kind of list than declared (e.g. int64 for float)."""


class FeatureLengthError(FeatureError):
    """A feature has another number of values than declared."""


class FeatureValueError(FeatureError):
    """A feature holds values the scene cannot use (NaN/inf where it must be finite)."""


_KIND_NAMES = {"float_list": "float", "int64_list": "int64", "bytes_list": "bytes", None: "empty"}
_FIELD_KIND = {1: "bytes_list", 2: "float_list", 3: "int64_list"}

# --------------------------------------------------------------------------- decoders
#
# Two decoders give the same features. The wire scanner walks the canonical layout
# TensorFlow writes (Example{features} -> map entries {key, value} -> Feature{one list}
# -> one packed field) in Python, takes float lists straight from the bytes
# (np.frombuffer) and hands int64/bytes lists to protobuf; it skips lists nobody asked
# for. Anything else (unpacked lists, merged messages, unknown fields, malformed
# bytes) makes it give up, and the record goes through protobuf's Example.FromString,
# the authority on what is a valid tf.Example.


def _scan(raw: bytes) -> dict[str, tuple[int, int, int, int, int]] | None:
    """``{name: (list field, list start, list end, data start, data end)}`` or None.

    None when the record is not in the canonical layout (the protobuf decoder then
    decides). The list span is the FloatList/Int64List/BytesList message, the data
    span the packed values inside it; an empty Feature has list field 0.
    """
    try:
        n = len(raw)
        if n < 2 or raw[0] != 0x0A:
            return None
        length, pos = read_varint(raw, 1, n)
        if pos + length != n:
            return None
        out: dict[str, tuple[int, int, int, int, int]] = {}
        while pos < n:
            if raw[pos] != 0x0A:
                return None
            length, pos = read_varint(raw, pos + 1, n)
            entry_end = pos + length
            if entry_end > n or raw[pos] != 0x0A:
                return None
            length, p = read_varint(raw, pos + 1, n)
            key = raw[p : p + length].decode("utf-8")
            p += length
            if p >= entry_end or raw[p] != 0x12:
                return None
            length, p = read_varint(raw, p + 1, n)
            if p + length != entry_end:
                return None
            pos = entry_end
            if length == 0:
                out[key] = (0, p, p, p, p)
                continue
            tag = raw[p]
            field = tag >> 3
            if tag & 7 != 2 or field not in _FIELD_KIND:
                return None
            length, list_start = read_varint(raw, p + 1, n)
            if list_start + length != entry_end:
                return None
            if field == 1 or length == 0:  # bytes lists go to protobuf whole
                out[key] = (field, list_start, entry_end, list_start, list_start)
                continue
            if raw[list_start] != 0x0A:
                return None
            length, data_start = read_varint(raw, list_start + 1, n)
            if data_start + length != entry_end:
                return None
            if field == 2 and length % 4:
                return None
            if field == 3 and length and raw[entry_end - 1] >= 0x80:
                return None
            out[key] = (field, list_start, entry_end, data_start, entry_end)
        return out
    except (IndexError, UnicodeDecodeError, WireError):
        return None


class _WireFeatures:
    """Features located by :func:`_scan`, converted on demand."""

    def __init__(self, raw: bytes, spans: dict[str, tuple[int, int, int, int, int]]):
        self.raw = raw
        self.spans = spans
        self.view = memoryview(raw)

    def __len__(self) -> int:
        return len(self.spans)

    def get(self, name: str) -> tuple[str | None, int] | None:
        span = self.spans.get(name)
        if span is None:
            return None
        field, list_start, list_end, data_start, data_end = span
        kind = _FIELD_KIND.get(field)
        if kind == "float_list":
            return kind, (data_end - data_start) // 4
        if kind == "int64_list":
            data = np.frombuffer(self.raw, np.uint8, data_end - data_start, data_start)
            return kind, int(np.count_nonzero(data < 0x80))
        if kind == "bytes_list":
            return kind, len(BytesList.FromString(self.view[list_start:list_end]).value)
        return None, 0

    def array(self, name: str, spec: FeatureSpec) -> np.ndarray:
        _, list_start, list_end, data_start, data_end = self.spans[name]
        if spec.kind == "float":
            flat = np.frombuffer(self.raw, "<f4", (data_end - data_start) // 4, data_start)
            return flat.astype(np.float32).reshape(spec.shape)
        if spec.kind == "int64":
            data = np.frombuffer(self.raw, np.uint8, data_end - data_start, data_start)
            if data.size == spec.size:  # every value a single byte: 0..127
                return data.astype(np.int64).reshape(spec.shape)
            values = Int64List.FromString(self.view[list_start:list_end]).value
            return np.asarray(values, dtype=np.int64).reshape(spec.shape)
        return _bytes_array(BytesList.FromString(self.view[list_start:list_end]).value, spec)


class _ProtoFeatures:
    """Features of an ``Example.FromString`` message."""

    def __init__(self, fmap):  # type: ignore[no-untyped-def]
        self.fmap = fmap

    def __len__(self) -> int:
        return len(self.fmap)

    def get(self, name: str) -> tuple[str | None, int] | None:
        feature = self.fmap.get(name)
        if feature is None:
            return None
        kind = feature.WhichOneof("kind")
        return kind, (len(getattr(feature, kind).value) if kind is not None else 0)

    def array(self, name: str, spec: FeatureSpec) -> np.ndarray:
        values = getattr(self.fmap[name], spec.proto_kind).value
        if spec.kind == "bytes":
            return _bytes_array(values, spec)
        return np.asarray(values, dtype=spec.dtype).reshape(spec.shape)


def _bytes_array(values, spec: FeatureSpec) -> np.ndarray:  # type: ignore[no-untyped-def]
    array = np.empty(spec.size, dtype=object)
    array[:] = list(values)
    return array.reshape(spec.shape)


def _features_of(
    raw: bytes, decoder: str, source: str | None, index: int | None
) -> _WireFeatures | _ProtoFeatures:
    if decoder not in ("auto", "protobuf"):
        raise ValueError(f"decoder must be 'auto' or 'protobuf', got {decoder!r}")
    features: _WireFeatures | _ProtoFeatures | None = None
    if decoder == "auto":
        spans = _scan(raw)
        if spans is not None:
            features = _WireFeatures(raw, spans)
    if features is None:
        try:
            features = _ProtoFeatures(Example.FromString(raw).features.feature)
        except (DecodeError, TypeError) as exc:
            raise NotAnExampleError(f"record is not a tf.Example ({exc})", source, index) from None
    if len(features) == 0:
        raise NotAnExampleError(
            "record is not a WOMD tf.Example: it has no features (a Scenario-proto shard?)",
            source,
            index,
        )
    return features


def _resolve_version(
    features: _WireFeatures | _ProtoFeatures,
    version: str | None,
    source: str | None,
    index: int | None,
) -> str:
    if version is not None:
        return normalize_version(version)
    name = "roadgraph_samples/xyz"
    found = features.get(name)
    if found is None:
        raise MissingFeatureError(f"missing feature {name}", source, index, feature=name)
    kind, n = found
    if kind != "float_list":
        raise FeatureKindError(
            f"feature {name} holds {_KIND_NAMES.get(kind, kind)} values, expected float",
            source,
            index,
            feature=name,
        )
    detected = detect_version(n // 3) if n % 3 == 0 else None
    if detected is None:
        raise FeatureLengthError(
            f"feature {name} has {n} values, expected 60000 (WOMD v1.0/v1.1, 20000 samples)"
            " or 90000 (v1.2+, 30000 samples)",
            source,
            index,
            feature=name,
        )
    return detected


#: The features :func:`scene_from_features` reads (``parse_scene`` converts only these).
SCENE_FEATURES: frozenset[str] = frozenset(
    ["scenario/id", "state/id", "state/type", "state/is_sdc", "state/tracks_to_predict"]
    + ["state/objects_of_interest"]
    + [f"roadgraph_samples/{name}" for name in ("xyz", "type", "id", "valid")]
    + [
        f"state/{segment}/{name}"
        for segment, _ in SEGMENTS
        for name in ("x", "y", "bbox_yaw", "length", "width", "velocity_x", "velocity_y", "valid")
    ]
    + [
        f"traffic_light_state/{segment}/{name}"
        for segment, _ in SEGMENTS
        for name in ("state", "valid", "x", "y", "id")
    ]
)


def parse_example(
    raw: bytes,
    *,
    version: str | None = None,
    source: str | None = None,
    index: int | None = None,
    names: Collection[str] | None = None,
    decoder: str = "auto",
) -> dict[str, np.ndarray]:
    """Decode one WOMD tf.Example into ``{feature name: array}`` for every declared feature.

    Arrays have the shapes and dtypes of :func:`~rasterkit.womd.features.feature_specs`
    (float32, int64, or object arrays of bytes for ``scenario/id``), exactly as
    ``tf.io.parse_single_example`` gives them. ``version`` (e.g. ``"1.1"``, ``"1.2"``)
    fixes the roadgraph size; by default it is detected from the record.
    ``source``/``index`` only locate errors. ``names`` limits the conversion (and the
    result) to those features; every declared feature is still checked for presence,
    kind and length. ``decoder="protobuf"`` forces ``Example.FromString`` instead of
    the wire scanner (same result). Raises the errors of the table in
    docs/womd-input.md, "tf.Example records".
    """
    features = _features_of(raw, decoder, source, index)
    try:
        return _collect(features, version, names, source, index)
    except DecodeError as exc:  # a malformed list inside an otherwise sound record
        raise NotAnExampleError(f"record is not a tf.Example ({exc})", source, index) from None


def _version_hint(spec: FeatureSpec, count: int, version: str | None) -> str:
    """For a roadgraph feature of another size than the version given: the version its
    size fits (the usual cause is a --womd-version that is not the records')."""
    if version is None or not spec.name.startswith("roadgraph_samples/"):
        return ""
    width = spec.shape[1] if len(spec.shape) > 1 else 1
    fits = detect_version(count // width) if count % width == 0 else None
    if fits is None:
        return ""
    return f"; its size fits WOMD v{fits}, not v{version}: check --womd-version"


def _collect(
    features: _WireFeatures | _ProtoFeatures,
    version: str | None,
    names: Collection[str] | None,
    source: str | None,
    index: int | None,
) -> dict[str, np.ndarray]:
    specs = feature_specs(_resolve_version(features, version, source, index))
    out: dict[str, np.ndarray] = {}
    for spec in specs:
        found = features.get(spec.name)
        wanted = names is None or spec.name in names
        if found is None:
            if spec.required:
                raise MissingFeatureError(
                    f"missing feature {spec.name}", source, index, feature=spec.name
                )
            if wanted:
                out[spec.name] = spec.default_array()
            continue
        kind, count = found
        if kind is not None and kind != spec.proto_kind:
            raise FeatureKindError(
                f"feature {spec.name} holds {_KIND_NAMES.get(kind, kind)} values, "
                f"expected {spec.kind}",
                source,
                index,
                feature=spec.name,
            )
        if count != spec.size:
            raise FeatureLengthError(
                f"feature {spec.name} has {count} values, expected {spec.size} "
                f"(shape {list(spec.shape)}){_version_hint(spec, count, version)}",
                source,
                index,
                feature=spec.name,
            )
        if wanted:
            out[spec.name] = features.array(spec.name, spec)
    return out


# --------------------------------------------------------------------------- scene


def _join(features: dict[str, np.ndarray], prefix: str, field: str, axis: int) -> np.ndarray:
    return np.concatenate([features[f"{prefix}/{seg}/{field}"] for seg, _ in SEGMENTS], axis=axis)


def _step_feature(prefix: str, field: str, step: int) -> tuple[str, int]:
    """The feature name and its local step of global step ``step`` (0..90)."""
    start = 0
    for segment, steps in SEGMENTS:
        if step < start + steps:
            return f"{prefix}/{segment}/{field}", step - start
        start += steps
    raise IndexError(step)


def _check_agent_finite(
    values: np.ndarray, valid: np.ndarray, field: str, source: str | None, index: int | None
) -> None:
    if np.isfinite(values).all():
        return
    bad = valid & ~np.isfinite(values)
    if bad.any():
        slot, step = (int(v) for v in np.argwhere(bad)[0])
        name, local = _step_feature("state", field, step)
        raise FeatureValueError(
            f"non-finite value {values[slot, step]} in {name} at agent slot {slot}, "
            f"step {local} (a valid state); {int(bad.sum())} such value(s)",
            source,
            index,
            feature=name,
        )


#: 2**63: the first float beyond int64 (float32 holds it exactly).
_TWO_63 = float(2**63)


def _agent_scalar(
    features: dict[str, np.ndarray],
    name: str,
    any_valid: np.ndarray,
    source: str | None,
    index: int | None,
) -> np.ndarray:
    """An integer feature stored as float (``state/id``, ``state/type``) as int64.

    The value of an agent with valid states must be an integer that int64 holds
    exactly: NaN/inf, 1.5, 1e20 or 2**63 raise :class:`FeatureValueError` (a cast
    would change them). Never-valid padding slots holding such values get -1."""
    values = features[name]
    exact = (np.abs(values) < _TWO_63) & (np.floor(values) == values)  # False for NaN
    bad = any_valid & ~exact
    if bad.any():
        slot = int(np.flatnonzero(bad)[0])
        value, where = values[slot], f"in {name} at agent slot {slot} (an agent with valid states)"
        if not np.isfinite(value):
            message = f"non-finite value {value!s} {where}"
        else:
            why = "beyond the int64 range" if abs(float(value)) >= _TWO_63 else "not an integer"
            message = f"value {value!s} {where} is {why}: a cast to int64 would change it"
        raise FeatureValueError(
            f"{message}; {int(bad.sum())} such value(s)", source, index, feature=name
        )
    return np.where(exact, values, -1).astype(np.int64)


def _agents(features: dict[str, np.ndarray], source: str | None, index: int | None) -> Agents:
    valid = _join(features, "state", "valid", 1) > 0
    fields = {}
    for field in ("x", "y", "bbox_yaw", "length", "width", "velocity_x", "velocity_y"):
        values = _join(features, "state", field, 1)
        _check_agent_finite(values, valid, field, source, index)
        fields[field] = values
    any_valid = valid.any(axis=1)
    return Agents(
        xy=np.stack([fields["x"], fields["y"]], axis=-1),
        valid=valid,
        length=fields["length"],
        width=fields["width"],
        heading=fields["bbox_yaw"],
        velocity=np.stack([fields["velocity_x"], fields["velocity_y"]], axis=-1),
        id=_agent_scalar(features, "state/id", any_valid, source, index),
        type=_agent_scalar(features, "state/type", any_valid, source, index),
        tracks_to_predict=features["state/tracks_to_predict"] > 0,
        objects_of_interest=features["state/objects_of_interest"] > 0,
        is_sdc=features["state/is_sdc"] > 0,
    )


def _roadgraph(features: dict[str, np.ndarray], source: str | None, index: int | None) -> Roadgraph:
    valid = features["roadgraph_samples/valid"][:, 0] > 0
    n_valid = int(np.count_nonzero(valid))
    if n_valid == 0:
        return Roadgraph.empty()
    xyz = features["roadgraph_samples/xyz"]
    ids = features["roadgraph_samples/id"][:, 0]
    types = features["roadgraph_samples/type"][:, 0]
    if valid[:n_valid].all():  # the usual layout: valid samples first, then padding
        xyz, ids, types = xyz[:n_valid], ids[:n_valid], types[:n_valid]
    else:
        xyz, ids, types = xyz[valid], ids[valid], types[valid]
    # Column-wise stacking is much faster than copying the strided (n, :2) view.
    xy = np.stack([xyz[:, 0], xyz[:, 1]], axis=1)
    if not np.isfinite(xyz).all():  # z may be anything; x/y must be finite
        bad = ~np.isfinite(xy).all(axis=1)
        if bad.any():
            first = int(np.flatnonzero(valid)[np.flatnonzero(bad)[0]])
            raise FeatureValueError(
                f"non-finite x/y in roadgraph_samples/xyz at sample {first} (a valid sample); "
                f"{int(bad.sum())} such sample(s)",
                source,
                index,
                feature="roadgraph_samples/xyz",
            )
    if n_valid > 1 and not (ids[1:] >= ids[:-1]).all():
        order = np.argsort(ids, kind="stable")
        ids, types = ids[order], types[order]
        xy = xy[order]
    starts = np.flatnonzero(np.concatenate(([True], ids[1:] != ids[:-1])))
    offsets = np.empty(starts.shape[0] + 1, np.int64)
    offsets[:-1] = starts
    offsets[-1] = n_valid
    return Roadgraph(
        xy=xy,
        offsets=offsets,
        ids=ids[starts].astype(np.int64, copy=True),
        types=types[starts].astype(np.int64, copy=True),
    )


def _traffic_lights(
    features: dict[str, np.ndarray], source: str | None, index: int | None
) -> TrafficLights:
    prefix = "traffic_light_state"
    valid = _join(features, prefix, "valid", 0) > 0
    x = _join(features, prefix, "x", 0)
    y = _join(features, prefix, "y", 0)
    for field, values in (("x", x), ("y", y)):
        bad = valid & ~np.isfinite(values)
        if bad.any():
            step, slot = (int(v) for v in np.argwhere(bad)[0])
            name, local = _step_feature(prefix, field, step)
            raise FeatureValueError(
                f"non-finite value {values[step, slot]} in {name} at step {local}, "
                f"signal slot {slot} (a valid state)",
                source,
                index,
                feature=name,
            )
    return TrafficLights(
        state=_join(features, prefix, "state", 0),
        lane_id=_join(features, prefix, "id", 0),
        valid=valid,
        xy=np.stack([x, y], axis=-1),
    )


def _scenario_id(features: dict[str, np.ndarray], source: str | None, index: int | None) -> str:
    value = features["scenario/id"].reshape(-1)[0]
    if isinstance(value, str):
        return value
    try:
        return bytes(value).decode("utf-8")
    except UnicodeDecodeError:
        raise FeatureValueError(
            f"scenario/id {bytes(value)!r} is not UTF-8", source, index, feature="scenario/id"
        ) from None


def scene_from_features(
    features: dict[str, np.ndarray], *, source: str | None = None, index: int | None = None
) -> Scene:
    """Build a :class:`Scene` from a feature dict of :func:`parse_example` (or TF's).

    Agents: past(10) + current(1) + future(80) -> 91 steps, all 128 slots. Roadgraph:
    valid samples only, grouped by id (stable, sample order kept), polylines sorted
    by id, each typed by its first sample, x/y only. Traffic lights: (91, S).
    Raises :class:`FeatureValueError` for NaN/inf in valid states (docs/womd-input.md,
    "tf.Example records").
    """
    return Scene(
        scenario_id=_scenario_id(features, source, index),
        agents=_agents(features, source, index),
        roadgraph=_roadgraph(features, source, index),
        traffic_lights=_traffic_lights(features, source, index),
    )


def parse_scene(
    raw: bytes,
    *,
    source: str | None = None,
    index: int | None = None,
    version: str | None = None,
) -> Scene:
    """Decode one WOMD tf.Example record straight into a :class:`Scene`.

    ``source``/``index`` (the shard and record position) are carried into every
    error; ``version`` as in :func:`parse_example`.
    """
    features = parse_example(raw, version=version, source=source, index=index, names=SCENE_FEATURES)
    return scene_from_features(features, source=source, index=index)
