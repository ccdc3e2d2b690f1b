"""Tests of rasterkit.store: layout, atomic commits, resume, validation, fast reads."""

from __future__ import annotations

import itertools
import json
import multiprocessing
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import uuid
import warnings
from pathlib import Path

import fsspec
import numpy as np
import pytest
import zarr
from zarr.codecs import ZstdCodec

import rasterkit
from rasterkit import store as rks
from rasterkit.errors import StoreError
from rasterkit.store import format as rk_format
from rasterkit.store import location as rk_location
from rasterkit.store.format import PART_ARRAYS

#: Most stores here are never finalized; opening one warns (tested in test_store_damage.py).
pytestmark = pytest.mark.filterwarnings("ignore::rasterkit.store.UnfinalizedStoreWarning")

REPO = Path(__file__).resolve().parents[2]


def expected_samples(data: dict) -> list[dict]:
    """The samples a reader must return, in store order (by part name)."""
    out = []
    scene_offset = 0
    for name in sorted(data):
        samples, scenes = data[name]
        for j in range(len(samples["raster"])):
            d = {k: v[j] for k, v in samples.items()}
            d["scenario_id"] = str(scenes["scenario_id"][samples["scene_index"][j]])
            d["part"] = name
            d["global_scene_index"] = scene_offset + int(samples["scene_index"][j])
            out.append(d)
        scene_offset += len(scenes["scenario_id"])
    return out


def assert_sample_equal(got: dict, want: dict) -> None:
    for k, v in want.items():
        assert k in got, k
        g = got[k]
        if isinstance(v, np.ndarray) and v.ndim:
            assert isinstance(g, np.ndarray) and g.dtype == v.dtype and g.shape == v.shape, k
            assert np.array_equal(g, v), k
        else:
            assert g == v, k
            if isinstance(v, np.floating):
                assert np.asarray(g).dtype == v.dtype, k


def shard_files(store_path: Path, part: str) -> list[Path]:
    """The raster shard files of a part, in shard order."""
    base = store_path / "parts" / part / "raster" / "c"
    files = [f for f in base.rglob("*") if f.is_file()]
    return sorted(files, key=lambda f: [int(x) for x in f.relative_to(base).parts])


@pytest.fixture
def three_parts(tiny, tmp_path):
    path = tmp_path / "out.zarr"
    writer = tiny.new_store(path)
    # written out of order; one part empty, one with a partial last shard
    data = tiny.write_parts(
        writer, {"00002": (2 * tiny.SHARD + 3, 4, 2), "00000": (5, 2, 0), "00001": (0, 0, 1)}
    )
    writer.finalize()
    return path, data


# ----------------------------------------------------------------- round trip


def test_round_trip_every_field_exact(tiny, three_parts):
    path, data = three_parts
    store = rks.open_store(path)
    want = expected_samples(data)
    assert len(store) == len(want) == 2 * tiny.SHARD + 8
    for i, w in enumerate(want):
        got = store[i]
        assert got["raster"].dtype == np.uint8 and got["raster"].shape == (tiny.C, tiny.H, tiny.W)
        assert isinstance(got["object_id"], int) and isinstance(got["agent_type"], int)
        assert isinstance(got["scenario_id"], str)
        assert got["index"] == i
        assert_sample_equal(got, w)
    assert store.parts == ["00000", "00001", "00002"]


def test_negative_and_out_of_range_indices(three_parts):
    path, _data = three_parts
    store = rks.open_store(path)
    n = len(store)
    assert np.array_equal(store[-1]["raster"], store[n - 1]["raster"])
    assert store[-n]["object_id"] == store[0]["object_id"]
    with pytest.raises(IndexError):
        store[n]
    with pytest.raises(IndexError):
        store[-n - 1]


def test_parts_ordered_by_name_not_by_write_order(tiny, tmp_path):
    writer = tiny.new_store(tmp_path / "o.zarr")
    data = tiny.write_parts(writer, {"00010": (3, 1, 10), "00002": (4, 1, 2), "00007": (2, 1, 7)})
    store = rks.open_store(writer.url)
    assert store.parts == ["00002", "00007", "00010"]
    ids = [store[i]["object_id"] for i in range(len(store))]
    want = np.concatenate([data[k][0]["object_id"] for k in ("00002", "00007", "00010")])
    assert ids == want.tolist()
    assert [p["name"] for p in store.attrs["parts"]] == ["00002", "00007", "00010"]


def test_sample_fields_match_samples(three_parts):
    path, data = three_parts
    store = rks.open_store(path)
    fields = store.sample_fields
    want = expected_samples(data)
    for k in rks.SCHEMA:
        if rks.SCHEMA[k].level == "sample" and k != "raster":
            assert np.array_equal(fields[k], np.stack([w[k] for w in want])), k
            assert fields[k].dtype == np.dtype(rks.SCHEMA[k].dtype), k
    assert fields["scenario_id"].tolist() == [w["scenario_id"] for w in want]
    assert fields["global_scene_index"].tolist() == [w["global_scene_index"] for w in want]
    assert [store.parts[p] for p in fields["part_index"]] == [w["part"] for w in want]
    # reading after the global cache is built still gives the same samples
    assert_sample_equal(store[3], want[3])


