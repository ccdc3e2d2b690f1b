"""The synthetic WOMD writer: schema identical to real records, realistic content."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rasterkit.scene import AGENT_TYPE_NAMES, ROADGRAPH_TYPE_NAMES
from rasterkit.womd.example_pb import Example
from rasterkit.womd.synthetic import (
    encode_example,
    make_example,
    make_features,
    write_example_dataset,
    write_shard,
)
from rasterkit.womd.tf_example import parse_example, parse_scene
from rasterkit.womd.tfrecord import iter_records, resolve_inputs

SEEDS = (0, 1, 2, 3)


def _schema(raw: bytes) -> dict[str, tuple[str, int]]:
    """{key: (kind, number of values)} of a serialized tf.Example."""
    fmap = Example.FromString(raw).features.feature
    out = {}
    for name in fmap:
        kind = fmap[name].WhichOneof("kind")
        out[name] = (kind, len(getattr(fmap[name], kind).value))
    return out


@pytest.fixture(scope="module")
def scenes() -> list:
    return [parse_scene(make_example(seed)) for seed in SEEDS]


@pytest.mark.real
def test_same_schema_as_real_record(real_record: Path) -> None:
    real = _schema(next(iter_records(real_record))[1])
    for seed in SEEDS[:2]:
        assert _schema(make_example(seed)) == real


def test_version_1_2_schema() -> None:
    v11, v12 = _schema(make_example(0)), _schema(make_example(0, version="1.2"))
    assert v11.keys() == v12.keys()
    for name in v11:
        if name.startswith("roadgraph_samples/"):
            assert v12[name][1] == v11[name][1] * 3 // 2
        else:
            assert v12[name] == v11[name]


def test_deterministic() -> None:
    assert make_example(7) == make_example(7)
    assert make_example(7) != make_example(8)
    rng_a, rng_b = np.random.default_rng(3), np.random.default_rng(3)
    assert make_example(rng_a) == make_example(rng_b)


def test_encode_roundtrip() -> None:
    features = make_features(4)
    assert encode_example(features) == make_example(4)
    parsed = parse_example(encode_example(features))
    assert parsed.keys() == features.keys()
    for name in features:
        np.testing.assert_array_equal(parsed[name], features[name], err_msg=name)


def test_shard_and_dataset(tmp_path: Path) -> None:
    a = write_shard(tmp_path / "a.tfrecord", 4, seed=5)
    b = write_shard(tmp_path / "b.tfrecord", 4, seed=5)
    assert Path(a).read_bytes() == Path(b).read_bytes()
    ids = [parse_scene(raw).scenario_id for _, raw in iter_records(a)]
    assert len(ids) == 4 == len(set(ids))

    paths = write_example_dataset(tmp_path / "ds", n_shards=3, scenarios_per_shard=2, seed=1)
    assert [Path(p).name for p in paths] == [
        f"training.tfrecord-{k:05d}-of-00003" for k in range(3)
    ]
    assert resolve_inputs([str(tmp_path / "ds")]) == [str(Path(p).resolve()) for p in paths]
    all_ids = [parse_scene(raw).scenario_id for p in paths for _, raw in iter_records(p)]
    assert len(all_ids) == 6 == len(set(all_ids))
    assert all(len(s) == 16 and int(s, 16) >= 0 for s in all_ids)


def test_agents_are_realistic(scenes) -> None:
    for scene in scenes:
        a = scene.agents
        used = a.valid.any(axis=1)
        assert 60 <= int(used.sum()) <= 100
        assert set(a.type[used].tolist()) <= {1, 2, 3}
        assert AGENT_TYPE_NAMES[int(a.type[a.is_sdc][0])] == "vehicle"
        assert len(set(a.id[used].tolist())) == int(used.sum())
        (sdc,) = np.flatnonzero(a.is_sdc)
        assert a.valid[sdc].all()
        # Padding slots are -1 and never valid.
        assert (a.id[~used] == -1).all() and (a.xy[~used] == -1).all()
        # Tracks to predict: 1..8, valid history + current, and a future.
        ttp = np.flatnonzero(a.tracks_to_predict)
        assert 1 <= ttp.size <= 8
        assert a.valid[ttp, :11].all()
        assert (a.valid[ttp, 11:].sum(axis=1) > 0).all()
        assert set(np.flatnonzero(a.objects_of_interest)) <= set(ttp)
        # Not everything fully valid: partial tracks and gaps exist.
        full = a.valid.all(axis=1)
        assert 0 < int(full.sum()) < int(used.sum())
        starts = a.valid[:, 1:] & ~a.valid[:, :-1]
        assert starts.any()
        # Smooth motion: consecutive valid steps move < 2.5 m (25 m/s) and the
        # stored velocity matches the displacement.
        both = a.valid[:, 1:] & a.valid[:, :-1]
        step = np.diff(a.xy, axis=1)
        assert np.linalg.norm(step, axis=-1)[both].max() < 2.5
        mean_v = (a.velocity[:, 1:] + a.velocity[:, :-1]) / 2 * 0.1
        assert np.abs(step - mean_v)[both].max() < 0.2
        moving = np.linalg.norm(a.velocity[:, 10], axis=-1)[a.valid[:, 10]]
        assert (moving > 1.0).sum() >= 5
        veh = (a.type == 1) & a.valid[:, 10]
        assert ((a.length[veh, 10] > 3.5) & (a.width[veh, 10] > 1.5)).all()


def test_roadgraph_is_realistic(scenes) -> None:
    seen_types: set[int] = set()
    for scene in scenes:
        rg = scene.roadgraph
        assert len(rg) >= 40 and 5000 <= rg.xy.shape[0] <= 20000
        assert set(rg.types.tolist()) <= set(ROADGRAPH_TYPE_NAMES)
        seen_types |= set(rg.types.tolist())
        # Samples every ~0.5 m along each polyline (the last step may be shorter).
        for k in range(len(rg)):
            pts = rg.xy[rg.offsets[k] : rg.offsets[k + 1]]
            if rg.types[k] == 17:
                assert pts.shape[0] == 1  # a stop sign is a single point
            elif pts.shape[0] > 2:
                gaps = np.linalg.norm(np.diff(pts[:-1], axis=0), axis=1)
                assert gaps.max() < 0.51  # chords; shorter only across polygon corners
                assert abs(float(np.median(gaps)) - 0.5) < 0.01
            if rg.types[k] == 18:
                np.testing.assert_allclose(pts[0], pts[-1], atol=1e-3)  # closed polygon
    assert {2, 15, 18, 17} <= seen_types  # lanes, road edges, crosswalks, a stop sign
    assert seen_types & {6, 7} and seen_types & {9, 10, 11, 12, 13, 16}


def test_padding_and_traffic_lights(scenes) -> None:
    f = parse_example(make_example(SEEDS[0]))
    valid = f["roadgraph_samples/valid"][:, 0] == 1
    assert 0 < valid.sum() < valid.size
    assert (f["roadgraph_samples/xyz"][~valid] == -1).all()
    assert (f["roadgraph_samples/id"][~valid] == -1).all()
    with_lights = 0
    for scene in scenes:
        tl = scene.traffic_lights
        lanes = set(scene.roadgraph.ids[np.isin(scene.roadgraph.types, [1, 2, 3])].tolist())
        assert set(tl.lane_id[tl.valid].tolist()) <= lanes
        assert set(tl.state[tl.valid].tolist()) <= set(range(9))
        assert (tl.state[~tl.valid] == -1).all() and (tl.lane_id[~tl.valid] == -1).all()
        if tl.valid.any():
            with_lights += 1
            changes = np.diff(tl.state, axis=0)[tl.valid[1:] & tl.valid[:-1]]
            assert (changes != 0).any() or len(set(tl.state[tl.valid].tolist())) == 1
    assert with_lights >= 2


def test_empty_roadgraph_option() -> None:
    f = parse_example(make_example(3, empty_roadgraph=True))
    assert (f["roadgraph_samples/valid"] == 0).all()
    assert (f["roadgraph_samples/xyz"] == -1).all()
    assert f["roadgraph_samples/xyz"].shape == (20000, 3)


def test_options_are_checked() -> None:
    with pytest.raises(ValueError, match="n_agents"):
        make_features(0, n_agents=129)
    with pytest.raises(ValueError, match="n_tracks_to_predict"):
        make_features(0, n_tracks_to_predict=9)
    scene = parse_scene(make_example(0, n_agents=20, n_tracks_to_predict=8))
    assert int(scene.agents.valid.any(axis=1).sum()) == 20
    assert int(scene.agents.tracks_to_predict.sum()) == 8
