"""Training from TFRecord shards: samples rasterized in the loader are the converted
store's, byte for byte; the scene-grouped order is seeded, resumable and independent of
workers and ranks; frame augmentation keeps raster and targets consistent; bad shards
fail clearly or are skipped; the CLI trains and predicts from shards."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from motioncnn_model.augment import FrameAugment  # noqa: E402
from motioncnn_model.config import TrainConfig  # noqa: E402
from motioncnn_model.dataset import StoreDataset  # noqa: E402
from motioncnn_model.inputs import open_dataset  # noqa: E402
from motioncnn_model.loader import BatchLoader  # noqa: E402
from motioncnn_model.sampler import EpochBatchSampler  # noqa: E402
from motioncnn_model.shard_dataset import ShardDataset  # noqa: E402
from motioncnn_model.train import Trainer  # noqa: E402
from rasterkit import shard_index  # noqa: E402
from rasterkit.convert import ConvertOptions, convert  # noqa: E402
from rasterkit.errors import CorruptRecordError  # noqa: E402
from rasterkit.frame import local_to_world  # noqa: E402
from rasterkit.options import from_values  # noqa: E402
from rasterkit.presets import PRESETS, RasterSpec, get_preset  # noqa: E402
from rasterkit.scene import N_HISTORY  # noqa: E402
from rasterkit.shard_index import ShardIndexError  # noqa: E402
from rasterkit.shard_samples import ShardSamples, open_shards  # noqa: E402
from rasterkit.store import open_store  # noqa: E402
from rasterkit.womd import corrupt_shard, iter_records, make_example, write_records  # noqa: E402
from rasterkit_cli.motioncnn import main  # noqa: E402

# ------------------------------------------------------------------------- fixtures


@pytest.fixture(autouse=True)
def _private_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every test indexes into a cache of its own (never the user's)."""
    monkeypatch.setenv(shard_index.CACHE_ENV, str(tmp_path / "index-cache"))


@pytest.fixture
def config(small_store: str) -> Any:
    """A TrainConfig for a short CPU run on the small store, as a factory (out,
    **overrides by option name)."""

    def make(out: Path, **kw: Any) -> TrainConfig:
        base: dict[str, Any] = {
            "train": [small_store],
            "out": str(out),
            "backbone": "test_resnet",
            "batch_size": 8,
            "steps": 4,
            "val_every": 0,
            "checkpoint_every": 2,
            "log_every": 1,
            "workers": 0,
            "device": "cpu",
            "mirror_p": 0.5,
            "seed": 3,
            "tensorboard": False,
            "progress": False,
        }
        return from_values(TrainConfig, {**base, **kw})

    return make


