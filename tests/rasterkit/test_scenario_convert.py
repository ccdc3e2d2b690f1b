"""Scenario shards through ``rasterkit convert`` (issue #11): the real Scenario
records end to end, the synthetic scenes written both ways, per-shard format
detection and ``--input-format``, bad input, the shard loader.

Expected values come from outside the conversion: the proto itself (read with
protobuf's message API) for the real records; the tf.Example path for the synthetic
scenes (the same scenes written by :func:`~rasterkit.womd.write_shard`, and as
Waymo's converter lays them out, :func:`~rasterkit.womd.converted_features`).
"""

from __future__ import annotations

import hashlib
import math
import os
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner, Result

from rasterkit.store import open_store
from rasterkit.store.format import committed_parts
from rasterkit.store.location import Location
from rasterkit.womd import (
    corrupt_shard,
    encode_example,
    iter_records,
    make_example,
    make_scenario,
    parse_example,
    write_records,
    write_scenario_shard,
    write_shard,
)
from rasterkit.womd.scenario_pb import Scenario
from rasterkit.womd.synthetic_scenario import converted_features
from rasterkit_cli.rasterkit import main as cli

SHARED_WOMD = Path(__file__).resolve().parents[2].parent / "shared" / "womd"
PRESETS = ("motioncnn", "motioncnn-reference")
#: Fields that name a sample's slot in its scene: the converter orders agent slots its
#: own way, so the same scene written as a tf.Example by write_shard has other slots.
SLOT_FIELDS = ("agent_slot", "index", "global_scene_index", "part")

# --------------------------------------------------------------------------- helpers


def _real(env: str, name: str) -> Path:
    value = os.environ.get(env)
    path = Path(value) if value else SHARED_WOMD / name
    if not path.is_file():
        pytest.skip(f"real WOMD Scenario record not found: set {env} or place it at {path}")
    return path


@pytest.fixture(scope="module")
def one_scenario() -> Path:
    """Scenario 637f20cafde22ff8: 3 tracks to predict."""
    return _real("RASTERKIT_WOMD_SCENARIO", "motion_data_one_scenario.tfrecord")


@pytest.fixture(scope="module")
def big_scenario() -> Path:
    """Scenario ee519cf571686d19: 257 tracks, 4 to predict."""
    return _real("RASTERKIT_WOMD_SCENARIO_INPUT", "womd_scenario_input.tfrecord")


@pytest.fixture(scope="module")
def both_ways(tmp_path_factory: pytest.TempPathFactory) -> dict[str, str]:
    """The same 3 synthetic scenes as tf.Example records (``write_shard``), as Scenario
    records (``write_scenario_shard``, same seed) and as the tf.Example Waymo's
    converter makes of those Scenarios (``converted``)."""
    root = tmp_path_factory.mktemp("both-ways")
    example = write_shard(root / "example.tfrecord", 3, seed=11)
    scenario = write_scenario_shard(root / "scenario.tfrecord", 3, seed=11)
    converted = root / "converted.tfrecord"
    records = [
        encode_example(converted_features(parse_example(r))) for _, r in iter_records(example)
    ]
    write_records(converted, records)
    return {"example": example, "scenario": scenario, "converted": str(converted)}


def _convert(*args: str, ok: bool = True) -> Result:
    """``rasterkit convert ARGS -j 1 -q``; asserts its exit status (0 if ``ok``, else 1)."""
    result = CliRunner().invoke(cli, ["convert", *args, "-j", "1", "-q"])
    assert result.exit_code == (0 if ok else 1), result.output
    return result


def _committed(out: Path) -> list[str]:
    return sorted(p.name for p in committed_parts(Location(str(out))))


def _samples(path: Path) -> dict[tuple[str, int], dict[str, np.ndarray]]:
    """Every sample of a store by (scenario id, object id), its slot fields left out."""
    store = open_store(str(path))
    batch = store.get_batch(range(len(store)))
    keys = zip(batch["scenario_id"].tolist(), batch["object_id"].tolist(), strict=True)
    return {
        key: {k: v[i] for k, v in batch.items() if k not in SLOT_FIELDS}
        for i, key in enumerate(keys)
    }


def _scenes(path: Path) -> list[dict[str, np.ndarray]]:
    """Every scene of a store, its agent rows in object id order."""
    store = open_store(str(path))
    out = []
    for s in range(store.n_scenes):
        scene = store.get_scene(s)
        order = np.argsort(scene["gt_object_id"], kind="stable")
        out.append({k: np.asarray(v)[order] for k, v in scene.items() if k.startswith("gt_")})
        out[-1]["scenario_id"] = scene["scenario_id"]
    return out