def test_get_batch_equals_stacked_items(tiny, three_parts):
    path, _ = three_parts
    store = rks.open_store(path)
    idx = [len(store) - 1, 0, 7, 7, -2, 12, 3]
    batch = store.get_batch(idx)
    items = [store[i] for i in idx]
    assert batch["raster"].shape == (len(idx), tiny.C, tiny.H, tiny.W)
    assert set(batch) == set(items[0])
    for k in batch:
        assert np.array_equal(batch[k], np.stack([np.asarray(it[k]) for it in items])), k
    empty = store.get_batch([])
    assert empty["raster"].shape == (0, tiny.C, tiny.H, tiny.W)


def test_get_scene(three_parts):
    path, data = three_parts
    store = rks.open_store(path)
    assert store.n_scenes == 6
    samples, scenes = data["00002"]
    for s in range(4):
        for key in ((("00002", s)), 2 + s):  # parts 00000 (2 scenes), 00001 (0) come first
            got = store.get_scene(key)
            assert got["scenario_id"] == scenes["scenario_id"][s]
            for k in ("gt_trajectory", "gt_valid", "gt_object_id", "gt_object_type"):
                assert got[k].dtype == scenes[k].dtype
                assert np.array_equal(got[k], scenes[k][s]), k
    assert store.get_scene(-1)["scenario_id"] == scenes["scenario_id"][-1]
    with pytest.raises(IndexError):
        store.get_scene(6)
    with pytest.raises(KeyError):
        store.get_scene(("99999", 0))
    i = 5 + 4  # sample 4 of part 00002
    sc = store.get_sample_scene(i)
    assert sc["scenario_id"] == store[i]["scenario_id"]
    assert sc["agent_slot"] == int(samples["agent_slot"][4])
    assert np.array_equal(sc["gt_trajectory"], scenes["gt_trajectory"][samples["scene_index"][4]])


def test_attributes_round_trip(tiny, three_parts):
    path, _data = three_parts
    store = rks.open_store(path)
    attrs = store.attrs
    assert attrs["format"] == rks.FORMAT_NAME
    assert attrs["format_version"] == rks.FORMAT_VERSION
    assert isinstance(attrs["rasterkit_version"], str) and attrs["rasterkit_version"]
    assert attrs["raster"] == tiny.SPEC
    assert store.raster_spec == tiny.SPEC
    assert store.channel_names == tiny.CHANNELS
    assert attrs["raster_shape"] == [tiny.C, tiny.H, tiny.W]
    assert attrs["options"] == {"selection": "test"}
    assert attrs["created"] and attrs["finalized"]
    assert [{k: p[k] for k in ("name", "samples", "scenes")} for p in attrs["parts"]] == [
        {"name": "00000", "samples": 5, "scenes": 2},
        {"name": "00001", "samples": 0, "scenes": 0},
        {"name": "00002", "samples": 2 * tiny.SHARD + 3, "scenes": 4},
    ]
    for entry in attrs["parts"]:  # the part's files, as recorded at its commit
        files = [f for f in (path / "parts" / entry["name"]).rglob("*") if f.is_file()]
        assert entry["files"] == len(files)
        assert entry["bytes"] == sum(f.stat().st_size for f in files)
    assert [s["part"] for s in attrs["sources"]] == ["00000", "00001", "00002"]
    assert attrs["sources"][2] == {
        "path": "src-00002",
        "records": 4,
        "samples": 2 * tiny.SHARD + 3,
        "part": "00002",
    }
    assert attrs["totals"] == {"parts": 3, "samples": 2 * tiny.SHARD + 8, "scenes": 6}
    part = store.part_attrs("00002")
    assert part["complete"] is True and part["n_samples"] == 2 * tiny.SHARD + 3
    assert part["attrs"] == {"source": {"path": "src-00002"}}
    # the store describes itself to plain zarr too
    root = zarr.open_group(str(path), mode="r")
    assert root.attrs["format"] == rks.FORMAT_NAME
    assert root["parts/00002/raster"].shape == (2 * tiny.SHARD + 3, tiny.C, tiny.H, tiny.W)
    assert store.attrs is not store.attrs  # a copy each time


def test_reexport_and_nbytes(three_parts):
    path, _ = three_parts
    if getattr(rasterkit, "__file__", None) is None:
        pytest.skip(
            "rasterkit resolves as a namespace package (an editable install made before "
            "rasterkit/__init__.py existed): rerun `pip install -e .`"
        )
    store = rasterkit.open_store(path)
    total = sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())
    assert store.nbytes_on_disk() == total > 0
    assert store.n_files() == sum(1 for f in Path(path).rglob("*") if f.is_file())


# --------------------------------------------------- other zarr readers


