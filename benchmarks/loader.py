"""Loader throughput: uint8 batches of 48 in random order, samples/s, side by side.

Rows (all measured in the same run, round-robin, on the same samples):

* ``npz per sample``: the authors' layout, one ``np.savez_compressed`` file per sample
  (``raster`` (H, W, C) and the targets), loaded with ``np.load`` in one process and
  stacked into (48, C, H, W) uint8 batches; also with uncompressed ``np.savez``.
* ``store[i]``: the rasterkit store read one sample at a time (its fast shard path).
* ``BatchLoader`` over the store with 0, 1 and 2 worker processes for each transport:
  ``compressed``
  (workers read compressed chunks, the main process decodes them with threads; the
  default), ``packed`` (workers decode and bit-pack 0/255 channels) and ``raw`` (workers
  hand over full uint8 batches). Batches are delivered as uint8 CPU tensors, targets
  included, decoded into reused host buffers as on the GPU path (where they are pinned
  buffers that are then copied to the device); one row shows fresh buffers instead. For
  ``packed`` the CPU rows include unpacking on the CPU; on a GPU that runs on the device,
  so the rows "packed, to main process" show what the host side delivers then.
* ``BatchLoader`` over the *TFRecord shard* the store was converted from
  (:class:`~motioncnn_model.shard_dataset.ShardDataset`: the workers rasterize every
  batch with the conversion's code), in the scene-grouped order of training
  (``--shuffle-window``, default 4), with 0, 1, 2... workers (``--shard-workers``) and
  the ``raw`` and ``packed`` transports: the rate per worker is the figure that counts.
  The index pass (framing + parsing, no rasterizing) is timed apart, cold and cached.

The store: the real WOMD record converted in ``--select all`` mode (73 samples; or
``--select tracks_to_predict``: 8), replicated ``--copies`` times into one temporary
shard, default preset; synthetic shards where the record is absent (or with
``--synthetic``). Files are in the page cache after the warm-up
pass, for every method alike. Rates are wall-clock samples/s: best and median of
``--rounds`` rounds, each running every row once; the machine may be shared, so compare
rows of one run. Usage::

    python benchmarks/loader.py [--copies 12] [--rounds 5] [--batches 16] [--select all]
        [--shard-workers 0 1 2] [--no-npz]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from motioncnn_model.dataset import SampleDataset, StoreDataset
from motioncnn_model.loader import BatchLoader
from motioncnn_model.sampler import EpochBatchSampler
from motioncnn_model.shard_dataset import ShardDataset
from rasterkit.convert import ConvertOptions, convert
from rasterkit.presets import get_preset
from rasterkit.store import open_store
from rasterkit.womd import iter_records, write_example_dataset, write_records

DEFAULT_REAL = Path(__file__).resolve().parents[2] / "shared/womd/motion_data_one_example.tfrecord"
BATCH = 48


def make_store(tmp: Path, args: argparse.Namespace) -> tuple[str, list[str], ConvertOptions, str]:
    """Write the benchmark shard(s) and convert them; returns (store path, shards,
    options, description)."""
    out = str(tmp / "bench.zarr")
    options = ConvertOptions(spec=get_preset("motioncnn"), selection=args.select)
    if args.real.is_file() and not args.synthetic:
        records = [payload for _, payload in iter_records(str(args.real))]
        shard = tmp / "real.tfrecord"
        write_records(str(shard), records * args.copies)
        shards = [str(shard)]
        what = f"real WOMD record, --select {args.select}, x{args.copies}"
    else:
        shards = write_example_dataset(tmp / "src", n_shards=2, scenarios_per_shard=args.scenarios)
        what = f"synthetic WOMD shards (2 x {args.scenarios} scenarios), --select {args.select}"
    convert(shards, out, options, workers=1)
    return out, shards, options, what


def open_shard_dataset(shards: list[str], options: ConvertOptions, tmp: Path) -> ShardDataset:
    """The shard dataset, its index made in a fresh cache and then read from it (both
    timed on stderr)."""
    cache = tmp / "index-cache"
    t0 = time.perf_counter()
    ShardDataset.open(shards, options, cache_dir=cache)
    t1 = time.perf_counter()
    ds = ShardDataset.open(shards, options, cache_dir=cache)
    t2 = time.perf_counter()
    records = sum(ix.records for ix in ds.shards.indexes)
    sys.stderr.write(
        f"index of {records} records, {len(ds)} samples: {1e3 * (t1 - t0) / records:.2f} ms "
        f"a record cold (framing + parsing), {1e3 * (t2 - t1):.0f} ms in all from the cache\n"
    )
    return ds


def write_npz(store_path: str, directory: Path, compressed: bool) -> list[str]:
    """One .npz per sample, like the authors' prerender (raster as (H, W, C))."""
    directory.mkdir()
    store = open_store(store_path)
    save = np.savez_compressed if compressed else np.savez
    files = []
    for i in range(len(store)):
        s = store[i]
        path = str(directory / f"{i:06d}.npz")
        save(
            path,
            raster=s["raster"].transpose(1, 2, 0),
            gt_marginal=s["future_xy"],
            future_val_marginal=s["future_valid"],
            object_id=s["object_id"],
            yaw=s["yaw"],
            shift=s["current_xy"],
        )
        files.append(path)
    return files


