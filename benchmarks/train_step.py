"""Training-step throughput: samples/s of forward + backward + AdamW + scheduler step.

For resnet18 and xception71 (25 input channels, 224 x 224) on whatever device is present:

* CUDA: bf16 autocast and channels-last (as ``motioncnn train`` does there), eager and,
  with ``--compile``, ``torch.compile``-d; the input is a synthetic uint8 batch already
  on the device (converted with ``/ 255`` per step), so the rows measure the model.
* CPU: float32, small batches (``--cpu-batch``).

Then one line with the real loader: a store (the real WOMD record in ``--select all``
mode replicated ``--copies`` times, or synthetic shards, or ``--store PATH``) read by
:class:`motioncnn_model.loader.BatchLoader` with ``--workers`` processes feeding
xception71's training step, and one line with the loader alone delivering batches to
the device. Each row runs ``--warmup`` steps, then steps for ``--seconds`` (at least
``--min-steps``). One self-contained run, e.g. on a GPU machine::

    python benchmarks/train_step.py --compile --seconds 20
    python benchmarks/train_step.py --seconds 5          # a CPU smoke run
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from motioncnn_model.config import PAPER_RECIPE, ModelConfig
from motioncnn_model.dataset import StoreDataset
from motioncnn_model.loader import BatchLoader
from motioncnn_model.loss import mixture_nll
from motioncnn_model.model import MotionCNN
from motioncnn_model.sampler import EpochBatchSampler
from motioncnn_model.train import build_optimizer, build_scheduler

DEFAULT_REAL = Path(__file__).resolve().parents[2] / "shared/womd/motion_data_one_example.tfrecord"


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class Step:
    """One training step of MotionCNN as ``motioncnn train`` runs it (the default
    recipe's optimiser and schedule, built by the training code itself)."""

    def __init__(self, backbone: str, device: torch.device, compile_: bool) -> None:
        cuda = device.type == "cuda"
        torch.manual_seed(0)
        self.model = MotionCNN(backbone, in_channels=25).to(device)
        if cuda:
            self.model.to(memory_format=torch.channels_last)
        self.call = torch.compile(self.model) if compile_ else self.model
        recipe = dataclasses.replace(PAPER_RECIPE, model=ModelConfig(backbone=backbone))
        self.opt = build_optimizer(self.model, recipe)
        self.sched = build_scheduler(self.opt, recipe)
        self.device = device
        self.amp = cuda
        self.cl = cuda

    def __call__(self, x: torch.Tensor, xy: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=self.amp):
            logits, traj = self.call(x)
        loss = mixture_nll(logits.float(), traj.float(), xy, valid)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        self.sched.step()
        return loss.detach()


def to_input(raster: torch.Tensor, channels_last: bool) -> torch.Tensor:
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    return raster.to(dtype=torch.float32, memory_format=fmt).div_(255.0)


def timed(fn: Any, args: argparse.Namespace, device: torch.device) -> tuple[float, int]:
    """Seconds per call of ``fn()`` after warm-up, and the number of timed calls."""
    for _ in range(args.warmup):
        fn()
    sync(device)
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        if n >= args.min_steps and time.perf_counter() - t0 >= args.seconds:
            break
    sync(device)
    return (time.perf_counter() - t0) / n, n


def synthetic_row(
    backbone: str, batch: int, device: torch.device, compile_: bool, args: argparse.Namespace
) -> dict[str, Any]:
    step = Step(backbone, device, compile_)
    g = torch.Generator(device="cpu").manual_seed(0)
    raster = torch.randint(0, 256, (batch, 25, 224, 224), dtype=torch.uint8, generator=g)
    raster = raster.to(device)
    xy = torch.cumsum(torch.randn(batch, 80, 2, generator=g), 1).to(device)
    valid = torch.ones(batch, 80, dtype=torch.bool, device=device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    sec, n = timed(lambda: step(to_input(raster, step.cl), xy, valid), args, device)
    mem = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None
    mode = ("bf16 channels-last" if device.type == "cuda" else "fp32") + (
        " compiled" if compile_ else " eager"
    )
    return {"what": f"{backbone}, synthetic uint8 on device", "mode": mode, "batch": batch,
            "sec": sec, "steps": n, "mem": mem}  # fmt: skip


def make_store(tmp: Path, args: argparse.Namespace) -> tuple[str, str]:
    from rasterkit.convert import ConvertOptions, convert
    from rasterkit.presets import get_preset
    from rasterkit.womd import iter_records, write_example_dataset, write_records

    if args.store:
        return args.store, args.store
    out = str(tmp / "bench.zarr")
    options = ConvertOptions(spec=get_preset("motioncnn"), selection="all")
    if args.real.is_file():
        records = [payload for _, payload in iter_records(str(args.real))]
        write_records(str(tmp / "real.tfrecord"), records * args.copies)
        convert([str(tmp / "real.tfrecord")], out, options, workers=min(4, os.cpu_count() or 1))
        return out, f"real record x{args.copies}, --select all"
    shards = write_example_dataset(tmp / "src", n_shards=4, scenarios_per_shard=6)
    convert(shards, out, options, workers=min(4, os.cpu_count() or 1))
    return out, "synthetic shards, --select all"


def loader_rows(
    store: str, what: str, batch: int, device: torch.device, args: argparse.Namespace
) -> list[dict[str, Any]]:
    ds = StoreDataset(store)
    sampler = EpochBatchSampler(len(ds), batch, seed=0)
    cuda = device.type == "cuda"
    loader = BatchLoader(ds, sampler, device=device, num_workers=args.workers, channels_last=cuda)
    state = {"it": None, "epoch": 0}

    def next_batch() -> dict[str, Any]:
        while True:
            if state["it"] is None:
                sampler.set_epoch(state["epoch"])
                state["epoch"] += 1
                state["it"] = iter(loader)
            try:
                return next(state["it"])
            except StopIteration:
                state["it"] = None

    rows = []
    try:
        sec, n = timed(next_batch, args, device)
        rows.append({"what": f"BatchLoader alone, {args.workers} workers",
                     "mode": loader.transport, "batch": batch, "sec": sec, "steps": n,
                     "mem": None})  # fmt: skip
        step = Step("xception71", device, args.compile)

        def train_one() -> None:
            b = next_batch()
            step(b["raster"], b["future_xy"], b["future_valid"])

        sec, n = timed(train_one, args, device)
        mode = ("bf16 channels-last" if cuda else "fp32") + (
            " compiled" if args.compile else " eager"
        )
        rows.append({"what": f"xception71 + BatchLoader ({args.workers} workers)", "mode": mode,
                     "batch": batch, "sec": sec, "steps": n, "mem": None})  # fmt: skip
    finally:
        state["it"] = None
        loader.close()
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--device", default="auto")
    p.add_argument("--gpu-batch", type=int, default=48)
    p.add_argument("--cpu-batch", type=int, default=4)
    p.add_argument("--compile", action="store_true", help="also torch.compile-d rows")
    p.add_argument("--seconds", type=float, default=10.0, help="timed seconds per row")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--min-steps", type=int, default=3)
    p.add_argument("--workers", type=int, default=min(8, max((os.cpu_count() or 2) - 2, 1)))
    p.add_argument("--store", help="a store for the loader line (default: built here)")
    p.add_argument("--real", type=Path, default=DEFAULT_REAL)
    p.add_argument("--copies", type=int, default=12)
    p.add_argument("--no-loader", action="store_true", help="skip the loader lines")
    args = p.parse_args()

    if args.device == "auto":
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(args.device)
    cuda = device.type == "cuda"
    if cuda:
        torch.backends.cudnn.benchmark = True
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    batch = args.gpu_batch if cuda else args.cpu_batch
    rows: list[dict[str, Any]] = []
    store_what = ""
    for backbone in ("resnet18", "xception71"):
        rows.append(synthetic_row(backbone, batch, device, False, args))
        if args.compile:
            rows.append(synthetic_row(backbone, batch, device, True, args))
        sys.stderr.write(f"done {backbone}\n")
    if not args.no_loader:
        tmp = Path(tempfile.mkdtemp(prefix="motioncnn-train-bench-"))
        try:
            store, what = make_store(tmp, args)
            store_what = f"; loader store: {what}"
            rows.extend(loader_rows(store, what, batch, device, args))
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    name = (
        torch.cuda.get_device_name(device) if cuda else f"CPU ({torch.get_num_threads()} threads)"
    )
    out = [
        f"device: {name}; torch {torch.__version__}{store_what}",
        "",
        f"| {'what':52s} | {'mode':26s} | {'batch':>5s} | {'ms/step':>8s} | "
        f"{'samples/s':>9s} | {'peak GiB':>8s} |",
        f"|{'-' * 54}|{'-' * 28}|{'-' * 7}|{'-' * 10}|{'-' * 11}|{'-' * 10}|",
    ]
    for r in rows:
        mem = f"{r['mem']:8.1f}" if r["mem"] is not None else f"{'':8s}"
        out.append(
            f"| {r['what']:52s} | {r['mode']:26s} | {r['batch']:5d} | {r['sec'] * 1e3:8.1f} | "
            f"{r['batch'] / r['sec']:9.1f} | {mem} |"
        )
    sys.stdout.write("\n".join(out) + "\n")


if __name__ == "__main__":
    main()