def _part_contents(store, name: str) -> dict[str, np.ndarray]:
    """Every array of part ``name`` as open_store returns it, by field."""
    fields = store.sample_fields
    p = store.parts.index(name)
    batch = store.get_batch(np.nonzero(fields["part_index"] == p)[0])
    out = {k: batch[k] for k, f in rks.SCHEMA.items() if f.level == "sample"}
    scenes = [store.get_scene((name, s)) for s in range(store.part_attrs(name)["n_scenes"])]
    for k, f in rks.SCHEMA.items():
        if f.level == "scene":
            out[k] = np.array([sc[k] for sc in scenes])
    return out


def _assert_part_equal(got: dict, want: dict) -> None:
    assert set(got) == set(want)
    for k, v in want.items():
        if rks.SCHEMA[k].dtype == "str":
            assert [str(x) for x in np.asarray(got[k]).tolist()] == v.tolist(), k
        else:
            g = np.asarray(got[k])
            assert g.dtype == np.dtype(rks.SCHEMA[k].dtype), k
            assert g.shape[0] == v.shape[0] and np.array_equal(g.reshape(v.shape), v), k


def test_zarr_lists_and_reads_a_finished_store_without_warnings(three_parts):
    path, _ = three_parts
    store = rks.open_store(path)
    assert not list(Path(path).rglob(rks.COMPLETE_KEY))  # the group's zarr.json commits
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        root = zarr.open_group(str(path), mode="r")
        members = dict(root.members(max_depth=None))
        arrays = {k: v[...] for k, v in members.items() if isinstance(v, zarr.Array)}
    groups = {k for k, v in members.items() if isinstance(v, zarr.Group)}
    assert groups == {"parts", *(f"parts/{n}" for n in store.parts)}
    assert set(arrays) == {f"parts/{n}/{k}" for n in store.parts for k in PART_ARRAYS}
    for name in store.parts:
        got = {"raster": arrays[f"parts/{name}/raster"]}
        for k in ("gt_trajectory", "gt_valid"):
            got[k] = arrays[f"parts/{name}/{k}"]
        for k in ("samples", "scenes"):
            got.update(_records(members[f"parts/{name}/{k}"], arrays[f"parts/{name}/{k}"]))
        _assert_part_equal(got, _part_contents(store, name))


def _records(array: zarr.Array, data: np.ndarray) -> dict[str, np.ndarray]:
    """The fields of a record array, decoded as its ``description`` attribute tells a
    reader of another program to (numpy only, not rasterkit's decoder)."""
    fields = array.attrs["fields"]
    assert "numpy.dtype" in array.attrs["description"]
    records = np.frombuffer(
        data.tobytes(), dtype=np.dtype([(n, d, tuple(s)) for n, d, s in fields])
    )
    return {
        n: np.char.decode(records[n], "utf-8") if records[n].dtype.kind == "S" else records[n]
        for n in records.dtype.names
    }


def test_parts_of_older_stores_with_a_marker_file_still_read(tiny, three_parts):
    """Older rasterkit wrote a _COMPLETE file beside each part's zarr.json."""
    path, data = three_parts
    for name in ("00000", "00001", "00002"):
        attrs = json.loads((path / "parts" / name / "zarr.json").read_text())["attributes"]
        marker = {k: attrs[k] for k in ("n_samples", "n_scenes", "written")}
        (path / "parts" / name / rks.COMPLETE_KEY).write_text(json.dumps(marker))
    store = rks.open_store(path)
    assert store.parts == ["00000", "00001", "00002"]
    for i, w in enumerate(expected_samples(data)):
        assert_sample_equal(store[i], w)
    assert tiny.new_store(path, resume=True).completed_parts() == set(store.parts)


def test_tensorstore_reads_every_array(three_parts):
    ts = pytest.importorskip("tensorstore")
    path, _ = three_parts
    store = rks.open_store(path)
    for name in ("00000", "00002"):
        got = {}
        for k in PART_ARRAYS:
            spec = {
                "driver": "zarr3",
                "kvstore": {"driver": "file", "path": str(path / "parts" / name / k)},
            }
            got[k] = ts.open(spec, read=True).result().read().result()
        want = _part_contents(store, name)
        np.testing.assert_array_equal(got["raster"], want["raster"])
        np.testing.assert_array_equal(got["gt_trajectory"], want["gt_trajectory"])
        np.testing.assert_array_equal(got["gt_valid"], want["gt_valid"])
        z = zarr.open_group(str(path), mode="r")
        for k in ("samples", "scenes"):
            from_ts = _records(z[f"parts/{name}/{k}"], np.asarray(got[k]))
            for field, value in from_ts.items():
                assert np.array_equal(value, want[field]), (k, field)


# ------------------------------------------------------------ fast read path