def _data_files(path: Path) -> dict[str, str]:
    """sha256 of every data file of a store (the metadata names its inputs)."""
    return {
        f.relative_to(path).as_posix(): hashlib.sha256(f.read_bytes()).hexdigest()
        for f in sorted(path.rglob("*"))
        if f.is_file() and f.name != "zarr.json"
    }


def _scenario(seed: int, sid: str) -> Scenario:
    return Scenario.FromString(make_scenario(seed, scenario_id=sid))


def _shard(path: Path, records: list[bytes]) -> str:
    write_records(path, records)
    return str(path)


# --------------------------------------------------------------------------- real records


@pytest.mark.real
@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("which", ["one_scenario", "big_scenario"])
def test_real_scenario_converts_end_to_end(
    which: str, preset: str, request: pytest.FixtureRequest, tmp_path: Path
) -> None:
    """Each target of the proto's tracks_to_predict is one sample, by track id, with
    the proto's scenario id; the store records the format and the conversion rules."""
    shard = request.getfixturevalue(which)
    proto = Scenario.FromString(next(iter_records(shard))[1])
    ttp = sorted(proto.tracks[t.track_index].id for t in proto.tracks_to_predict)
    out = tmp_path / "s.zarr"
    _convert(str(shard), str(out), "--preset", preset)
    store = open_store(str(out))
    batch = store.get_batch(range(len(store)))
    assert len(ttp) == {"one_scenario": 3, "big_scenario": 4}[which]
    assert batch["object_id"].tolist() == ttp
    assert set(batch["scenario_id"].tolist()) == {proto.scenario_id}
    by_id = {t.id: t for t in proto.tracks}
    for i, object_id in enumerate(ttp):
        state = by_id[object_id].states[10]
        assert batch["agent_type"][i] == by_id[object_id].object_type
        assert batch["current_xy"][i].tolist() == pytest.approx([state.center_x, state.center_y])
        assert math.isclose(batch["yaw"][i], state.heading, abs_tol=1e-6)
    (source,) = store.attrs["sources"]
    assert source["format"] == "scenario" and source["womd_version"] == "1.2"
    assert "input_format" not in store.attrs["options"]
    png = tmp_path / "0.png"
    result = CliRunner().invoke(cli, ["show", str(out), str(len(ttp) - 1), "-o", str(png)])
    assert result.exit_code == 0 and png.stat().st_size > 0, result.output


# --------------------------------------------------------------------------- both ways


@pytest.mark.parametrize("preset", PRESETS)
def test_synthetic_scenes_both_ways_give_the_same_store(
    both_ways: dict[str, str], preset: str, tmp_path: Path
) -> None:
    """Read with the rules of the synthetic scenes' version (v1.1: map points as they
    are), the Scenario shard gives the samples, rasters and scenes of the tf.Example
    shard (up to the converter's slot order), and byte for byte the store of the
    tf.Example the converter makes of it."""
    stores = {name: tmp_path / f"{name}.zarr" for name in both_ways}
    for name, shard in both_ways.items():
        version = ["--womd-version", "1.1"] if name == "scenario" else []
        _convert(shard, str(stores[name]), "--preset", preset, *version)
    want, got = _samples(stores["example"]), _samples(stores["scenario"])
    assert sorted(want) == sorted(got) and len(want) > 10
    for key, fields in want.items():
        for name, value in fields.items():
            np.testing.assert_array_equal(got[key][name], value, err_msg=f"{key} {name}")
    for a, b in zip(_scenes(stores["example"]), _scenes(stores["scenario"]), strict=True):
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    assert _data_files(stores["converted"]) == _data_files(stores["scenario"])
    tf_source, sc_source = (
        open_store(str(stores[n])).attrs["sources"][0] for n in ("example", "scenario")
    )
    assert sc_source.pop("format") == "scenario" and sc_source.pop("womd_version") == "1.1"
    assert {k: v for k, v in tf_source.items() if k not in ("path", "size")} == {
        k: v for k, v in sc_source.items() if k not in ("path", "size")
    }


