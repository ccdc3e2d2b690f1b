"""parse_example / parse_scene: TF parity, the scene model, the error policy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rasterkit.errors import RecordError
from rasterkit.womd.features import detect_version, feature_names, feature_specs
from rasterkit.womd.synthetic import encode_example, make_example, make_features, write_shard
from rasterkit.womd.tf_example import (
    FeatureKindError,
    FeatureLengthError,
    FeatureValueError,
    MissingFeatureError,
    NotAnExampleError,
    parse_example,
    parse_scene,
    scene_from_features,
)
from rasterkit.womd.tfrecord import iter_records, write_records

SRC = "gs://bucket/training.tfrecord-00007-of-01000"


def _tf():
    return pytest.importorskip("tensorflow")


def _real_raw(real_record: Path) -> bytes:
    return next(iter_records(real_record))[1]


@pytest.fixture(scope="module")
def synthetic_raw() -> bytes:
    return make_example(5)


@pytest.fixture(scope="module")
def real_tf(real_record: Path) -> dict[str, np.ndarray]:
    """The real record parsed by TensorFlow alone (its own tf.train.Example + parser)."""
    tf = _tf()
    raw = _real_raw(real_record)
    proto = tf.train.Example.FromString(raw)
    description = {}
    for name, feature in proto.features.feature.items():
        kind = feature.WhichOneof("kind")
        dtype = {"float_list": tf.float32, "int64_list": tf.int64, "bytes_list": tf.string}[kind]
        description[name] = tf.io.VarLenFeature(dtype)
    parsed = tf.io.parse_single_example(raw, description)
    return {name: tf.sparse.to_dense(value).numpy() for name, value in parsed.items()}


def _assert_same(ours: dict[str, np.ndarray], theirs: dict[str, np.ndarray]) -> None:
    assert sorted(ours) == sorted(theirs)
    for name in ours:
        a, b = ours[name], theirs[name]
        assert a.dtype == b.dtype, name
        assert a.shape == b.shape, name
        if a.dtype == object:
            assert a.tolist() == b.tolist(), name
        else:
            assert a.tobytes() == b.tobytes(), name  # bitwise, NaN payloads included


# --------------------------------------------------------------------------- TF parity


@pytest.mark.slow  # TensorFlow: its import alone takes about 5 s
@pytest.mark.tf
@pytest.mark.real
def test_real_record_parity_with_tf(real_record: Path) -> None:
    from rasterkit.womd.tf_reader import tf_parse_example

    raw = _real_raw(real_record)
    ours = parse_example(raw)
    assert sorted(ours) == sorted(feature_names())
    _assert_same(ours, tf_parse_example(raw))


@pytest.mark.slow  # TensorFlow: its import alone takes about 5 s
@pytest.mark.tf
@pytest.mark.real
def test_feature_table_matches_real_record(real_record: Path, real_tf) -> None:
    # Every key of the real record is in the table, with its kind and length.
    specs = {spec.name: spec for spec in feature_specs(detect_version(20000))}
    assert set(real_tf) == set(specs)
    for name, values in real_tf.items():
        spec = specs[name]
        assert values.size == spec.size, name
        assert values.dtype.kind == {"float": "f", "int64": "i", "bytes": "O"}[spec.kind], name


@pytest.mark.slow  # TensorFlow: its import alone takes about 5 s
@pytest.mark.tf
def test_synthetic_parity_with_tf(tmp_path: Path) -> None:
    from rasterkit.womd.tf_reader import iter_tf_records, tf_parse_example

    path = write_shard(tmp_path / "s.tfrecord", 3, seed=2)
    extra = [make_example(9, version="1.2"), make_example(10, empty_roadgraph=True)]
    more = write_records(tmp_path / "more.tfrecord", extra)
    raws = [r for _, r in iter_tf_records(path)] + [r for _, r in iter_tf_records(more)]
    assert len(raws) == 5
    for raw in raws:
        _assert_same(parse_example(raw), tf_parse_example(raw))


@pytest.mark.slow  # TensorFlow: its import alone takes about 5 s
@pytest.mark.tf
def test_optional_difficulty_level_default_matches_tf() -> None:
    from rasterkit.womd.tf_reader import tf_parse_example

    raw = make_example(3, drop=["state/difficulty_level"])
    ours, theirs = parse_example(raw), tf_parse_example(raw)
    _assert_same(ours, theirs)
    assert (ours["state/difficulty_level"] == 0).all()


@pytest.mark.slow  # TensorFlow: its import alone takes about 5 s
@pytest.mark.tf
def test_tf_scene_equals_our_scene(synthetic_raw: bytes) -> None:
    from rasterkit.womd.tf_reader import tf_parse_scene

    ours, theirs = parse_scene(synthetic_raw), tf_parse_scene(synthetic_raw)
    assert ours.scenario_id == theirs.scenario_id
    for part in ("agents", "roadgraph", "traffic_lights"):
        a, b = getattr(ours, part), getattr(theirs, part)
        for field in a.__dataclass_fields__:
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


# --------------------------------------------------------------------------- scene model


@pytest.mark.slow  # TensorFlow: its import alone takes about 5 s
@pytest.mark.tf
@pytest.mark.real
def test_real_scene_against_tf_features(real_record: Path, real_tf) -> None:
    scene = parse_scene(_real_raw(real_record), source=str(real_record), index=0)
    f = real_tf
    assert scene.scenario_id == f["scenario/id"][0].decode()

    agents = scene.agents
    assert len(agents) == 128
    assert agents.xy.shape == (128, 91, 2) and agents.xy.dtype == np.float32
    assert int(agents.valid[:, 10].sum()) == int(f["state/current/valid"].sum())
    assert int(agents.valid.sum()) == int(
        f["state/past/valid"].sum() + f["state/current/valid"].sum() + f["state/future/valid"].sum()
    )
    assert int(agents.tracks_to_predict.sum()) == 8 == int(f["state/tracks_to_predict"].sum())
    assert int(agents.is_sdc.sum()) == 1
    np.testing.assert_array_equal(agents.id, f["state/id"].astype(np.int64))
    np.testing.assert_array_equal(agents.type, f["state/type"].astype(np.int64))
    past_x = f["state/past/x"].reshape(128, 10)
    future_y = f["state/future/y"].reshape(128, 80)
    np.testing.assert_array_equal(agents.xy[:, :10, 0], past_x)
    np.testing.assert_array_equal(agents.xy[:, 10, 0], f["state/current/x"])
    np.testing.assert_array_equal(agents.xy[:, 11:, 1], future_y)
    np.testing.assert_array_equal(
        agents.heading[:, 11:], f["state/future/bbox_yaw"].reshape(128, 80)
    )
    np.testing.assert_array_equal(agents.velocity[:, 10, 1], f["state/current/velocity_y"])

    rg = scene.roadgraph
    xyz = f["roadgraph_samples/xyz"].reshape(-1, 3)
    ids = f["roadgraph_samples/id"]
    types = f["roadgraph_samples/type"]
    valid = f["roadgraph_samples/valid"] > 0
    unique_ids = sorted(set(ids[valid].tolist()))
    assert len(rg) == len(unique_ids) > 0
    assert rg.ids.tolist() == unique_ids
    assert rg.xy.shape == (int(valid.sum()), 2)
    assert rg.offsets[0] == 0 and rg.offsets[-1] == valid.sum()
    for k, pid in enumerate(unique_ids):
        mask = valid & (ids == pid)
        np.testing.assert_array_equal(rg.xy[rg.offsets[k] : rg.offsets[k + 1]], xyz[mask, :2])
        assert rg.types[k] == types[mask][0]

    tl = scene.traffic_lights
    state = np.concatenate(
        [f[f"traffic_light_state/{s}/state"].reshape(-1, 16) for s in ("past", "current", "future")]
    )
    lane = np.concatenate(
        [f[f"traffic_light_state/{s}/id"].reshape(-1, 16) for s in ("past", "current", "future")]
    )
    assert tl.state.shape == (91, 16)
    np.testing.assert_array_equal(tl.state, state)
    np.testing.assert_array_equal(tl.lane_id, lane)
    assert int(tl.valid.sum()) == int(
        sum(f[f"traffic_light_state/{s}/valid"].sum() for s in ("past", "current", "future"))
    )


def _small_roadgraph(features: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    n = features["roadgraph_samples/xyz"].shape[0]
    xyz = np.full((n, 3), -1.0, np.float32)
    ids = np.full((n, 1), -1, np.int64)
    types = np.full((n, 1), -1, np.int64)
    valid = np.zeros((n, 1), np.int64)
    rows = [  # (x, y, id, type, valid), in sample order
        (0.0, 0.0, 5, 2, 1),
        (1.0, 0.0, 3, 18, 1),
        (2.0, 0.0, 5, 7, 1),
        (3.0, 0.0, 9, 17, 1),
        (4.0, 0.0, 3, 18, 0),
        (5.0, 0.0, 3, 15, 1),
        (6.0, 0.0, 11, 2, 0),
    ]
    for i, (x, y, pid, ptype, ok) in enumerate(rows):
        xyz[i] = (x, y, 0.0)
        ids[i], types[i], valid[i] = pid, ptype, ok
    return {
        **features,
        "roadgraph_samples/xyz": xyz,
        "roadgraph_samples/id": ids,
        "roadgraph_samples/type": types,
        "roadgraph_samples/valid": valid,
    }


def test_roadgraph_grouping_is_stable_and_sorted() -> None:
    features = _small_roadgraph(make_features(1))
    rg = parse_scene(make_example(1, overrides=features)).roadgraph
    assert rg.ids.tolist() == [3, 5, 9]
    assert rg.types.tolist() == [18, 2, 17]  # type of each polyline's first sample
    assert rg.offsets.tolist() == [0, 2, 4, 5]
    assert rg.xy[:, 0].tolist() == [1.0, 5.0, 0.0, 2.0, 3.0]
    assert rg.xy.dtype == np.float32 and rg.ids.dtype == np.int64


def test_synthetic_scene_shapes(synthetic_raw: bytes) -> None:
    scene = parse_scene(synthetic_raw)
    f = parse_example(synthetic_raw)
    assert scene.scenario_id == f["scenario/id"][0].decode()
    assert scene.agents.valid.dtype == bool and scene.agents.valid.shape == (128, 91)
    assert scene.agents.velocity.shape == (128, 91, 2)
    assert scene.traffic_lights.xy.shape == (91, 16, 2)
    valid = f["roadgraph_samples/valid"][:, 0] > 0
    assert len(scene.roadgraph) == len(np.unique(f["roadgraph_samples/id"][valid, 0]))
    assert np.all(np.diff(scene.roadgraph.ids) > 0)
    # Synthetic maps store polylines out of id order, so the sort is exercised.
    ids_in_sample_order = f["roadgraph_samples/id"][valid, 0]
    assert not np.all(np.diff(ids_in_sample_order) >= 0)


# --------------------------------------------------------------------------- versions


def test_version_detection() -> None:
    assert detect_version(20000) == "1.1"
    assert detect_version(30000) == "1.2"
    assert detect_version(25000) is None
    raw = make_example(4, version="1.2")
    f = parse_example(raw)
    assert f["roadgraph_samples/xyz"].shape == (30000, 3)
    assert f["roadgraph_samples/valid"].shape == (30000, 1)
    assert parse_example(raw, version="v1.2")["roadgraph_samples/id"].shape == (30000, 1)
    with pytest.raises(FeatureLengthError, match=r"roadgraph_samples/xyz.*90000.*60000"):
        parse_example(raw, version="1.1")
    with pytest.raises(
        FeatureLengthError, match=r"xyz.*fits WOMD v1\.1, not v1\.2: check --womd-version"
    ):
        parse_example(make_example(4), version="1.2")
    with pytest.raises(ValueError, match="unknown WOMD version"):
        parse_example(raw, version="0.9")


# --------------------------------------------------------------------------- errors


def _located(err: RecordError, index: int = 7) -> None:
    assert err.source == SRC and err.index == index
    assert SRC in str(err) and f"record {index}" in str(err)


@pytest.mark.parametrize("raw", [b"\xff\xff\xff", b"\x0a\x05abc", b"not a protobuf at all"])
def test_not_an_example(raw: bytes) -> None:
    with pytest.raises(NotAnExampleError, match=r"not a tf\.Example") as info:
        parse_scene(raw, source=SRC, index=7)
    _located(info.value)


def test_empty_or_foreign_message() -> None:
    # Parses as protobuf but holds no features: not a WOMD tf.Example.
    for raw in (b"", b"\x2a\x03abc"):
        with pytest.raises(NotAnExampleError, match="no features") as info:
            parse_example(raw, source=SRC, index=7)
        _located(info.value)


def test_not_an_example_inside_a_shard(tmp_path: Path) -> None:
    path = write_records(
        tmp_path / "s.tfrecord", [make_example(1), b"\x08\x96\xff", make_example(2)]
    )
    results = []
    for index, raw in iter_records(path):
        try:
            results.append(parse_scene(raw, source=path, index=index).scenario_id)
        except NotAnExampleError as err:
            assert err.source == path and err.index == 1
            assert f"{path} record 1" in str(err)
            results.append(None)
    assert results[1] is None and None not in (results[0], results[2])


@pytest.mark.parametrize(
    "name",
    ["state/current/x", "roadgraph_samples/xyz", "scenario/id", "traffic_light_state/future/id"],
)
def test_missing_feature(name: str) -> None:
    raw = make_example(6, drop=[name])
    with pytest.raises(MissingFeatureError) as info:
        parse_scene(raw, source=SRC, index=7)
    assert info.value.feature == name
    assert f"missing feature {name}" in str(info.value)
    _located(info.value)


def test_wrong_length() -> None:
    raw = make_example(6, overrides={"state/past/y": np.zeros(127 * 10, np.float32)})
    with pytest.raises(FeatureLengthError) as info:
        parse_scene(raw, source=SRC, index=7)
    message = str(info.value)
    assert "state/past/y" in message and "1270" in message and "1280" in message
    assert info.value.feature == "state/past/y"
    _located(info.value)


def test_unknown_roadgraph_size() -> None:
    features = make_features(6)
    n = 25000
    overrides = {
        "roadgraph_samples/xyz": np.zeros((n, 3), np.float32),
        "roadgraph_samples/dir": np.zeros((n, 3), np.float32),
        "roadgraph_samples/id": np.zeros((n, 1), np.int64),
        "roadgraph_samples/type": np.zeros((n, 1), np.int64),
        "roadgraph_samples/valid": np.zeros((n, 1), np.int64),
    }
    raw = make_example(6, overrides={**features, **overrides})
    with pytest.raises(FeatureLengthError, match=r"roadgraph_samples/xyz has 75000 values") as info:
        parse_example(raw, source=SRC, index=7)
    _located(info.value)


def test_wrong_kind() -> None:
    raw = make_example(6, overrides={"state/id": np.arange(128, dtype=np.int64)})
    with pytest.raises(
        FeatureKindError, match=r"state/id holds int64 values, expected float"
    ) as info:
        parse_example(raw, source=SRC, index=7)
    _located(info.value)


def _valid_agent_slot(features: dict[str, np.ndarray]) -> int:
    return int(np.flatnonzero(features["state/current/valid"][:, 0])[0])


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_nonfinite_valid_agent_x(value: float) -> None:
    features = make_features(8)
    slot = _valid_agent_slot(features)
    x = features["state/current/x"].copy()
    x[slot, 0] = value
    raw = make_example(8, overrides={"state/current/x": x})
    parse_example(raw)  # a structurally fine record: parsing alone does not judge values
    with pytest.raises(FeatureValueError) as info:
        parse_scene(raw, source=SRC, index=7)
    assert info.value.feature == "state/current/x"
    assert f"slot {slot}" in str(info.value)
    _located(info.value)


def test_nonfinite_in_future_names_future_feature() -> None:
    features = make_features(8)
    valid = features["state/future/valid"]
    slot, step = (int(v) for v in np.argwhere(valid > 0)[0])
    y = features["state/future/y"].copy()
    y[slot, step] = np.nan
    with pytest.raises(
        FeatureValueError, match=f"state/future/y at agent slot {slot}, step {step}"
    ):
        parse_scene(make_example(8, overrides={"state/future/y": y}), source=SRC, index=7)


def test_nan_where_it_does_not_matter_is_accepted() -> None:
    features = make_features(8)
    x = features["state/past/x"].copy()
    invalid = features["state/past/valid"] == 0
    assert invalid.any()
    x[invalid] = np.nan  # padding of invalid states
    z = features["state/current/z"].copy()
    z[:] = np.nan  # z is not part of the scene
    rg_xyz = features["roadgraph_samples/xyz"].copy()
    rg_invalid = features["roadgraph_samples/valid"][:, 0] == 0
    assert rg_invalid.any()
    rg_xyz[rg_invalid] = np.nan
    raw = make_example(
        8,
        overrides={"state/past/x": x, "state/current/z": z, "roadgraph_samples/xyz": rg_xyz},
    )
    scene = parse_scene(raw)
    assert np.isnan(scene.agents.xy[:, :10, 0][invalid]).all()
    assert np.isfinite(scene.roadgraph.xy).all()


def test_nonfinite_valid_roadgraph_point() -> None:
    features = make_features(8)
    xyz = features["roadgraph_samples/xyz"].copy()
    sample = int(np.flatnonzero(features["roadgraph_samples/valid"][:, 0])[17])
    xyz[sample, 1] = np.inf
    raw = make_example(8, overrides={"roadgraph_samples/xyz": xyz})
    with pytest.raises(
        FeatureValueError, match=f"roadgraph_samples/xyz at sample {sample}"
    ) as info:
        parse_scene(raw, source=SRC, index=7)
    assert info.value.feature == "roadgraph_samples/xyz"
    _located(info.value)


def test_nonfinite_id_of_valid_agent() -> None:
    features = make_features(8)
    ids = features["state/id"].copy()
    ids[_valid_agent_slot(features)] = np.nan
    with pytest.raises(FeatureValueError, match="state/id"):
        parse_scene(make_example(8, overrides={"state/id": ids}), source=SRC, index=7)


def test_empty_roadgraph_is_not_an_error() -> None:
    scene = parse_scene(make_example(12, empty_roadgraph=True))
    assert len(scene.roadgraph) == 0
    assert scene.roadgraph.offsets.tolist() == [0]
    assert scene.roadgraph.xy.shape == (0, 2)
    assert scene.traffic_lights.state.shape == (91, 16)
    assert not scene.traffic_lights.valid.any()
    # All -1, the valid flag included (as on WOMD test records).
    features = make_features(12)
    minus_one = {
        name: np.full_like(features[name], -1)
        for name in features
        if name.startswith("roadgraph_samples/")
    }
    scene = parse_scene(make_example(12, overrides=minus_one))
    assert len(scene.roadgraph) == 0 and scene.roadgraph.xy.shape == (0, 2)
    assert len(scene.agents) == 128


def test_no_track_to_predict_is_not_an_error() -> None:
    scene = parse_scene(make_example(13, n_tracks_to_predict=0))
    assert not scene.agents.tracks_to_predict.any()


def test_error_relocation_keeps_class_and_feature() -> None:
    with pytest.raises(MissingFeatureError) as info:
        parse_example(make_example(6, drop=["state/type"]))
    err = info.value
    assert err.source is None and err.index is None
    moved = err.at(SRC, 7)
    assert type(moved) is MissingFeatureError and moved.feature == "state/type"
    _located(moved)


def test_scene_from_features_accepts_parsed_dict(synthetic_raw: bytes) -> None:
    features = parse_example(synthetic_raw)
    scene = scene_from_features(features, source=SRC, index=7)
    assert scene.scenario_id == parse_scene(synthetic_raw).scenario_id
    bad = dict(features)
    bad["state/current/length"] = features["state/current/length"].copy()
    bad["state/current/length"][_valid_agent_slot(features), 0] = np.nan
    with pytest.raises(FeatureValueError, match="state/current/length") as info:
        scene_from_features(bad, source=SRC, index=7)
    _located(info.value)


# --------------------------------------------------------------------------- decoders


def _varint(n: int) -> bytes:
    out = bytearray()
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _read_varint(buf: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if byte < 0x80:
            return result, pos
        shift += 7


def _len_field(tag: int, payload: bytes) -> bytes:
    return bytes([tag]) + _varint(len(payload)) + payload


def _entry(key: str, feature: bytes) -> bytes:
    """One Features map entry, wire-encoded by hand."""
    return _len_field(0x0A, _len_field(0x0A, key.encode()) + _len_field(0x12, feature))


def _example(entries: list[bytes]) -> bytes:
    return _len_field(0x0A, b"".join(entries))


@pytest.mark.real
def test_decoders_agree_on_real_record(real_record: Path) -> None:
    raw = _real_raw(real_record)
    _assert_same(parse_example(raw), parse_example(raw, decoder="protobuf"))


def test_decoders_agree_on_synthetic() -> None:
    raws = [
        make_example(21),
        make_example(22, version="1.2"),
        make_example(23, empty_roadgraph=True),
    ]
    for raw in raws:
        _assert_same(parse_example(raw), parse_example(raw, decoder="protobuf"))
    with pytest.raises(ValueError, match="decoder"):
        parse_example(raws[0], decoder="fast")


def test_merged_and_unpacked_records_fall_back_to_protobuf() -> None:
    # Concatenated Examples merge their feature maps (protobuf semantics), and lists
    # may be unpacked: neither is the canonical layout, both must parse the same.
    features = make_features(24)
    names = sorted(n for n in features if n != "state/id")
    half = len(names) // 2
    unpacked = b"".join(b"\x0d" + np.float32(v).tobytes() for v in features["state/id"])
    raw = (
        encode_example({n: features[n] for n in names[:half]})
        + encode_example({n: features[n] for n in names[half:]})
        + _example([_entry("state/id", _len_field(0x12, unpacked))])
    )
    _assert_same(parse_example(raw), parse_example(make_example(24)))


def test_duplicate_key_last_wins_in_both_decoders() -> None:
    raw = encode_example(make_features(25))
    # Re-wrap the single Features message with one more entry for state/current/x.
    length, start = _read_varint(raw, 1)
    assert start + length == len(raw)
    new_x = np.arange(128, dtype=np.float32)
    extra = _entry("state/current/x", _len_field(0x12, _len_field(0x0A, new_x.tobytes())))
    duplicated = _len_field(0x0A, raw[start:] + extra)
    for decoder in ("auto", "protobuf"):
        parsed = parse_example(duplicated, decoder=decoder)
        np.testing.assert_array_equal(parsed["state/current/x"][:, 0], new_x)


@pytest.mark.parametrize("decoder", ["auto", "protobuf"])
def test_malformed_int_list_is_not_an_example(decoder: str) -> None:
    # 127 one-byte varints and an 11-byte one (longer than any varint may be): the
    # value count looks right, the bytes are not a valid Int64List.
    features = make_features(26)
    rest = encode_example({n: v for n, v in features.items() if n != "state/is_sdc"})
    _, start = _read_varint(rest, 1)
    bad_list = _len_field(0x0A, b"\x01" * 127 + b"\xff" * 10 + b"\x01")
    raw = _len_field(0x0A, rest[start:] + _entry("state/is_sdc", _len_field(0x1A, bad_list)))
    with pytest.raises(NotAnExampleError) as info:
        parse_example(raw, source=SRC, index=7, decoder=decoder)
    _located(info.value)


def test_names_limits_conversion_not_validation() -> None:
    raw = make_example(27)
    got = parse_example(raw, names={"state/id", "scenario/id"})
    assert sorted(got) == ["scenario/id", "state/id"]
    np.testing.assert_array_equal(got["state/id"], parse_example(raw)["state/id"])
    short = make_example(27, overrides={"state/future/speed": np.zeros(5, np.float32)})
    with pytest.raises(FeatureLengthError, match="state/future/speed"):
        parse_example(short, names={"state/id"})