@pytest.mark.parametrize("codec", list(rks.RASTER_CODECS))
def test_fast_path_identical_to_zarr(tiny, tmp_path, codec):
    writer = tiny.new_store(tmp_path / "f.zarr", raster_codec=codec)
    n = 2 * tiny.SHARD + 5  # last shard partially filled
    data = tiny.write_parts(writer, {"00000": (n, 3, 1), "00001": (tiny.SHARD, 1, 2)})
    store = rks.open_store(writer.url)
    assert store.compressed_rasters() is not None  # every part read by the shard decoder
    for part, (samples, _) in data.items():
        arr = zarr.open_array(writer.url, path=f"parts/{part}/raster", mode="r")
        assert arr.shards == (tiny.SHARD, tiny.C, tiny.H, tiny.W) and arr.chunks == (
            1,
            tiny.C,
            tiny.H,
            tiny.W,
        )
        whole = arr[:]
        assert np.array_equal(whole, samples["raster"])
        offset = 0 if part == "00000" else n
        for j in range(len(samples["raster"])):
            got = store.get_raster(offset + j)
            assert np.array_equal(got, whole[j]), (part, j)
            assert np.array_equal(got, arr[j])
    slow = rks.open_store(writer.url, fast=False)
    assert slow.compressed_rasters() is None
    idx = list(range(len(store)))[::-1]
    assert np.array_equal(store.get_batch(idx)["raster"], slow.get_batch(idx)["raster"])


def test_partial_last_shard_has_empty_index_entries(tiny, tmp_path):
    writer = tiny.new_store(tmp_path / "e.zarr")
    tiny.write_parts(writer, {"00000": (tiny.SHARD + 3, 1, 0)})
    last = shard_files(tmp_path / "e.zarr", "00000")[-1]
    blob = last.read_bytes()
    index = np.frombuffer(blob[-(16 * tiny.SHARD + 4) : -4], "<u8").reshape(tiny.SHARD, 2)
    assert (index[3:] == 2**64 - 1).all() and (index[:3] != 2**64 - 1).all()
    store = rks.open_store(writer.url)
    assert np.array_equal(
        store[tiny.SHARD + 2]["raster"], store.get_batch([tiny.SHARD + 2])["raster"][0]
    )


def test_fast_path_reads_empty_chunks_as_fill(tiny, tmp_path):
    """A shard written by zarr with write_empty_chunks=False (all-zero samples omitted)."""
    writer = tiny.new_store(tmp_path / "z.zarr")
    samples, _ = tiny.write_parts(writer, {"00000": (tiny.SHARD + 2, 1, 0)})["00000"]
    raster = samples["raster"].copy()
    raster[[1, tiny.SHARD + 1]] = 0
    arr = zarr.open_group(writer.url, mode="r+")["parts/00000"].create_array(
        "raster",
        shape=raster.shape,
        dtype="uint8",
        chunks=(1, tiny.C, tiny.H, tiny.W),
        shards=(tiny.SHARD, tiny.C, tiny.H, tiny.W),
        compressors=ZstdCodec(level=1),
        fill_value=0,
        overwrite=True,
        config={"write_empty_chunks": False},
    )
    arr[:] = raster
    store = rks.open_store(writer.url)
    assert store.compressed_rasters() is not None
    for i in range(len(raster)):
        assert np.array_equal(store.get_raster(i), raster[i])


def test_corrupt_shard_index_is_detected(tiny, tmp_path):
    writer = tiny.new_store(tmp_path / "c.zarr")
    tiny.write_parts(writer, {"00000": (tiny.SHARD, 1, 0)})
    shard = shard_files(tmp_path / "c.zarr", "00000")[0]
    blob = bytearray(shard.read_bytes())
    blob[-10] ^= 0xFF
    shard.write_bytes(bytes(blob))
    with pytest.raises(StoreError, match="checksum"):
        rks.open_store(writer.url).get_raster(0)


# ---------------------------------------------------- atomic visibility / crash


def test_tmp_and_unmarked_parts_are_invisible(tiny, tmp_path):
    writer = tiny.new_store(tmp_path / "a.zarr")
    data = tiny.write_parts(writer, {"00000": (4, 1, 0), "00001": (3, 1, 1)})
    # a part whose writer died before the marker (its group metadata says incomplete)
    meta_path = tmp_path / "a.zarr" / "parts" / "00001" / "zarr.json"
    meta = json.loads(meta_path.read_text())
    meta["attributes"]["complete"] = False
    meta_path.write_text(json.dumps(meta))
    # a tmp part with real shards in it, never committed
    pw = rks.PartWriter(writer.url, "00002")
    pw.append(*tiny.make_part(2 * tiny.SHARD, 1, 5))
    assert any(n.startswith(rks.TMP_PREFIX) for n in os.listdir(tmp_path / "a.zarr" / "parts"))
    store = rks.open_store(writer.url)
    assert store.parts == ["00000"]
    assert len(store) == 4
    assert np.array_equal(store.get_batch(range(4))["raster"], data["00000"][0]["raster"])
    assert writer.completed_parts() == {"00000"}
    pw.abort()
    assert not any(n.startswith(rks.TMP_PREFIX) for n in os.listdir(tmp_path / "a.zarr/parts"))