def batch_orders(n: int, batches: int, seed: int) -> Iterator[np.ndarray]:
    """``batches`` random batches of 48 (a fresh permutation per pass)."""
    rng = np.random.default_rng(seed)
    done = 0
    while True:
        perm = rng.permutation(n)
        for i in range(0, n - BATCH + 1, BATCH):
            yield perm[i : i + BATCH]
            done += 1
            if done == batches:
                return


def npz_runner(files: list[str], batches: int) -> Callable[[int], int]:
    def run(seed: int) -> int:
        count = 0
        for idx in batch_orders(len(files), batches, seed):
            rasters, xy, valid = [], [], []
            for i in idx.tolist():
                with np.load(files[i]) as d:
                    rasters.append(d["raster"].transpose(2, 0, 1))
                    xy.append(d["gt_marginal"])
                    valid.append(d["future_val_marginal"])
            batch = np.stack(rasters)
            np.stack(xy), np.stack(valid)
            count += len(batch)
        return count

    return run


def store_runner(store_path: str, batches: int) -> Callable[[int], int]:
    store = open_store(store_path)

    def run(seed: int) -> int:
        count = 0
        for idx in batch_orders(len(store), batches, seed):
            samples = [store[int(i)] for i in idx]
            batch = np.stack([s["raster"] for s in samples])
            np.stack([s["future_xy"] for s in samples])
            count += len(batch)
        return count

    return run


def loader_runner(
    ds: SampleDataset,
    batches: int,
    transport: str,
    workers: int,
    reuse: bool = True,
    window: int = 4,
) -> tuple[Callable[[int], int], BatchLoader]:
    """Batches as training gets them (its sampler: random for stores, scene-grouped
    with ``window`` for shards)."""
    sampler = EpochBatchSampler(len(ds), BATCH, seed=0, groups=ds.sample_groups(), window=window)
    loader = BatchLoader(
        ds,
        sampler,
        device="cpu",
        num_workers=workers,
        transport=transport,
        normalize=False,
        reuse_buffers=reuse,
    )
    per_epoch = sampler.batches_per_epoch()

    def run(seed: int) -> int:
        count, epoch = 0, seed * 1000
        while count < batches * BATCH:
            sampler.set_epoch(epoch)
            for n, b in enumerate(loader):
                count += int(b["raster"].shape[0])
                if count >= batches * BATCH:
                    break
                if n + 1 == per_epoch:
                    break
            epoch += 1
        return count

    return run, loader


def payload_runner(
    ds: SampleDataset, batches: int, workers: int, window: int = 4
) -> tuple[Callable[[int], int], BatchLoader]:
    """Packed batches as they reach the main process (on a GPU the unpacking then runs
    on the device, so this is the host-side cost of the packed transport)."""
    sampler = EpochBatchSampler(len(ds), BATCH, seed=0, groups=ds.sample_groups(), window=window)
    loader = BatchLoader(ds, sampler, device="cpu", num_workers=workers, transport="packed")
    per_epoch = sampler.batches_per_epoch()

    def run(seed: int) -> int:
        count, epoch = 0, seed * 1000
        while count < batches * BATCH:
            sampler.set_epoch(epoch)
            n = 0
            for payloads in loader._loader:  # one work item: a window of batches
                for payload in payloads:
                    count += len(payload["index"])
                    n += 1
                if count >= batches * BATCH or n >= per_epoch:
                    break
            epoch += 1
        return count

    return run, loader


Row = tuple[str, str, Callable[[int], int]]


