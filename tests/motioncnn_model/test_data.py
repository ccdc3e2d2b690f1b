"""Dataset, sampler and loader: determinism, splits, and batches equal to store reads."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

torch = pytest.importorskip("torch")


from motioncnn_model.dataset import StoreDataset  # noqa: E402
from motioncnn_model.loader import BatchLoader, pack_masks, unpack_masks  # noqa: E402
from motioncnn_model.sampler import EpochBatchSampler  # noqa: E402
from motioncnn_model.transport import unpack_masks_torch  # noqa: E402
from rasterkit.store import open_store  # noqa: E402


def direct(ds: StoreDataset, gidx: np.ndarray) -> dict[str, np.ndarray]:
    """Reads of the same samples straight from the stores, one at a time."""
    rasters, xy, valid = [], [], []
    for g in gidx.tolist():
        k = int(np.searchsorted(ds.offsets, g, side="right") - 1)
        sample = ds.stores[k][g - int(ds.offsets[k])]
        rasters.append(sample["raster"])
        xy.append(sample["future_xy"])
        valid.append(sample["future_valid"])
    return {"raster": np.stack(rasters), "future_xy": np.stack(xy), "future_valid": np.stack(valid)}


# ------------------------------------------------------------------------- sampler


def test_sampler_deterministic_and_epoch_aware() -> None:
    a = EpochBatchSampler(103, 8, seed=3)
    b = EpochBatchSampler(103, 8, seed=3)
    assert [x.tolist() for x in a.batches(0)] == [x.tolist() for x in b.batches(0)]
    assert a.batches(0)[0].tolist() != a.batches(1)[0].tolist()
    assert a.batches(0)[0].tolist() != EpochBatchSampler(103, 8, seed=4).batches(0)[0].tolist()
    assert len(a.batches(0)) == a.batches_per_epoch() == 12  # drop_last
    a.set_epoch(2, start=5)
    assert list(a) == [x.tolist() for x in b.batches(2)[5:]]
    assert len(a) == 7
    state = a.state_dict()
    c = EpochBatchSampler(103, 8, seed=3)
    c.load_state_dict(state)
    assert list(c) == list(a)
    with pytest.raises(ValueError):
        EpochBatchSampler(103, 8, seed=9).load_state_dict(state)


@pytest.mark.parametrize("drop_last", [True, False])
def test_sampler_rank_split(drop_last: bool) -> None:
    n, world = 101, 3
    ranks = [
        EpochBatchSampler(n, 4, seed=1, drop_last=drop_last, rank=r, world_size=world)
        for r in range(world)
    ]
    seen = [np.concatenate(s.batches(5)) for s in ranks]
    for i in range(world):
        for j in range(i + 1, world):
            assert not set(seen[i]) & set(seen[j])
    if drop_last:
        assert len({len(s.batches(5)) for s in ranks}) == 1  # same step count on every rank
        assert all(len(b) == 4 for s in ranks for b in s.batches(5))
    else:
        assert sorted(np.concatenate(seen).tolist()) == list(range(n))
    for s in ranks:
        assert len(s.batches(5)) == s.batches_per_epoch()


# ------------------------------------------------------------------------- dataset


def test_dataset_items_and_concatenation(small_store, small_val_store) -> None:
    ds = StoreDataset([small_store, small_val_store])
    n0 = len(open_store(small_store))
    assert len(ds) == n0 + len(open_store(small_val_store))
    for pos in (0, n0 - 1, n0, len(ds) - 1):
        item = ds[pos]
        assert item["raster"].dtype == torch.uint8 and item["raster"].shape == (25, 64, 64)
        assert item["future_xy"].dtype == torch.float32 and item["future_xy"].shape == (80, 2)
        assert item["future_valid"].dtype == torch.bool
        assert item["index"] == pos
        ref = direct(ds, np.array([pos]))
        assert np.array_equal(item["raster"].numpy(), ref["raster"][0])
        assert np.array_equal(item["future_xy"].numpy(), ref["future_xy"][0])
    loader = torch.utils.data.DataLoader(ds, batch_size=5)  # __getitems__: one read per batch
    batch = next(iter(loader))
    assert batch["raster"].shape == (5, 25, 64, 64)
    assert batch["index"].tolist() == [0, 1, 2, 3, 4]


def test_split_subsample_deterministic_and_disjoint(small_store, small_val_store) -> None:
    ds = StoreDataset([small_store, small_val_store])
    a, b, c = ds.split([0.6, 0.3, 0.1], seed=5)
    assert [x.indices.tolist() for x in (a, b, c)] == [
        x.indices.tolist() for x in ds.split([0.6, 0.3, 0.1], seed=5)
    ]
    sets = [set(x.indices.tolist()) for x in (a, b, c)]
    assert not (sets[0] & sets[1]) and not (sets[0] & sets[2]) and not (sets[1] & sets[2])
    assert sets[0] | sets[1] | sets[2] == set(range(len(ds)))
    assert a.indices.tolist() != ds.split([0.6, 0.3, 0.1], seed=6)[0].indices.tolist()
    train, val = ds.split([0.7, 0.3], seed=0, by="scenario")
    sid = ds.fields["scenario_id"]
    assert not set(sid[train.indices]) & set(sid[val.indices])
    assert len(train) + len(val) == len(ds)
    sub = ds.subsample(0.25, seed=2)
    assert sub.indices.tolist() == ds.subsample(0.25, seed=2).indices.tolist()
    assert len(sub) == round(0.25 * len(ds)) and np.all(np.diff(sub.indices) > 0)
    nested = a.subset([2, 0])
    assert nested.indices.tolist() == [a.indices[2], a.indices[0]]
    assert np.array_equal(nested[0]["raster"].numpy(), ds[int(a.indices[2])]["raster"].numpy())


# -------------------------------------------------------------------------- loader


@pytest.mark.parametrize(
    ("transport", "workers"),
    [("compressed", 0), ("compressed", 2), ("packed", 1), ("raw", 0)],
)
def test_loader_batches_equal_direct_reads(full_store, transport: str, workers: int) -> None:
    ds = StoreDataset(full_store)
    sampler = EpochBatchSampler(len(ds), 12, seed=7, drop_last=False)
    sampler.set_epoch(1)
    loader = BatchLoader(
        ds, sampler, device="cpu", num_workers=workers, transport=transport, normalize=False
    )
    assert loader.transport == transport
    got = list(loader)
    loader.close()
    expect = sampler.batches(1)
    assert [b["index"].tolist() for b in got] == [ds.indices[e].tolist() for e in expect]
    for b in got:
        ref = direct(ds, b["index"].numpy())
        assert b["raster"].dtype == torch.uint8
        assert np.array_equal(b["raster"].numpy(), ref["raster"])
        assert np.array_equal(b["future_xy"].numpy(), ref["future_xy"])
        assert np.array_equal(b["future_valid"].numpy(), ref["future_valid"])


@pytest.mark.parametrize(("transport", "workers"), [("auto", 2), ("packed", 1)])
def test_loader_reads_a_store_on_an_object_store(full_store, transport: str, workers: int) -> None:
    """Through the latency test file system (rasterkit's object-store paths): the
    compressed chunks travel from every location, and the batches equal local reads."""
    ds = StoreDataset(f"latency://{full_store}")
    local = StoreDataset(full_store)
    sampler = EpochBatchSampler(len(ds), 12, seed=3, drop_last=False)
    loader = BatchLoader(
        ds, sampler, device="cpu", num_workers=workers, transport=transport, normalize=False
    )
    assert loader.transport == ("compressed" if transport == "auto" else transport)
    got = list(loader)
    loader.close()
    assert sum(len(b["index"]) for b in got) == len(ds)
    for b in got:
        ref = direct(local, b["index"].numpy())
        assert np.array_equal(b["raster"].numpy(), ref["raster"])
        assert np.array_equal(b["future_xy"].numpy(), ref["future_xy"])


def test_loader_auto_uses_compressed_chunks_for_local_stores(small_store) -> None:
    ds = StoreDataset(small_store)
    loader = BatchLoader(ds, EpochBatchSampler(len(ds), 4), device="cpu")
    assert loader.transport == "compressed"


def test_loader_normalize_transpose_and_subset_indices(small_store, small_val_store) -> None:
    ds = StoreDataset([small_store, small_val_store]).subsample(0.5, seed=1)
    sampler = EpochBatchSampler(len(ds), 5, seed=2, drop_last=True)
    raw = list(BatchLoader(ds, sampler, device="cpu", normalize=False))
    f = list(BatchLoader(ds, sampler, device="cpu", transpose_hw=True, background=False))
    assert len(raw) == len(f) == len(ds) // 5
    for r, x in zip(raw, f):
        assert torch.equal(r["index"], x["index"])
        assert x["raster"].dtype == torch.float32
        assert torch.equal(x["raster"], r["raster"].transpose(-1, -2).float() / 255)
        assert set(r["index"].tolist()) <= set(ds.indices.tolist())


def test_loader_mirror_augmentation(small_store) -> None:
    ds = StoreDataset(small_store)
    sampler = EpochBatchSampler(len(ds), 8, seed=0)
    plain = list(BatchLoader(ds, sampler, device="cpu", normalize=False))
    runs = [
        list(BatchLoader(ds, sampler, device="cpu", normalize=False, mirror_p=0.5, seed=s))
        for s in (1, 1, 2)
    ]
    flipped = 0
    for p, m in zip(plain, runs[0]):
        for n in range(len(p["index"])):
            same = torch.equal(m["raster"][n], p["raster"][n])
            if not same:
                flipped += 1
                assert torch.equal(m["raster"][n], p["raster"][n].flip(-2))
                assert torch.equal(m["future_xy"][n, :, 1], -p["future_xy"][n, :, 1])
            else:
                assert torch.equal(m["future_xy"][n], p["future_xy"][n])
    assert 0 < flipped < sum(len(p["index"]) for p in plain)
    assert all(torch.equal(a["raster"], b["raster"]) for a, b in zip(runs[0], runs[1]))
    assert not all(torch.equal(a["raster"], b["raster"]) for a, b in zip(runs[0], runs[2]))


def test_mirror_flips_depend_on_the_sample_not_on_batching_or_rank(small_store) -> None:
    ds = StoreDataset(small_store)

    def flips(batch_size: int, rank: int = 0, world_size: int = 1) -> dict[int, bool]:
        sampler = EpochBatchSampler(
            len(ds), batch_size, seed=0, drop_last=False, rank=rank, world_size=world_size
        )
        plain = BatchLoader(ds, sampler, device="cpu", normalize=False)
        mirrored = BatchLoader(ds, sampler, device="cpu", normalize=False, mirror_p=0.5, seed=7)
        out = {}
        for p, m in zip(plain, mirrored):
            for n, i in enumerate(p["index"].tolist()):
                out[i] = not torch.equal(p["raster"][n], m["raster"][n])
        return out

    one = flips(8)
    assert 0 < sum(one.values()) < len(one)
    assert flips(3) == one  # another batch size
    ranks = {**flips(4, rank=0, world_size=2), **flips(4, rank=1, world_size=2)}
    assert ranks == one  # two ranks together flip exactly what one process flips


def test_pack_masks_lossless_for_any_values() -> None:
    rng = np.random.default_rng(0)
    raster = (rng.random((3, 6, 9, 7)) < 0.3).astype(np.uint8) * 255  # 63 px: not /8
    raster[:, 0] = rng.integers(0, 256, (3, 9, 7))  # dense channel
    raster[1, 4, 2, 3] = 7  # one odd value makes channel 4 dense for this batch
    packed = pack_masks(raster)
    assert packed["dense_ch"].tolist() == [0, 4]
    assert packed["bits_ch"].tolist() == [1, 2, 3, 5]
    assert np.array_equal(unpack_masks(packed, "cpu").numpy(), raster)
    # the torch implementation that runs on a GPU, here on the CPU
    assert np.array_equal(unpack_masks_torch(packed, torch.device("cpu")).numpy(), raster)


def test_workers_get_no_fields_or_handles(small_store) -> None:
    ds = StoreDataset(small_store)
    loader = BatchLoader(ds, EpochBatchSampler(len(ds), 4), device="cpu", num_workers=1)
    blob = pickle.dumps(loader._source)  # what a spawned worker receives
    assert len(blob) < 200_000
    clone = pickle.loads(blob)
    assert all(not s._fds for s in clone.rasters.stores)


def test_the_old_name_of_the_store_dataset_imports_with_a_warning() -> None:
    import motioncnn_model.dataset as dataset

    with pytest.warns(DeprecationWarning, match="StoreDataset"):
        old = dataset.MotionDataset
    assert old is dataset.StoreDataset
    with pytest.raises(AttributeError):
        dataset.NoSuchDataset  # noqa: B018