def test_marker_only_protocol_without_rename(tiny, tmp_path, monkeypatch):
    """The object-store protocol (no rename): data in place, marker last."""
    monkeypatch.setattr(rk_location, "_RENAME_LOCAL", False)
    writer = tiny.new_store(tmp_path / "m.zarr")
    data = tiny.write_parts(writer, {"00000": (tiny.SHARD + 1, 2, 0)})
    pw = rks.PartWriter(writer.url, "00001")
    pw.append(*tiny.make_part(tiny.SHARD, 1, 1))  # one whole shard on disk, in place, no marker
    assert (tmp_path / "m.zarr" / "parts" / "00001" / "raster").is_dir()
    store = rks.open_store(writer.url)
    assert store.parts == ["00000"] and len(store) == tiny.SHARD + 1
    assert np.array_equal(store[-1]["raster"], data["00000"][0]["raster"][-1])


_KILL_CHILD = textwrap.dedent(
    """
    import pickle, sys, time
    sys.path[:0] = [{repo!r}]
    from rasterkit import store as rks
    from rasterkit.store import location
    location._RENAME_LOCAL = {rename!r}
    original = rks.PartWriter._flush_shard
    calls = []
    def slow_write(self):
        original(self)
        calls.append(1)
        if len(calls) == 2:  # two whole shards of the part are on storage
            print("FLUSHED", flush=True)
            time.sleep(120)
    rks.PartWriter._flush_shard = slow_write
    with open({part!r}, "rb") as f:  # tiny.make_part(3 * tiny.SHARD + 2, 2, 9)
        samples, scenes = pickle.load(f)
    rks.write_part({url!r}, "00001", samples, scenes)
    """
)


@pytest.mark.parametrize("rename", [True, False], ids=["rename", "marker-only"])
def test_kill_9_mid_part_leaves_nothing_visible(tiny, tmp_path, rename, monkeypatch):
    monkeypatch.setattr(rk_location, "_RENAME_LOCAL", rename)
    path = tmp_path / "k.zarr"
    writer = tiny.new_store(path)
    data = tiny.write_parts(writer, {"00000": (5, 2, 0)})
    part = tmp_path / "part.pkl"  # the child's data: no test module to import there
    part.write_bytes(pickle.dumps(tiny.make_part(3 * tiny.SHARD + 2, 2, 9)))
    script = _KILL_CHILD.format(repo=str(REPO), rename=rename, url=str(path), part=str(part))
    child = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        line = child.stdout.readline()
        assert line.strip() == "FLUSHED", child.stderr.read()
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
    assert child.returncode == -signal.SIGKILL
    on_disk = os.listdir(path / "parts")
    partial = [n for n in on_disk if n not in ("zarr.json", "00000")]
    assert partial, "the child should have left a partial part behind"
    store = rks.open_store(path)
    assert store.parts == ["00000"]
    assert len(store) == 5
    assert np.array_equal(store.sample_fields["object_id"], data["00000"][0]["object_id"])
    # resume cleans the partial part and keeps the committed one
    resumed = tiny.new_store(path, resume=True)
    assert resumed.completed_parts() == {"00000"}
    assert sorted(os.listdir(path / "parts")) == ["00000", "zarr.json"]
    rks.write_part(resumed.url, "00001", *tiny.make_part(3, 1, 3))
    resumed.record_part("00001", {"path": "again"})
    assert len(rks.open_store(path)) == 8


# --------------------------------------------------------- resume / overwrite


def test_resume_reconciles_and_cleans(tiny, tmp_path):
    path = tmp_path / "r.zarr"
    writer = tiny.new_store(path)
    tiny.write_parts(writer, {"00000": (4, 1, 0)})
    # committed by a worker, but the coordinator died before record_part
    rks.write_part(writer.url, "00003", *tiny.make_part(3, 1, 3), {"source": "gs://b/shard-3"})
    with rks.PartWriter(writer.url, "00005", {"source": "gs://b/shard-5"}) as pw:
        pw.append(*tiny.make_part(2, 1, 5))
        info = {"path": "gs://b/shard-5", "records": 1, "samples": 2, "skipped": {"x": 1}}
        pw.commit({"source_info": info})
    stale = path / "parts" / f"{rks.TMP_PREFIX}00004-deadbeef"
    (stale / "raster").mkdir(parents=True)
    (stale / "zarr.json").write_text("{}")
    assert writer.completed_parts() == {"00000", "00003", "00005"}

    resumed = tiny.new_store(path, resume=True)
    assert resumed.completed_parts() == {"00000", "00003", "00005"}
    assert not stale.exists()
    attrs = resumed.attrs
    assert [p["name"] for p in attrs["parts"]] == ["00000", "00003", "00005"]
    assert {"path": "gs://b/shard-3", "part": "00003"} in attrs["sources"]
    assert {**info, "part": "00005"} in attrs["sources"]
    assert rks.open_store(path).attrs["parts"] == attrs["parts"]
    assert len(rks.open_store(path)) == 9
    assert rks.open_store(path).part_attrs("00005")["attrs"]["source_info"] == info


def test_resume_of_missing_store_creates_it(tiny, tmp_path):
    writer = tiny.new_store(tmp_path / "new.zarr", resume=True)
    assert writer.completed_parts() == set()
    assert len(rks.open_store(writer.url)) == 0


