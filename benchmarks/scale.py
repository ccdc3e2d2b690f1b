"""The store at WOMD scale and on an object store: a table, measured side by side.

Stores (written once, in a temporary directory, from the samples of the real WOMD
record, converted; synthetic shards where it is absent):

* ``1000 parts``: 1,000 parts of 8 samples each (the real record: 8 targets), as many
  parts as the WOMD training split has shards;
* ``4 parts``: the same samples in 4 parts of 2,000 (WOMD's ~2,200 samples a shard).

Each is read as a local path and through the latency test file system
(``latency://``, rasterkit/latency_fs.py: every request waits the latency and is
counted; batched requests overlap, as on a bucket) at 0, 20 and 50 ms a request:

* ``open``: ``open_store`` (seconds, requests);
* ``info``: ``rasterkit info`` in this process (seconds, requests);
* ``store[i] cold``: samples/s in random order from a fresh open (every sample of a
  local store; ``--remote-samples`` through the latency file system, where nearly
  each is a part's first read), with the requests of a part's first read and of a
  later sample of that part; ``warm``: the same samples again;
* ``BatchLoader``: samples/s of random batches of 48 with 1, 2 and 4 worker processes
  (the default transport: compressed chunks, decoded in the main process), and the
  requests in flight at once (one worker's batch: its shard indices, then its chunks);
* ``convert``: requests a part written (the example's shards into ``latency://``).

Usage::

    python benchmarks/scale.py [--parts 1000] [--latencies 0 20 50] [--workers 1 2 4]
        [--samples 0] [--remote-samples 60] [--batches 20] [--rounds 3] [--quick]

Local rows are the median of ``--rounds`` rounds alternating between the two stores
(the machine may be shared); rows through the latency file system are one round
(their time is the requests'). ``--quick`` (100 parts, 20 ms only, a few samples, one
round): a minute, for a smoke run.
"""

from __future__ import annotations

import argparse
import os
import random
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from click.testing import CliRunner

from rasterkit import latency_fs
from rasterkit.convert import ConvertOptions, convert
from rasterkit.presets import get_preset
from rasterkit.store import create_store, open_store, write_part
from rasterkit.store.format import SCENE_FIELDS, SMALL_SAMPLE_FIELDS
from rasterkit.womd import write_example_dataset

REAL = (
    Path(__file__).resolve().parents[1]
    / ".."
    / "shared"
    / "womd"
    / "motion_data_one_example.tfrecord"
)
BATCH = 48


def source_store(tmp: Path) -> Any:
    """The samples every store is made of: the real record converted (or the example)."""
    real = Path(os.environ.get("RASTERKIT_WOMD_EXAMPLE", REAL))
    inputs = [str(real)] if real.exists() else write_example_dataset(tmp / "ex", n_shards=1)
    out = tmp / "source.zarr"
    convert(inputs, str(out), ConvertOptions(spec=get_preset("motioncnn")), workers=1)
    return open_store(out)


def build(path: Path, source: Any, n_parts: int, per_part: int) -> str:
    """A finalized store of ``n_parts`` parts of ``per_part`` samples, cycling through
    the source's samples (one scene a part, the source's first)."""
    pool = source.get_batch(range(len(source)))
    scene = source.get_scene(0)
    scenes = {k: np.asarray(scene[k])[None] for k in SCENE_FIELDS}
    scenes["scenario_id"] = np.array([scene["scenario_id"]])
    spec = source.raster_spec
    writer = create_store(
        path, raster_spec=spec, channel_names=source.channel_names, options={"bench": "scale"}
    )
    for p in range(n_parts):
        rows = (np.arange(per_part) + p * per_part) % len(source)
        samples = {k: np.ascontiguousarray(pool[k][rows]) for k in ("raster", *SMALL_SAMPLE_FIELDS)}
        samples["scene_index"] = np.zeros(per_part, np.int32)
        samples["object_id"] = samples["object_id"] + p * 1000
        name = f"{p:05d}"
        write_part(writer.url, name, samples, scenes, {"source": {"path": f"shard-{p}"}})
        writer.record_part(name, {"path": f"shard-{p}", "records": 1, "samples": per_part})
    writer.finalize()
    return str(path)