@pytest.fixture
def one_thread() -> Any:
    """torch on one thread, so that float reductions agree between runs."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def options_of(store_path: str) -> ConvertOptions:
    """The conversion options a store was written with (spec and selection)."""
    store = open_store(store_path)
    return ConvertOptions(
        spec=RasterSpec.from_dict(store.raster_spec),
        selection=store.attrs["options"]["selection"],
    )


def shards_of(store_path: str) -> list[str]:
    """The synthetic shards a conftest store was converted from."""
    return list(open_store(store_path).attrs["options"]["inputs"])


def same_value(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray):
        return (
            isinstance(b, np.ndarray)
            and a.dtype == b.dtype
            and a.shape == b.shape
            and a.tobytes() == b.tobytes()
        )
    return type(a) is type(b) and a == b


def assert_identical(store_path: str, samples: ShardSamples) -> None:
    """Every sample, every small field and every scene of the store, byte for byte."""
    store = open_store(store_path)
    assert len(samples) == len(store) and samples.n_scenes == store.n_scenes
    assert samples.channel_names == store.channel_names
    assert samples.raster_spec == store.raster_spec
    for i in range(len(store)):
        want, got = store[i], samples[i]
        assert want.keys() == got.keys()
        bad = [k for k in want if not same_value(want[k], got[k])]
        assert not bad, f"sample {i}: {bad}"
    want_f, got_f = store.sample_fields, samples.sample_fields
    assert want_f.keys() == got_f.keys()
    assert all(same_value(want_f[k], got_f[k]) for k in want_f)
    for g in range(store.n_scenes):
        want, got = store.get_scene(g), samples.get_scene(g)
        assert want.keys() == got.keys()
        assert all(same_value(want[k], got[k]) for k in want), f"scene {g}"


def loader(ds: Any, sampler: EpochBatchSampler, **kw: Any) -> BatchLoader:
    return BatchLoader(ds, sampler, device="cpu", normalize=False, **kw)


def drain(batches: Any) -> list[dict[str, np.ndarray]]:
    return [{k: v.numpy().copy() for k, v in b.items()} for b in batches]


# --------------------------------------------------------------- byte identity


def test_synthetic_shards_equal_the_converted_store(small_store: str) -> None:
    samples = open_shards(shards_of(small_store), options_of(small_store))
    assert_identical(small_store, samples)


@pytest.mark.parametrize(
    ("preset", "selection"),
    [("motioncnn", "all"), ("motioncnn-reference", "tracks_to_predict")],
)
def test_synthetic_shards_equal_the_store_in_other_modes(
    small_store: str, tmp_path: Path, preset: str, selection: str
) -> None:
    spec = dataclasses.replace(get_preset(preset), geometry=options_of(small_store).spec.geometry)
    options = ConvertOptions(spec=spec, selection=selection)
    out = str(tmp_path / "other.zarr")
    convert(shards_of(small_store), out, options)
    assert_identical(out, open_shards(shards_of(small_store), options))


def test_scenario_proto_shards_equal_the_converted_store(small_store: str, tmp_path: Path) -> None:
    from rasterkit.womd.synthetic_scenario import write_scenario_shard

    shard = write_scenario_shard(tmp_path / "scenario.tfrecord-00000-of-00001", 2, seed=5)
    options = options_of(small_store)
    out = str(tmp_path / "scenario.zarr")
    convert([shard], out, options)
    samples = open_shards([shard], options)
    assert samples.indexes[0].format == "scenario"
    assert_identical(out, samples)


@pytest.mark.real
def test_real_record_equals_the_converted_store(real_store: str, real_record: Path) -> None:
    assert_identical(real_store, open_shards([str(real_record)], options_of(real_store)))


@pytest.mark.real
def test_real_record_all_agents_equals_the_converted_store(
    real_record: Path, tmp_path: Path
) -> None:
    options = ConvertOptions(spec=get_preset("motioncnn"), selection="all")
    out = str(tmp_path / "real-all.zarr")
    convert([str(real_record)], out, options)
    assert_identical(out, open_shards([str(real_record)], options))


@pytest.mark.parametrize(("workers", "transport"), [(0, "raw"), (2, "raw"), (2, "packed")])
def test_loader_batches_equal_store_batches(small_store: str, workers: int, transport: str) -> None:
    shards = ShardDataset.open(shards_of(small_store), options_of(small_store))
    store = StoreDataset(small_store)
    sampler = EpochBatchSampler(len(shards), 5, seed=2, groups=shards.sample_groups())
    sampler.set_epoch(3)
    seen = []
    for b in drain(loader(shards, sampler, num_workers=workers, transport=transport)):
        want = store.read_batch(b["index"])
        for k in ("raster", "future_xy", "future_valid"):
            assert same_value(b[k], want[k]), k
        meta = store.metadata(b["index"])
        assert same_value(b["current_xy"], meta["current_xy"])
        assert same_value(b["yaw"], meta["yaw"])
        seen.extend(b["index"].tolist())
    assert len(seen) == len(set(seen)) == sampler.batches_per_epoch() * 5


def test_raw_buffers_are_reused_once_released() -> None:
    from motioncnn_model.transport import SharedRing

    ring = SharedRing(0, 2, 4, (2, 3, 3))
    a, token_a = ring.take(4)
    b, _ = ring.take(3)
    assert a.data_ptr() != b.data_ptr()
    ring.release(token_a, a)
    again, _ = ring.take(2)  # slot 0 again, released: the same memory
    assert again.data_ptr() == a.data_ptr() and again.shape[0] == 2
    fresh, _ = ring.take(4)  # slot 1: never released, so not overwritten
    assert fresh.data_ptr() != b.data_ptr()


# ----------------------------------------------------------------------- the index


def test_index_is_cached_and_follows_the_shard(
    small_store: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    src = tmp_path / "src"
    src.mkdir()
    for s in shards_of(small_store):
        shutil.copy(s, src)
    options = options_of(small_store)
    calls: list[str] = []
    real_pass = shard_index._parse_pass
    monkeypatch.setattr(shard_index, "_parse_pass", lambda s, o: calls.append(s) or real_pass(s, o))
    first = open_shards(str(src), options)
    assert len(calls) == 2
    again = open_shards(str(src), options)
    assert len(calls) == 2  # both parsed indexes came from the cache
    assert all(not any(ix.seconds.values()) for ix in again.indexes)
    assert same_value(first.sample_fields["future_xy"], again.sample_fields["future_xy"])
    for ix in first.indexes:  # the framing pass: where records start
        records = [len(p) for _, p in iter_records(ix.source)]
        assert np.diff(ix.offsets).tolist() == [n + 16 for n in records]
    cache = Path(os.environ[shard_index.CACHE_ENV]) / "shard-index"
    assert len(list(cache.glob("*/offsets.npy"))) == 2
    other = dataclasses.replace(options, selection="all")
    open_shards(str(src), other)
    assert len(calls) == 4  # another selection: parsed again, the offsets reused
    assert len(list(cache.glob("*/samples-*.npz"))) == 4
    shard = first.sources[0]
    os.utime(shard, ns=(0, os.stat(shard).st_mtime_ns + 10**9))
    open_shards(str(src), options)
    assert calls[-1] == shard and len(calls) == 5  # the touched shard only


@pytest.mark.slow
def test_index_can_be_made_in_parallel(small_store: str, tmp_path: Path) -> None:
    options = options_of(small_store)
    serial = open_shards(shards_of(small_store), options, cache_dir=tmp_path / "a")
    parallel = open_shards(shards_of(small_store), options, cache_dir=tmp_path / "b", workers=2)
    for k, v in serial.sample_fields.items():
        assert same_value(v, parallel.sample_fields[k]), k


# ----------------------------------------------------------------------- the order


def grouped(n_scenes: int, per_scene: int, seed: int = 0) -> np.ndarray:
    sizes = np.random.default_rng(seed).integers(1, per_scene + 1, n_scenes)
    return np.repeat(np.arange(n_scenes), sizes)


def test_grouped_order_is_seeded_and_keeps_scenes_together() -> None:
    groups = grouped(40, 9)
    n = len(groups)
    s = EpochBatchSampler(n, 8, seed=5, groups=groups, window=3, drop_last=False)
    order = np.concatenate(s.batches(0))
    assert sorted(order.tolist()) == list(range(n))
    assert np.array_equal(order, np.concatenate(s.batches(0)))
    assert not np.array_equal(order, np.concatenate(s.batches(1)))
    other_seed = EpochBatchSampler(n, 8, seed=6, groups=groups, window=3, drop_last=False)
    assert not np.array_equal(order, np.concatenate(other_seed.batches(0)))
    for b in s.batches(0):  # a batch lists its scenes one after the other
        scenes = groups[b]
        assert len(np.unique(scenes)) == len(np.flatnonzero(np.diff(scenes))) + 1
    windows = s.windows(0)
    assert [len(w) for w in windows[:-1]] == [3] * (len(windows) - 1)
    assert np.array_equal(np.concatenate([np.concatenate(w) for w in windows]), order)
    assert [len(w) for w in s.windows(0, start=4)][:2] == [2, 3]  # resumed mid-window
    scene_windows: dict[int, set[int]] = {}
    for k, w in enumerate(windows):
        for g in np.unique(groups[np.concatenate(w)]).tolist():
            scene_windows.setdefault(g, set()).add(k)
    assert max(len(v) for v in scene_windows.values()) <= 2  # cut by a boundary at most


@pytest.mark.parametrize("drop_last", [True, False])
def test_grouped_order_is_the_same_on_any_number_of_ranks(drop_last: bool) -> None:
    groups = grouped(30, 7, seed=1)
    n, b, world = len(groups), 4, 3
    kw: dict[str, Any] = {"seed": 2, "groups": groups, "window": 2, "drop_last": drop_last}
    single = EpochBatchSampler(n, b * world, **kw).batches(4)
    ranks = [
        EpochBatchSampler(n, b, rank=r, world_size=world, **kw).batches(4) for r in range(world)
    ]
    if drop_last:
        assert {len(r) for r in ranks} == {len(single)}
    for k, whole in enumerate(single):
        parts = [r[k] for r in ranks if k < len(r)]
        assert np.array_equal(np.concatenate(parts), whole)
    if not drop_last:
        everything = np.concatenate([np.concatenate(r) for r in ranks])
        assert sorted(everything.tolist()) == list(range(n))


def test_order_and_batches_do_not_depend_on_workers(small_store: str) -> None:
    ds = ShardDataset.open(shards_of(small_store), options_of(small_store))
    runs = []
    for workers in (0, 1, 2):
        sampler = EpochBatchSampler(len(ds), 4, seed=7, groups=ds.sample_groups(), window=2)
        sampler.set_epoch(1)
        runs.append(drain(loader(ds, sampler, num_workers=workers, transport="raw")))
    for other in runs[1:]:
        assert len(other) == len(runs[0])
        for a, b in zip(runs[0], other):
            assert all(same_value(a[k], b[k]) for k in a)


def test_resume_mid_epoch_gives_the_same_batches(small_store: str) -> None:
    ds = ShardDataset.open(shards_of(small_store), options_of(small_store))
    sampler = EpochBatchSampler(len(ds), 3, seed=1, groups=ds.sample_groups(), window=3)
    sampler.set_epoch(2)
    whole = drain(loader(ds, sampler, num_workers=1, rotate_deg=10, shift_m=1.0))
    sampler.set_epoch(2, start=4)  # inside the second window
    tail = drain(loader(ds, sampler, num_workers=2, rotate_deg=10, shift_m=1.0))
    assert len(tail) == len(whole) - 4
    for a, b in zip(whole[4:], tail):
        assert all(same_value(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_training_from_shards_resumes_to_the_same_weights(
    small_store: str, tmp_path: Path, config: Any, one_thread: Any
) -> None:
    kw = {
        "train": shards_of(small_store),
        "preset": "test-64",
        "steps": 6,
        "checkpoint_every": 3,
        "aug_rotate": 15.0,
        "aug_shift": 0.5,
        "shuffle_window": 2,
        "batch_size": 4,
    }
    with _test_preset(small_store):
        Trainer(config(tmp_path / "whole", **kw)).fit()
        Trainer(config(tmp_path / "split", **{**kw, "steps": 3})).fit()
        Trainer(config(tmp_path / "split", **kw), resume=True).fit()
    a = torch.load(tmp_path / "whole" / "last.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "split" / "last.pt", weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)


# ---------------------------------------------------------------- augmentation


def test_augmented_targets_map_back_to_the_same_world_points(small_store: str) -> None:
    ds = ShardDataset.open(shards_of(small_store), options_of(small_store))
    sampler = EpochBatchSampler(len(ds), 6, seed=0, groups=ds.sample_groups())
    sampler.set_epoch(1)
    plain = drain(loader(ds, sampler))
    moved = drain(loader(ds, sampler, rotate_deg=30.0, shift_m=2.0, seed=4))
    fields = ds.fields
    for b in moved:
        for n, g in enumerate(b["index"].tolist()):
            scene = ds.shards.get_scene(int(fields["global_scene_index"][g]))
            slot = int(fields["agent_slot"][g])
            world = scene["gt_trajectory"][slot, N_HISTORY:, :2]
            valid = b["future_valid"][n]
            back = local_to_world(
                b["future_xy"][n][None], b["current_xy"][n][None], b["yaw"][n][None]
            )
            np.testing.assert_allclose(back[0][valid], world[valid], atol=2e-3)
            assert not np.allclose(b["future_xy"][n][valid], fields["future_xy"][g][valid])
    for a, b in zip(plain, moved):  # the same samples, drawn from other frames
        assert np.array_equal(a["index"], b["index"])
        assert all(not np.array_equal(x, y) for x, y in zip(a["raster"], b["raster"]))
    # the frame moved by about the drawn amounts
    turn, shift = FrameAugment(30.0, 2.0, 4).draws(1, moved[0]["index"])
    dyaw = moved[0]["yaw"] - fields["yaw"][moved[0]["index"]]
    np.testing.assert_allclose(np.angle(np.exp(1j * (dyaw - turn))), 0, atol=1e-5)
    assert np.abs(turn).max() <= np.radians(30) and np.abs(shift).max() <= 2.0


def test_augmentation_off_is_byte_identical_and_draws_are_per_sample(small_store: str) -> None:
    ds = ShardDataset.open(shards_of(small_store), options_of(small_store))
    store = StoreDataset(small_store)
    s1 = EpochBatchSampler(len(ds), 4, seed=0, groups=ds.sample_groups(), window=1)
    s2 = EpochBatchSampler(len(ds), 7, seed=9, groups=ds.sample_groups(), window=2)
    off = drain(loader(ds, s1, rotate_deg=0.0, shift_m=0.0))
    for b in off:
        assert same_value(b["raster"], store.read_batch(b["index"])["raster"])
    by_index: dict[int, np.ndarray] = {}
    for sampler in (s1, s2):  # other batches, other windows: the same draw per sample
        sampler.set_epoch(5)
        for b in drain(loader(ds, sampler, rotate_deg=20.0, shift_m=1.0, seed=3)):
            for n, g in enumerate(b["index"].tolist()):
                if g in by_index:
                    assert same_value(by_index[g], b["raster"][n])
                by_index[g] = b["raster"][n]
    assert len(by_index) > 10


def test_augmentation_needs_shards(small_store: str) -> None:
    store = StoreDataset(small_store)
    with pytest.raises(ValueError, match="shard input"):
        loader(store, EpochBatchSampler(len(store), 4), rotate_deg=5.0)


# --------------------------------------------------------------------- bad shards


@pytest.fixture
def good_shards(small_store: str, tmp_path: Path) -> list[str]:
    out = tmp_path / "good"
    out.mkdir()
    return [shutil.copy(s, out) for s in shards_of(small_store)]


def test_broken_framing_names_the_shard_and_record(good_shards: list[str], tmp_path: Path) -> None:
    bad = str(tmp_path / "bad" / "training.tfrecord-00009-of-00010")
    os.makedirs(os.path.dirname(bad))
    corrupt_shard(good_shards[0], bad, "truncate_payload", record=1)
    for skip in (False, True):  # broken framing is never skipped
        options = ConvertOptions(spec=get_preset("motioncnn"), skip_bad_records=skip)
        with pytest.raises(ShardIndexError, match=rf"{bad} record 1: truncated record"):
            open_shards([*good_shards, bad], options)


def test_bad_record_fails_or_is_counted_as_convert_does(
    good_shards: list[str], tmp_path: Path, small_store: str
) -> None:
    records = [p for _, p in iter_records(good_shards[0])]
    bad = str(tmp_path / "bad.tfrecord")
    write_records(bad, [records[0], make_example(1, drop=["state/current/x"]), records[1]])
    spec = options_of(small_store).spec
    with pytest.raises(ShardIndexError, match=rf"{bad} record 1: .*state/current/x"):
        open_shards([bad], ConvertOptions(spec=spec))
    options = ConvertOptions(spec=spec, skip_bad_records=True)
    samples = open_shards([bad], options)
    assert samples.skipped["bad record (MissingFeatureError)"] == 1
    out = str(tmp_path / "skipped.zarr")
    convert([bad], out, options)
    assert_identical(out, samples)


@pytest.mark.slow
def test_a_failing_worker_stops_the_run_with_its_message(good_shards: list[str]) -> None:
    ds = ShardDataset.open(good_shards, ConvertOptions(spec=get_preset("motioncnn")))
    shard = good_shards[1]
    stat = os.stat(shard)
    offsets = ds.shards.indexes[1].offsets
    data = bytearray(Path(shard).read_bytes())
    data[int(offsets[1]) + 40] ^= 0xFF  # record 1's payload, same size
    Path(shard).write_bytes(bytes(data))
    os.utime(shard, ns=(stat.st_atime_ns, stat.st_mtime_ns))  # undetectable by its stamp
    sampler = EpochBatchSampler(len(ds), 4, shuffle=False, drop_last=False)
    with pytest.raises(CorruptRecordError, match=rf"{shard} record 1: bad payload CRC"):
        drain(loader(ds, sampler, num_workers=2, timeout=120))
    os.utime(shard, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    with pytest.raises(Exception, match="changed since it was indexed"):
        drain(loader(ds, sampler, num_workers=1, timeout=120))


# ------------------------------------------------------------------ command line


class _test_preset:
    """The default preset at the geometry of a conftest store, registered as
    ``test-64`` while the block runs (the command line names presets)."""

    def __init__(self, store_path: str) -> None:
        self.spec = dataclasses.replace(options_of(store_path).spec, name="test-64")

    def __enter__(self) -> None:
        PRESETS["test-64"] = self.spec

    def __exit__(self, *exc: object) -> None:
        PRESETS.pop("test-64", None)


def run_cli(args: list[str]) -> str:
    from click.testing import CliRunner

    r = CliRunner().invoke(main, args, catch_exceptions=False)
    assert r.exit_code == 0, r.output
    return r.output


@pytest.mark.slow
def test_cli_trains_predicts_and_evaluates_from_shards(
    small_store: str, tmp_path: Path, one_thread: Any
) -> None:
    src = str(Path(shards_of(small_store)[0]).parent)
    run = tmp_path / "run"
    common = ["--backbone", "test_resnet", "--batch-size", "4", "--device", "cpu"]
    with _test_preset(small_store):
        run_cli(["train", "--train", src, "--val", src, "-o", str(run), *common,
                 "--preset", "test-64", "--steps", "2", "--workers", "1", "--aug-rotate", "10",
                 "--no-tensorboard", "--no-progress", "--val-every", "0"])  # fmt: skip
        cfg = json.loads((run / "config.json").read_text())
        options = cfg["options"]
        assert options["data"]["preset"] == "test-64" and options["augment"]["aug_rotate"] == 10
        spec = {**cfg["resolved"]["raster_spec"], "preset": "motioncnn"}  # renamed, same spec
        assert spec == open_store(small_store).raster_spec
        (prov,) = cfg["stores"]["train"]
        assert prov["kind"] == "shards" and prov["attrs"]["raster"]["preset"] == "test-64"
        assert len(prov["attrs"]["sources"]) == 2
        ckpt = str(run / "last.pt")
        # the spec comes from the checkpoint's run: no --preset here
        run_cli(["predict", "--store", src, "--checkpoint", ckpt, "-o", str(tmp_path / "s.npz"),
                 "--workers", "1", "--device", "cpu"])  # fmt: skip
    run_cli(["predict", "--store", small_store, "--checkpoint", ckpt,
             "-o", str(tmp_path / "z.npz"), "--workers", "0", "--device", "cpu"])  # fmt: skip
    from_shards, from_store = np.load(tmp_path / "s.npz"), np.load(tmp_path / "z.npz")
    for k in from_store.files:
        assert same_value(from_shards[k], from_store[k]), k
    table = run_cli(["evaluate", "--store", src, "--predictions", str(tmp_path / "s.npz")])
    assert "2 shards" in table  # what was indexed, then the metrics
    want = run_cli(["evaluate", "--store", small_store, "--predictions", str(tmp_path / "z.npz")])
    assert table[table.index("breakdown") :] == want[want.index("breakdown") :]


def test_store_input_refuses_shard_options(small_store: str, tmp_path: Path, config: Any) -> None:
    with pytest.raises(ValueError, match="--aug-rotate applies to TFRecord shard input"):
        Trainer(config(tmp_path / "r", aug_rotate=5.0))


def test_open_dataset_tells_stores_from_shards(small_store: str) -> None:
    assert isinstance(open_dataset(small_store), StoreDataset)
    assert isinstance(open_dataset(shards_of(small_store), options_of(small_store)), ShardDataset)
    with pytest.raises(ValueError, match="not both"):
        open_dataset([small_store, *shards_of(small_store)])


def test_config_declares_the_conversion_options_once() -> None:
    from rasterkit.options import declared_options
    from rasterkit.presets import SpecOptions

    train = {d.name: d for d in declared_options(TrainConfig)}
    for cls, exclude in (
        (SpecOptions, ()),
        (ConvertOptions, ("spec", "raster_codec", "shard_samples")),
    ):
        for d in declared_options(cls, exclude=exclude):
            assert train[d.name].default == d.default
            assert train[d.name].long_flag == d.long_flag
            assert train[d.name].spec.help.endswith(d.spec.help)