def test_existing_store_is_refused_without_flags(tiny, tmp_path):
    path = tmp_path / "x.zarr"
    writer = tiny.new_store(path)
    tiny.write_parts(writer, {"00000": (2, 1, 0)})
    with pytest.raises(StoreError, match="already exists"):
        tiny.new_store(path)
    with pytest.raises(StoreError):
        tiny.new_store(path, overwrite=True, resume=True)
    assert len(rks.open_store(path)) == 2  # untouched
    tiny.new_store(path, overwrite=True)
    assert len(rks.open_store(path)) == 0
    assert not (path / "parts" / "00000").exists()


def test_overwrite_refuses_foreign_directories(tiny, tmp_path):
    foreign = tmp_path / "home"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("precious")
    with pytest.raises(StoreError):
        tiny.new_store(foreign)
    with pytest.raises(StoreError):
        tiny.new_store(foreign, overwrite=True)
    assert (foreign / "thesis.tex").read_text() == "precious"
    other = tmp_path / "other.zarr"
    zarr.open_group(str(other), mode="w", attributes={"format": "something-else"})
    with pytest.raises(StoreError):
        tiny.new_store(other, overwrite=True)
    with pytest.raises(StoreError):
        rks.open_store(other)


def test_resume_with_other_spec_raises(tiny, tmp_path):
    path = tmp_path / "s.zarr"
    tiny.new_store(path)
    other = json.loads(json.dumps(tiny.SPEC))
    other["geometry"]["pixels_per_metre"] = 3.0
    with pytest.raises(StoreError, match="raster spec"):
        rks.create_store(
            path, raster_spec=other, channel_names=tiny.CHANNELS, options={}, resume=True
        )
    with pytest.raises(StoreError, match="codec"):
        other_codec = next(c for c in rks.RASTER_CODECS if c != rks.DEFAULT_RASTER_CODEC)
        tiny.new_store(path, resume=True, raster_codec=other_codec)
    with pytest.raises(StoreError, match="shard"):
        tiny.new_store(path, resume=True, shard_samples=tiny.SHARD * 2)
    tiny.new_store(path, resume=True)  # the same spec resumes


def test_writing_a_committed_part_again(tiny, tmp_path):
    writer = tiny.new_store(tmp_path / "w.zarr")
    tiny.write_parts(writer, {"00000": (3, 1, 0)})
    with pytest.raises(StoreError, match="already committed"):
        rks.write_part(writer.url, "00000", *tiny.make_part(2, 1, 1))
    samples, scenes = tiny.make_part(2, 1, 1)
    rks.write_part(writer.url, "00000", samples, scenes, overwrite=True)
    store = rks.open_store(writer.url)
    assert len(store) == 2
    assert np.array_equal(store[1]["raster"], samples["raster"][1])
    assert sorted(os.listdir(tmp_path / "w.zarr" / "parts")) == ["00000", "zarr.json"]


# -------------------------------------------------------------- validation


def _bad(tiny, mutate):
    samples, scenes = tiny.make_part(4, 2, 0)
    mutate(samples, scenes)
    return samples, scenes


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda s, c: s.update(future_xy=s["future_xy"].astype(np.float64)), "dtype"),
        (lambda s, c: s.update(object_id=s["object_id"].astype(np.int32)), "dtype"),
        (lambda s, c: s.update(future_valid=s["future_valid"].astype(np.uint8)), "dtype"),
        (lambda s, c: s.update(future_xy=s["future_xy"][:, :79]), "shape"),
        (lambda s, c: s.update(raster=s["raster"][:, :, :, :-1]), "shape"),
        (lambda s, c: s.update(raster=s["raster"].transpose(0, 2, 3, 1)), "shape"),
        (lambda s, c: c.update(gt_valid=c["gt_valid"][:, :127]), "shape"),
        (lambda s, c: s.update(yaw=s["yaw"][:3]), "lengths"),
        (lambda s, c: s.pop("width"), "missing width"),
        (lambda s, c: s.update(speed=s["yaw"]), "unknown speed"),
        (lambda s, c: c.update(scenario_id=np.arange(2)), "strings"),
        (lambda s, c: s.update(scene_index=s["scene_index"] + 5), "scene_index"),
        (lambda s, c: s.update(yaw=list(s["yaw"])), "numpy array"),
    ],
)
def test_schema_violations_raise_before_writing(tiny, tmp_path, mutate, message):
    writer = tiny.new_store(tmp_path / "v.zarr")
    samples, scenes = _bad(tiny, mutate)
    with pytest.raises(StoreError, match=message):
        rks.write_part(writer.url, "00000", samples, scenes)
    assert os.listdir(tmp_path / "v.zarr" / "parts") == ["zarr.json"]
    pw = rks.PartWriter(writer.url, "00000")
    with pytest.raises(StoreError, match=message):
        pw.append(samples, scenes)
    assert os.listdir(tmp_path / "v.zarr" / "parts") == ["zarr.json"]


def test_bad_part_names(tiny, tmp_path):
    writer = tiny.new_store(tmp_path / "n.zarr")
    for name in (".tmp-x", "a/b", "", "../up"):
        with pytest.raises(StoreError, match="part name"):
            rks.write_part(writer.url, name, *tiny.make_part(1, 1, 0))
    assert rks.part_name(17) == "00017"
    assert rks.part_name(123456) == "123456"