def counted(call: Callable[[], Any]) -> tuple[Any, float, dict[str, int]]:
    """(result, seconds, requests) of ``call``."""
    latency_fs.reset_counts()
    t = time.perf_counter()
    out = call()
    return out, time.perf_counter() - t, latency_fs.counts()


def median_of(call: Callable[[], Any], n: int = 3) -> tuple[float, int]:
    """Median seconds of ``n`` calls and the requests of one."""
    times, reqs = [], 0
    for _ in range(n):
        _, dt, c = counted(call)
        times.append(dt)
        reqs = c["total"]
    return statistics.median(times), reqs


def reads(url: str, n: int, seed: int) -> dict[str, float]:
    """store[i] in random order from a fresh open: cold and warm samples/s, requests of
    a part's first read and of the samples after it."""
    store = open_store(url)
    order = random.Random(seed).sample(range(len(store)), min(n, len(store)))
    _, _, first = counted(lambda: store[order[0]])
    _, cold_s, cold = counted(lambda: [store[i] for i in order[1:]])
    same_part = store.locate(order[0])
    j = order[0] + 1 if store.locate(order[0] + 1)[0] == same_part[0] else order[0] - 1
    _, _, then = counted(lambda: store[j])
    _, warm_s, _ = counted(lambda: [store[i] for i in order])
    return {
        "cold/s": (len(order) - 1) / cold_s,
        "warm/s": len(order) / warm_s,
        "first": first["total"],
        "then": then["total"],
        "cold req/sample": cold["total"] / max(1, len(order) - 1),
    }


def loader_rate(url: str, workers: int, batches: int) -> tuple[float, int]:
    """Samples/s of random batches of 48 through BatchLoader (from its second batch: the
    workers are up), and the peak requests in flight of one worker-side batch read."""
    from motioncnn_model.dataset import StoreDataset
    from motioncnn_model.loader import BatchLoader
    from motioncnn_model.sampler import EpochBatchSampler

    ds = StoreDataset(url)
    sampler = EpochBatchSampler(len(ds), BATCH, seed=0)
    loader = BatchLoader(ds, sampler, device="cpu", num_workers=workers, normalize=False)
    count, t0 = 0, 0.0
    for epoch in range(100):
        sampler.set_epoch(epoch)
        for n, b in enumerate(loader):
            if count == 0 and n == 1:
                t0 = time.perf_counter()  # from the second batch: workers are up
            elif n >= 1:
                count += int(b["raster"].shape[0])
            if count >= batches * BATCH:
                break
        if count >= batches * BATCH:
            break
    rate = count / (time.perf_counter() - t0)
    rasters = ds.rasters
    gidx = np.array(random.Random(1).sample(range(len(ds)), BATCH))
    latency_fs.reset_counts()
    rasters.fetch_compressed(gidx)
    return rate, latency_fs.peak_in_flight()


def convert_requests(tmp: Path) -> dict[str, float]:
    """Requests a part of a conversion into ``latency://`` (in this process)."""
    shards = write_example_dataset(tmp / "conv-in", n_shards=2, scenarios_per_shard=4)
    url = f"latency://{tmp}/conv.zarr"
    _, _, c = counted(
        lambda: convert(shards, url, ConvertOptions(spec=get_preset("motioncnn")), workers=1)
    )
    n = len(open_store(url).parts)
    return {"requests/part": c["total"] / n, "writes/part": c.get("write", 0) / n}


def set_latency(ms: float) -> None:
    """The latency of every request, here and in worker processes started later."""
    latency_fs.LatencyFileSystem.latency = ms / 1000
    os.environ["RASTERKIT_LATENCY_MS"] = str(ms)


