"""What a store costs on an object store: requests counted on the latency test file
system (``latency://``, rasterkit/latency_fs.py), which takes rasterkit's object-store
paths and counts every request by kind.

Asserted: open costs the same few requests for 3 parts and for 30; the first read of a
part at most 5, then one a sample (plus one per new raster shard); a whole pass of the
small fields one batched round; batches are read with their requests in flight
together; a part write about one request per object written and never a read of what
it writes; a conversion through it equals the local one, and resume repairs on it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rasterkit import latency_fs
from rasterkit import store as rks
from rasterkit.store.format import PART_ARRAYS


@pytest.fixture
def latency(monkeypatch):
    """Set the test file system's latency per request (seconds)."""

    def set_latency(seconds: float) -> None:
        monkeypatch.setattr(latency_fs.LatencyFileSystem, "latency", seconds)

    set_latency(0.0)
    return set_latency


def _store(tiny, root: Path, n_parts: int, n: int = 5, s: int = 2) -> tuple[str, dict]:
    """A finalized store of ``n_parts`` parts of ``n`` samples, through the latency
    file system."""
    url = f"latency://{root}"
    writer = tiny.new_store(url)
    data = tiny.write_parts(writer, {f"{k:05d}": (n, s, k) for k in range(n_parts)})
    writer.finalize()
    return url, data


def _counted(call) -> tuple[object, dict[str, int]]:
    latency_fs.reset_counts()
    out = call()
    return out, latency_fs.counts()


def test_open_costs_a_few_requests_whatever_the_number_of_parts(tiny, tmp_path, latency):
    costs = []
    for n_parts in (3, 30):
        url, _ = _store(tiny, tmp_path / f"{n_parts}.zarr", n_parts)
        store, cost = _counted(lambda url=url: rks.open_store(url))
        assert len(store.parts) == n_parts
        costs.append(cost)
    assert costs[0] == costs[1]  # independent of the number of parts
    assert costs[0]["total"] <= 5
    assert costs[0] == {"read": 1, "list": 1, "total": 2}  # the root, one listing


def test_first_read_of_a_part_then_one_request_a_sample(tiny, tmp_path, latency):
    n = 3 * tiny.SHARD  # three raster shards
    url, data = _store(tiny, tmp_path / "s.zarr", 2, n=n)
    store = rks.open_store(url)
    latency(0.02)
    first, cost = _counted(lambda: store[0])
    assert cost["total"] <= 5
    # the commit marker, both record objects and one shard index together, then a chunk
    assert cost == {"read": 5, "total": 5}
    assert latency_fs.peak_in_flight() == 4
    latency(0.0)
    assert np.array_equal(first["raster"], data["00000"][0]["raster"][0])
    costs = [_counted(lambda j=j: store[j])[1]["total"] for j in range(1, n)]
    # one ranged read a sample, one more for the index of each new shard
    assert costs == [2 if j % tiny.SHARD == 0 else 1 for j in range(1, n)]
    assert (5 + sum(costs)) / n <= 1.5
    warm = [_counted(lambda j=j: store[j])[1]["total"] for j in range(n)]
    assert warm == [1] * n  # warm: one ranged read of the chunk


def test_small_fields_of_every_part_in_one_batched_round(tiny, tmp_path, latency):
    url, data = _store(tiny, tmp_path / "s.zarr", 12)
    store = rks.open_store(url)
    latency(0.02)
    fields, cost = _counted(lambda: store.sample_fields)
    assert cost == {"read": 3 * 12, "total": 3 * 12}  # marker and two records a part
    assert latency_fs.peak_in_flight() > 12  # fetched together, not one after another
    want = np.concatenate([data[f"{k:05d}"][0]["object_id"] for k in range(12)])
    assert np.array_equal(fields["object_id"], want)