def test_raster_shape_from_spec_or_argument(tiny, tmp_path):
    spec = {"preset": "bare"}
    with pytest.raises(StoreError, match="raster_shape"):
        rks.create_store(
            tmp_path / "a.zarr", raster_spec=spec, channel_names=tiny.CHANNELS, options={}
        )
    w = rks.create_store(
        tmp_path / "b.zarr",
        raster_spec=spec,
        channel_names=tiny.CHANNELS,
        options={},
        raster_shape=(tiny.C, tiny.H, tiny.W),
    )
    assert w.attrs["raster_shape"] == [tiny.C, tiny.H, tiny.W]
    with pytest.raises(StoreError, match="disagrees"):
        rks.create_store(
            tmp_path / "d.zarr",
            raster_spec=tiny.SPEC,
            channel_names=tiny.CHANNELS,
            options={},
            raster_shape=(tiny.C, tiny.W, tiny.H),  # the spec's image_size is (width, height)
        )
    w = rks.create_store(
        tmp_path / "e.zarr",
        raster_spec=tiny.SPEC,
        channel_names=tiny.CHANNELS,
        options={},
        raster_shape=(tiny.C, tiny.H, tiny.W),
    )
    assert w.attrs["raster_shape"] == [tiny.C, tiny.H, tiny.W]
    with pytest.raises(StoreError, match="channel"):
        rks.create_store(
            tmp_path / "c.zarr", raster_spec=tiny.SPEC, channel_names=["a"], options={}
        )


# ---------------------------------------------------------- streaming writer


@pytest.mark.parametrize("codec", ["zstd-3", "none", "blosc-zstd-bitshuffle"])
def test_direct_shard_writer_matches_zarr_bytes(tiny, tmp_path, codec):
    """The part writer encodes shards itself: the files must be what zarr writes."""
    writer = tiny.new_store(tmp_path / "d.zarr", raster_codec=codec)
    n = tiny.SHARD + 3
    samples, scenes = tiny.make_part(n, 2, 5)
    rks.write_part(writer.url, "00000", samples, scenes)
    ours = tmp_path / "d.zarr" / "parts" / "00000" / "raster"
    meta = json.loads((ours / "zarr.json").read_text())
    ref = zarr.create_array(
        store=str(tmp_path / "ref"),
        shape=samples["raster"].shape,
        dtype="uint8",
        chunks=(1, *samples["raster"].shape[1:]),
        shards=(tiny.SHARD, *samples["raster"].shape[1:]),
        compressors=rk_format.zarr_compressors(rks.RASTER_CODECS[codec]),
        fill_value=0,
        config={"write_empty_chunks": True},
    )
    ref[:] = samples["raster"]
    ref_meta = json.loads((tmp_path / "ref" / "zarr.json").read_text())
    assert meta["codecs"] == ref_meta["codecs"] and meta["shape"] == ref_meta["shape"]
    for shard in range(2):
        key = f"c/{shard}/0/0/0"
        assert (ours / key).read_bytes() == (tmp_path / "ref" / key).read_bytes(), key
    arr = zarr.open_array(str(ours), mode="r")
    assert np.array_equal(arr[:], samples["raster"])


def test_part_writer_streams_whole_shards(tiny, tmp_path, monkeypatch):
    writer = tiny.new_store(tmp_path / "p.zarr")
    n, s = 3 * tiny.SHARD + 5, 6
    samples, scenes = tiny.make_part(n, s, 4)
    sizes = []
    original = rks.PartWriter._flush_shard

    def spy(self):
        if self._chunks:
            sizes.append(len(self._chunks))
        original(self)

    monkeypatch.setattr(rks.PartWriter, "_flush_shard", spy)
    cuts = [0, 3, 4, 4 + tiny.SHARD + 2, 2 * tiny.SHARD + 9, n]
    with rks.PartWriter(writer.url, "00000", {"source": "x"}) as pw:
        scene_done = 0
        for a, b in itertools.pairwise(cuts):
            need = int(samples["scene_index"][a:b].max()) + 1 if b > a else scene_done
            batch_scenes = {k: v[scene_done:need] for k, v in scenes.items()}
            pw.append({k: v[a:b] for k, v in samples.items()}, batch_scenes)
            scene_done = max(scene_done, need)
        pw.append(
            {k: v[:0] for k, v in samples.items()}, {k: v[scene_done:] for k, v in scenes.items()}
        )
        assert pw.n_samples == n and pw.n_scenes == s
    assert sizes == [tiny.SHARD, tiny.SHARD, tiny.SHARD, 5]
    store = rks.open_store(writer.url)
    assert np.array_equal(store.get_batch(range(n))["raster"], samples["raster"])
    for k in ("future_xy", "scene_index", "object_id"):
        assert np.array_equal(store.sample_fields[k], samples[k])
    assert [store.get_scene(i)["scenario_id"] for i in range(s)] == scenes["scenario_id"].tolist()