def arguments() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--real", type=Path, default=DEFAULT_REAL, help="the real WOMD record")
    p.add_argument("--copies", type=int, default=12, help="replications of the real record")
    p.add_argument("--synthetic", action="store_true", help="use synthetic shards")
    p.add_argument("--scenarios", type=int, default=8, help="synthetic scenarios per shard")
    p.add_argument("--batches", type=int, default=16, help="batches of 48 per row and round")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--transports", nargs="+", default=["compressed", "packed", "raw"])
    p.add_argument("--select", default="all", choices=["all", "tracks_to_predict"])
    p.add_argument("--shard-workers", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--shard-transports", nargs="+", default=["raw", "packed"])
    p.add_argument("--shuffle-window", type=int, default=4, help="shard order: batches/window")
    p.add_argument("--no-npz", action="store_true", help="leave out the npz rows")
    return p.parse_args()


def npz_rows(store_path: str, tmp: Path, args: argparse.Namespace) -> tuple[list[Row], str]:
    """The authors' layout (one .npz per sample), and the bytes a sample takes in it."""
    if args.no_npz:
        return [], ""
    n = len(open_store(store_path))
    npz_c = write_npz(store_path, tmp / "npz", compressed=True)
    npz_u = write_npz(store_path, tmp / "npz-raw", compressed=False)
    size_c = sum(os.path.getsize(f) for f in npz_c) / n
    size_u = sum(os.path.getsize(f) for f in npz_u) / n
    rows = [
        ("npz per sample (savez_compressed)", "1 proc", npz_runner(npz_c, args.batches)),
        ("npz per sample (savez)", "1 proc", npz_runner(npz_u, args.batches)),
    ]
    return rows, f", npz compressed {size_c / 1e3:.1f} KB, npz {size_u / 1e3:.0f} KB"


def loader_rows(
    store_ds: StoreDataset, shard_ds: ShardDataset, args: argparse.Namespace
) -> tuple[list[Row], list[BatchLoader]]:
    """The BatchLoader rows: the store per transport and worker count, then the shards."""
    rows: list[Row] = []
    loaders: list[BatchLoader] = []

    def add(name: str, workers: int, made: tuple[Callable[[int], int], BatchLoader]) -> None:
        rows.append((name, f"{workers} workers", made[0]))
        loaders.append(made[1])

    b, window = args.batches, args.shuffle_window
    for transport in args.transports:
        for w in args.workers:
            add(f"BatchLoader {transport}", w, loader_runner(store_ds, b, transport, w))
    for transport in args.shard_transports:
        for w in args.shard_workers:
            made = loader_runner(shard_ds, b, transport, w, window=window)
            add(f"shards (rasterized), {transport}", w, made)
    if "packed" in args.transports:
        for w in [w for w in args.workers if w > 0]:
            add("packed, to main process (GPU unpacks)", w, payload_runner(store_ds, b, w))
    if "packed" in args.shard_transports:
        for w in [w for w in args.shard_workers if w > 0]:
            made = payload_runner(shard_ds, b, w, window)
            add("shards packed, to main (GPU unpacks)", w, made)
    if "compressed" in args.transports:
        made = loader_runner(store_ds, b, "compressed", 0, reuse=False)
        add("BatchLoader compressed, fresh buffers", 0, made)
    return rows, loaders


def measure(rows: list[Row], rounds: int) -> list[list[float]]:
    """samples/s of every row in every round (round-robin, after one warm-up pass)."""
    for _, _, run in rows:  # warm-up: page cache, worker start, caches
        run(99)
    rates: list[list[float]] = [[] for _ in rows]
    for r in range(rounds):
        for k, (_, _, run) in enumerate(rows):
            t = time.perf_counter()
            count = run(r)
            rates[k].append(count / (time.perf_counter() - t))
    return rates


def main() -> None:
    args = arguments()
    tmp = Path(tempfile.mkdtemp(prefix="motioncnn-loader-bench-"))
    loaders: list[BatchLoader] = []
    try:
        t0 = time.perf_counter()
        store_path, shards, options, what = make_store(tmp, args)
        n = len(open_store(store_path))
        size = open_store(store_path).nbytes_on_disk() / n
        rows, npz_sizes = npz_rows(store_path, tmp, args)
        shard_ds = open_shard_dataset(shards, options, tmp)
        sys.stderr.write(f"prepared {n} samples in {time.perf_counter() - t0:.1f} s\n")
        rows.append(("store[i], one at a time", "1 proc", store_runner(store_path, args.batches)))
        more, loaders = loader_rows(StoreDataset(store_path), shard_ds, args)
        rates = measure(rows + more, args.rounds)

        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
        lines = [
            f"store: {what}: {n} samples; bytes/sample: store {size / 1e3:.1f} KB{npz_sizes}",
            f"{args.rounds} rounds x {args.batches} random batches of {BATCH}, uint8 "
            f"(C, H, W) + targets, {cpus} CPUs; samples/s (wall clock)",
            "",
            f"| {'method':40s} | {'procs':9s} | {'best':>7s} | {'median':>7s} |",
            f"|{'-' * 42}|{'-' * 11}|{'-' * 9}|{'-' * 9}|",
        ]
        for (name, procs, _), rs in zip(rows + more, rates):
            lines.append(
                f"| {name:40s} | {procs:9s} | {max(rs):7.0f} | {float(np.median(rs)):7.0f} |"
            )
        sys.stdout.write("\n".join(lines) + "\n")
    finally:
        for loader in loaders:
            loader.close()
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