def arguments() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--parts", type=int, default=1000, help="parts of the many-part store")
    ap.add_argument("--latencies", type=float, nargs="+", default=[0, 20, 50], help="ms")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument(
        "--samples", type=int, default=0, help="store[i] samples, local (default 0: all)"
    )
    ap.add_argument("--remote-samples", type=int, default=60, help="store[i] samples (latency)")
    ap.add_argument("--batches", type=int, default=20, help="BatchLoader batches of 48")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of the local rows")
    ap.add_argument("--quick", action="store_true", help="100 parts, 20 ms, few samples")
    args = ap.parse_args()
    if args.quick:
        args.parts, args.latencies, args.workers = 100, [20.0], [2]
        args.samples, args.remote_samples, args.batches, args.rounds = 100, 20, 5, 1
    return args


def measure(name: str, url: str, ms: float, args: argparse.Namespace) -> dict[str, Any]:
    """One row: every figure of one store at one location."""
    from rasterkit_cli.rasterkit import main as cli

    set_latency(ms)
    open_s, open_req = median_of(lambda: open_store(url))
    info_s, info_req = median_of(lambda: CliRunner().invoke(cli, ["info", url]), 1)
    n = (args.samples or 10**9) if "://" not in url else args.remote_samples
    row: dict[str, Any] = {
        "store": name,
        "where": "local" if "://" not in url else f"latency {ms:g} ms",
        "open s": open_s,
        "open req": open_req,
        "info s": info_s,
        "info req": info_req,
        **reads(url, n, seed=0),
    }
    for w in args.workers:
        row[f"loader {w}w/s"], row["in flight"] = loader_rate(url, w, args.batches)
    print(row, file=sys.stderr)
    return row


def median_row(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The median of each figure over rounds of one case."""
    out = dict(rows[0])
    for k, v in rows[0].items():
        if isinstance(v, (int, float)):
            out[k] = statistics.median(r[k] for r in rows)
    return out


def main() -> None:
    args = arguments()
    tmp = Path(tempfile.mkdtemp(prefix="rasterkit-scale-"))
    try:
        source = source_store(tmp)
        per = 8
        t = time.perf_counter()
        stores = {
            f"{args.parts} parts": build(tmp / "many.zarr", source, args.parts, per),
            "4 parts": build(tmp / "few.zarr", source, 4, args.parts * per // 4),
        }
        print(
            f"stores written in {time.perf_counter() - t:.0f} s: {args.parts} x {per} and "
            f"4 x {args.parts * per // 4} samples",
            file=sys.stderr,
        )
        os.sync()  # written back, then read once: both stores alike in the page cache
        for path in stores.values():
            for f in Path(path).rglob("*"):
                if f.is_file():
                    f.read_bytes()
        # local: rounds alternating between the stores (the machine may be noisy)
        local: dict[str, list[dict[str, Any]]] = {name: [] for name in stores}
        for _ in range(args.rounds):
            for name, path in stores.items():
                local[name].append(measure(name, path, 0.0, args))
        rows = [median_row(r) for r in local.values()]
        for ms in args.latencies:  # request-bound: one round
            for name, path in stores.items():
                rows.append(measure(name, f"latency://{path}", ms, args))
        set_latency(0)
        print_table(rows, args.workers, convert_requests(tmp), args.rounds)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def print_table(
    rows: list[dict[str, Any]], workers: list[int], conv: dict[str, float], rounds: int
) -> None:
    """The table, markdown, and the conversion's requests a part."""
    cols = [
        "store",
        "where",
        "open s",
        "open req",
        "info s",
        "info req",
        "first",
        "then",
        "cold req/sample",
        "cold/s",
        "warm/s",
        *[f"loader {w}w/s" for w in workers],
        "in flight",
    ]
    print("| " + " | ".join(cols) + " |")
    print("|" + "|".join(" --- " if c in ("store", "where") else " ---: " for c in cols) + "|")
    for row in rows:
        cells = []
        for c in cols:
            v = row.get(c, "")
            if isinstance(v, float):
                v = f"{v:.3f}" if c.endswith(" s") else (f"{v:.2f}" if v < 10 else f"{v:,.0f}")
            cells.append(str(v))
        print("| " + " | ".join(cells) + " |")
    print()
    print(
        f"convert into latency://: {conv['requests/part']:.1f} requests a part "
        f"({conv['writes/part']:.1f} writes)"
    )


if __name__ == "__main__":
    main()