def test_part_writer_aborts_on_exception(tiny, tmp_path):
    writer = tiny.new_store(tmp_path / "ab.zarr")
    with pytest.raises(RuntimeError), rks.PartWriter(writer.url, "00000") as pw:
        pw.append(*tiny.make_part(2 * tiny.SHARD, 1, 0))
        raise RuntimeError("worker failed")
    assert os.listdir(tmp_path / "ab.zarr" / "parts") == ["zarr.json"]
    assert len(rks.open_store(writer.url)) == 0


# ------------------------------------------------------ pickling / processes


def _child_read(store, indices):
    batch = store.get_batch(indices)
    return batch["raster"], [store[i]["scenario_id"] for i in indices], os.getpid()


def test_pickle_and_read_in_child_processes(three_parts):
    path, _ = three_parts
    store = rks.open_store(path)
    idx = [0, 9, len(store) - 1]
    want = store.get_batch(idx)  # opens file handles in the parent
    assert store._fds
    clone = pickle.loads(pickle.dumps(store))
    assert not clone._fds and len(clone) == len(store)
    assert np.array_equal(clone.get_batch(idx)["raster"], want["raster"])
    for method in ("fork", "spawn"):
        if method not in multiprocessing.get_all_start_methods():
            continue
        ctx = multiprocessing.get_context(method)
        with ctx.Pool(1) as pool:
            raster, ids, pid = pool.apply(_child_read, (store, idx))
        assert pid != os.getpid()
        assert np.array_equal(raster, want["raster"]), method
        assert ids == want["scenario_id"].tolist()


def test_forked_child_does_not_reuse_parent_handles(three_parts):
    path, _ = three_parts
    store = rks.open_store(path)
    want = store.get_raster(len(store) - 1)
    if "fork" not in multiprocessing.get_all_start_methods():
        pytest.skip("no fork")
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()

    def run():
        before = dict(store._fds)
        raster = store.get_raster(len(store) - 1)
        queue.put((raster.tobytes(), bool(before), set(store._fds.values()) & set(before.values())))

    proc = ctx.Process(target=run)
    proc.start()
    raster, had_parent_fds, reused = queue.get(timeout=60)
    proc.join(60)
    assert had_parent_fds and not reused
    assert raster == want.tobytes()


# ---------------------------------------------------------------- fsspec


def test_memory_store_round_trip(tiny):
    url = f"memory://rasterkit-test-{uuid.uuid4().hex}.zarr"
    fs, root = fsspec.core.url_to_fs(url)
    try:
        writer = tiny.new_store(url)
        data = tiny.write_parts(writer, {"00001": (tiny.SHARD + 3, 2, 1), "00000": (4, 1, 0)})
        # an uncommitted part in place (no rename on object stores) is invisible
        pw = rks.PartWriter(url, "00002")
        pw.append(*tiny.make_part(tiny.SHARD, 1, 2))
        assert fs.exists(f"{root}/parts/00002/raster/c/0/0/0/0")
        writer.finalize()
        store = rks.open_store(url)
        assert store.parts == ["00000", "00001"]
        assert store.compressed_rasters() is not None
        want = expected_samples(data)
        assert len(store) == len(want)
        for i, w in enumerate(want):
            assert_sample_equal(store[i], w)
        slow = rks.open_store(url, fast=False)
        idx = list(range(len(store)))
        assert np.array_equal(store.get_batch(idx)["raster"], slow.get_batch(idx)["raster"])
        assert store.attrs["raster"] == tiny.SPEC
        assert store.nbytes_on_disk() > 0
        clone = pickle.loads(pickle.dumps(store))
        assert np.array_equal(clone[-1]["raster"], want[-1]["raster"])
        resumed = tiny.new_store(url, resume=True)
        assert resumed.completed_parts() == {"00000", "00001"}
        assert not fs.exists(f"{root}/parts/00002")
    finally:
        if fs.exists(root):
            fs.rm(root, recursive=True)


def test_compressed_rasters_round_trip_equals_get_raster(tiny, tmp_path):
    writer = tiny.new_store(tmp_path / "c.zarr")
    tiny.write_parts(writer, {"00000": (tiny.SHARD + 2, 2, 3), "00001": (3, 1, 4)})
    store = rks.open_store(writer.url)
    assert store.is_local
    chunks = store.compressed_rasters()
    assert chunks is not None and len(chunks) == len(store)
    assert chunks.raster_shape == store.raster_shape
    # read in one process, decoded in another: it pickles without open files
    blobs = [chunks.read(i) for i in range(len(store))]
    decoder = pickle.loads(pickle.dumps(chunks))
    out = np.empty(store.raster_shape, np.uint8)
    for i, blob in enumerate(blobs):
        assert blob is not None and len(blob) < out.nbytes  # compressed, as stored
        decoder.decode(blob, out)
        np.testing.assert_array_equal(out, store.get_raster(i))
    decoder.decode(None, out)  # an empty chunk reads as the fill value
    assert not out.any()
    assert chunks.read(-1) == blobs[-1]