def test_default_conversion_resamples_only_the_map(
    both_ways: dict[str, str], tmp_path: Path
) -> None:
    """With the default rules (v1.2: polylines re-sampled every metre) the agents, and
    so every field and every agent channel, are the tf.Example's; the map channels
    are drawn from the re-sampled lines."""
    _convert(both_ways["example"], str(tmp_path / "a.zarr"))
    _convert(both_ways["scenario"], str(tmp_path / "b.zarr"))
    want, got = _samples(tmp_path / "a.zarr"), _samples(tmp_path / "b.zarr")
    assert sorted(want) == sorted(got)
    map_channels = 3  # map_lanes, map_boundaries, map_control (the default preset)
    for key, fields in want.items():
        for name, value in fields.items():
            if name == "raster":
                np.testing.assert_array_equal(got[key][name][map_channels:], value[map_channels:])
            else:
                np.testing.assert_array_equal(got[key][name], value, err_msg=name)
    assert open_store(str(tmp_path / "b.zarr")).attrs["sources"][0]["womd_version"] == "1.2"


# --------------------------------------------------------------------------- formats


def test_each_shard_of_a_mixed_list_is_detected(both_ways: dict[str, str], tmp_path: Path) -> None:
    out = tmp_path / "mixed.zarr"
    inputs = [both_ways["example"], both_ways["scenario"], both_ways["converted"]]
    _convert(*inputs, str(out))
    store = open_store(str(out))
    sources = {Path(s["path"]).stem: s for s in store.attrs["sources"]}  # in path order
    assert {k: s.get("format") for k, s in sources.items()} == {
        "example": None,
        "scenario": "scenario",
        "converted": None,
    }
    assert sources["scenario"]["womd_version"] == "1.2"
    assert "womd_version" not in sources["example"]
    sources = store.attrs["sources"]
    assert len({s["samples"] for s in sources}) == 1 and len(store.parts) == 3
    assert "input_format" not in store.attrs["options"]


def test_input_format_forces_the_format(both_ways: dict[str, str], tmp_path: Path) -> None:
    out = tmp_path / "forced.zarr"
    _convert(both_ways["scenario"], str(out), "--input-format", "scenario")
    store = open_store(str(out))
    assert store.attrs["options"]["input_format"] == "scenario"
    assert store.attrs["sources"][0]["format"] == "scenario"
    out = tmp_path / "forced-tf.zarr"
    _convert(both_ways["example"], str(out), "--input-format", "tf_example")
    store = open_store(str(out))
    assert store.attrs["options"]["input_format"] == "tf_example"
    assert "format" not in store.attrs["sources"][0]


@pytest.mark.parametrize(
    ("shard", "given", "actual"),
    [("scenario", "tf_example", "Scenario"), ("example", "scenario", "tf.Example")],
)
def test_a_shard_given_the_other_format_is_a_clear_error(
    both_ways: dict[str, str], shard: str, given: str, actual: str, tmp_path: Path
) -> None:
    out = tmp_path / "wrong.zarr"
    result = _convert(both_ways[shard], str(out), "--input-format", given, ok=False)
    message = " ".join(result.output.split())
    assert f"{both_ways[shard]} record 0: record is a {actual}" in message
    assert f"(--input-format {given} was given)" in message and "or auto" in message
    assert _committed(out) == []
    skipped = _convert(both_ways[shard], str(out), "--overwrite", "--input-format", given,
                       "--skip-bad-records")  # fmt: skip
    assert len(open_store(str(out))) == 0
    assert open_store(str(out)).attrs["sources"][0]["skipped"] == {
        "bad record (FormatMismatchError)": 3
    }, skipped.output


def test_a_record_of_the_other_format_in_a_shard_is_a_bad_record(tmp_path: Path) -> None:
    """The shard's format is its first decidable record's: a garbage first record is
    a bad record, the next one decides, and a tf.Example among Scenarios is bad."""
    records = [b"\xff" * 12, make_scenario(1, scenario_id="s1"), make_example(2), make_scenario(3)]
    shard = _shard(tmp_path / "mixed.tfrecord", records)
    result = _convert(shard, str(tmp_path / "a.zarr"), ok=False)
    assert f"{shard} record 0: record is neither a tf.Example nor a Scenario" in result.output
    result = _convert(shard, str(tmp_path / "b.zarr"), "--skip-bad-records")
    (source,) = open_store(str(tmp_path / "b.zarr")).attrs["sources"]
    assert source["format"] == "scenario"
    assert source["skipped"] == {
        "bad record (FormatMismatchError)": 1,
        "bad record (UnknownFormatError)": 1,
    }
    ids = set(open_store(str(tmp_path / "b.zarr")).get_batch(range(2))["scenario_id"].tolist())
    assert "s1" in ids
    shard = _shard(tmp_path / "two.tfrecord", records[1:3])
    result = _convert(shard, str(tmp_path / "c.zarr"), ok=False)
    message = " ".join(result.output.split())
    assert f"{shard} record 1: record is a tf.Example, but this shard holds Scenario" in message
    assert "(detected on record 0)" in message