def test_a_batch_is_read_with_its_requests_in_flight_together(tiny, tmp_path, latency):
    url, data = _store(tiny, tmp_path / "s.zarr", 8)
    store = rks.open_store(url)
    assert len(store.sample_fields["object_id"]) == len(store)  # as a trainer reads first
    latency(0.02)
    indices = list(range(0, len(store), 5))  # one sample of each part
    batch, cost = _counted(lambda: store.get_batch(indices))
    # a shard index and a chunk a part, in two rounds of 8 concurrent requests
    assert cost == {"read": 16, "total": 16}
    assert latency_fs.peak_in_flight() >= 8
    for k, i in enumerate(indices):
        assert np.array_equal(batch["raster"][k], data[f"{i // 5:05d}"][0]["raster"][0])
    chunks = store.compressed_rasters()
    assert chunks is not None  # the compressed transport works on object stores too
    blobs, cost = _counted(lambda: chunks.read_many(indices))
    assert cost["total"] == len(indices) and latency_fs.peak_in_flight() >= 8
    out = np.empty(store.raster_shape, np.uint8)
    chunks.decode(blobs[3], out)
    assert np.array_equal(out, batch["raster"][3])


def test_a_part_write_costs_one_request_per_object(tiny, tmp_path, latency):
    url, _ = _store(tiny, tmp_path / "s.zarr", 1)
    samples, scenes = tiny.make_part(5 * tiny.SHARD + 1, 4, 9)
    summary, cost = _counted(lambda: rks.write_part(url, "00009", samples, scenes))
    objects = summary["files"]
    assert objects == 6 + 10  # six raster shards, ten other files
    assert cost["write"] == objects  # each written once, whole
    assert cost["read"] <= 2 and cost["total"] <= objects + 4  # the root, the old part
    assert cost["total"] <= 60
    files = latency_fs.LatencyFileSystem().find(f"{tmp_path}/s.zarr/parts/00009")
    assert len(files) == objects
    assert len([f for f in files if "/raster/c/" not in f]) <= 10
    assert {f.split("/parts/00009/")[1].split("/")[0] for f in files} == {
        "zarr.json",
        *PART_ARRAYS,
    }


def test_conversion_through_an_object_store_equals_the_local_one(tmp_path, latency):
    from rasterkit.convert import ConvertOptions, convert
    from rasterkit.presets import get_preset
    from rasterkit.womd import write_example_dataset

    shards = write_example_dataset(tmp_path / "in", n_shards=2, scenarios_per_shard=3, seed=2)
    options = ConvertOptions(spec=get_preset("motioncnn"))
    convert(shards, str(tmp_path / "local.zarr"), options, workers=1)
    remote = f"latency://{tmp_path}/remote.zarr"
    _, cost = _counted(lambda: convert(shards, remote, options, workers=1))
    local, store = rks.open_store(tmp_path / "local.zarr"), rks.open_store(remote)
    assert store.parts == local.parts == ["00000", "00001"]
    want, got = local.get_batch(range(len(local))), store.get_batch(range(len(store)))
    assert set(got) == set(want)
    assert all(np.array_equal(got[k], want[k]) for k in want)
    for g in range(local.n_scenes):
        a, b = local.get_scene(g), store.get_scene(g)
        assert all(np.array_equal(a[k], b[k]) for k in a)
    per_part = cost["total"] / len(store.parts)
    assert per_part <= 60, cost
    # then a part is lost, open says so, and --resume rewrites it on the object store
    latency_fs.LatencyFileSystem().rm(f"{tmp_path}/remote.zarr/parts/00001", recursive=True)
    with pytest.raises(rks.DamagedStoreError, match="--resume"):
        rks.open_store(remote)
    convert(shards, remote, options, workers=1, resume=True)
    again = rks.open_store(remote)
    assert np.array_equal(again.get_batch(range(len(again)))["raster"], want["raster"])
    assert rks.verify_store(remote).ok


def test_info_reads_small_fields_only_and_sizes_from_the_root(tiny, tmp_path, latency):
    from click.testing import CliRunner

    from rasterkit_cli.rasterkit import main as cli

    url, _ = _store(tiny, tmp_path / "s.zarr", 6)
    store = rks.open_store(url)
    listed = store.nbytes_on_disk(), store.n_files()
    root_files = [tmp_path / "s.zarr" / "zarr.json", tmp_path / "s.zarr" / "parts" / "zarr.json"]
    # the parts' files as recorded at commit, and the two group files, are all there is
    assert store.recorded_size() == (
        listed[0] - sum(f.stat().st_size for f in root_files),
        listed[1] - 2,
    )
    result, cost = _counted(lambda: CliRunner().invoke(cli, ["info", url]))
    assert result.exit_code == 0, result.output
    assert "as recorded at commit" in result.output
    # open (the root, one listing), then a marker and two records a part: no other listing
    assert cost == {"read": 1 + 3 * 6, "list": 1, "total": 2 + 3 * 6}