# --------------------------------------------------------------------------- bad input


def _no_tracks(s: Scenario) -> None:
    del s.tracks[:]


def _no_map(s: Scenario) -> None:
    del s.map_features[:]


def _short_track(s: Scenario) -> None:
    del s.tracks[3].states[-1]


def _target_state(s: Scenario) -> object:
    return s.tracks[s.tracks_to_predict[0].track_index].states[10]


def _nan_x(s: Scenario) -> None:
    _target_state(s).center_x = math.nan  # type: ignore[attr-defined]


def _inf_velocity(s: Scenario) -> None:
    _target_state(s).velocity_y = math.inf  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("damage", "error", "words"),
    [
        (_no_tracks, "MissingFieldError", "missing field tracks"),
        (_no_map, "MissingFieldError", "missing field map_features"),
        (_short_track, "FieldLengthError", "tracks[3].states"),
        (_nan_x, "FieldValueError", "center_x"),
        (_inf_velocity, "FieldValueError", "velocity_y"),
    ],
)
def test_bad_scenario_records_fail_or_are_skipped(
    damage, error: str, words: str, tmp_path: Path
) -> None:
    bad = _scenario(2, "bad")
    damage(bad)
    records = [make_scenario(1, scenario_id="a"), bad.SerializeToString(), make_scenario(3)]
    shard = _shard(tmp_path / "bad.tfrecord", records)
    out = tmp_path / "a.zarr"
    result = _convert(shard, str(out), ok=False)
    assert f"{shard} record 1: " in result.output and words in result.output
    assert _committed(out) == []  # nothing half-written
    _convert(shard, str(out), "--overwrite", "--skip-bad-records")
    store = open_store(str(out))
    (source,) = store.attrs["sources"]
    assert source["skipped"] == {f"bad record ({error})": 1} and source["records"] == 3
    assert "bad" not in set(store.get_batch(range(len(store)))["scenario_id"].tolist())


def test_a_record_that_is_not_a_scenario(tmp_path: Path) -> None:
    shard = _shard(tmp_path / "x.tfrecord", [make_scenario(1), b"\x08\x01\x10\x02"])
    result = _convert(shard, str(tmp_path / "a.zarr"), ok=False)
    assert f"{shard} record 1: " in result.output and "Scenario" in result.output


@pytest.mark.parametrize("mode", ["payload", "header", "truncate_header", "truncate_payload"])
def test_broken_framing_fails_the_shard_even_when_skipping(
    both_ways: dict[str, str], mode: str, tmp_path: Path
) -> None:
    bad = corrupt_shard(both_ways["scenario"], tmp_path / "bad.tfrecord", mode, record=1)
    out = tmp_path / "a.zarr"
    result = _convert(both_ways["scenario"], bad, str(out), "--skip-bad-records", ok=False)
    assert f"{bad} record 1" in result.output
    assert _committed(out) == ["00000"]  # the good shard only


# --------------------------------------------------------------------------- the loader


def test_shard_loader_reads_scenario_shards(both_ways: dict[str, str], tmp_path: Path) -> None:
    """The shard-reading loader holds each shard to its format as the conversion does,
    and gives the converted store's samples."""
    from rasterkit.convert import ConvertOptions
    from rasterkit.presets import get_preset
    from rasterkit.shard_samples import open_shards

    out = tmp_path / "s.zarr"
    _convert(both_ways["scenario"], str(out))
    options = ConvertOptions(spec=get_preset("motioncnn"))
    shards = open_shards([both_ways["scenario"]], options, cache_dir=tmp_path / "cache")
    store = open_store(str(out))
    assert len(shards) == len(store) > 0
    for name, value in store.sample_fields.items():
        np.testing.assert_array_equal(shards.sample_fields[name], value, err_msg=name)
    np.testing.assert_array_equal(shards.get_raster(1), store.get_raster(1))
    wrong = ConvertOptions(spec=get_preset("motioncnn"), input_format="tf_example")
    with pytest.raises(Exception, match="--input-format tf_example was given"):
        open_shards([both_ways["scenario"]], wrong, cache_dir=tmp_path / "cache")
