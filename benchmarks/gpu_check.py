"""GPU check: everything of training that only a GPU runs, in one command of < 8 minutes.

On a machine with GPUs (no network needed; timm backbones are built with
``pretrained=False``)::

    python benchmarks/gpu_check.py [--json gpu_check.json] [--budget-minutes 8]

and on a CPU, in a small mode that the test suite runs so that the script never rots::

    python benchmarks/gpu_check.py --small --json out.json

Sections, in order, each with a time budget (the remaining ones are skipped, with a
note, when the whole budget runs out):

``data``
    Synthetic WOMD shards (:mod:`rasterkit.womd.synthetic`, 96 scenes) and a store
    converted from them with the default preset (64 x 64 pixels in the small mode),
    ``--select all`` (about 60 samples a scene, so that an epoch is many batches).
``step``
    The training step alone, :meth:`motioncnn_model.train.Trainer.train_step` on a
    fixed batch already on the device: xception71 and resnet18 (``test_resnet`` and
    resnet18 in the small mode), bf16 autocast and channels-last (the trainer's CUDA
    defaults; float32 on a CPU), eager and ``torch.compile``-d, at batch 48 and at the
    largest batch that fits (doubling from 48 until CUDA runs out of memory, the error
    caught and the memory freed; compiled at the batch eager found). Target beside it:
    >= 1,000 samples/s for xception71 at batch 48 in bf16 on an H100 (a GPU row below
    it fails). Rows that the section's time cannot buy (a compilation takes a minute or
    more) are skipped with a note.
``e2e``
    End to end through the real :class:`~motioncnn_model.train.Trainer` and its
    :class:`~motioncnn_model.loader.BatchLoader` (pinned host memory and non-blocking
    copies on CUDA, ``min(8, cores)`` workers), from the store and from the TFRecord
    shards (the same samples, rasterized in the workers at 224 x 224). Target: the
    loader is never the bottleneck, i.e. end to end >= 90 % of the step alone (same
    backbone, batch and mode; a GPU row below it fails).
``overfit``
    The loss falls on a small fixed set: 16 samples (8 in the small mode) trained
    for 40 steps (25) at lr 1e-2 through the Trainer; the mean loss of the last fifth
    of the steps must be below half the first step's.
``predict``
    :func:`motioncnn_model.predict.predict` of the overfit run's checkpoint (saved and
    loaded back) on the device over the store, then
    :func:`motioncnn_model.evaluate.evaluate` of its predictions.
``ddp``
    ``torchrun --nproc_per_node N -m rasterkit_cli.motioncnn train --ddp`` (as
    ``python -m torch.distributed.run``) for a few steps on the N GPUs present: NCCL
    (with one GPU, N = 1 still initialises and runs NCCL); gloo on a CPU.
``learning``
    ``benchmarks/learning.py`` within the remaining budget (up to 110 s on a GPU,
    about a minute of it training resnet18 at 224 x 224): held-out minADE/minFDE after
    a short training beside constant velocity.

It prints one table (check, setting, result, samples/s, peak MiB from
``torch.cuda.max_memory_allocated``, status) and, with ``--json``, writes the same
rows. Status: ``pass`` the check ran and met its target where it has one; ``fail``
it did not; ``info`` a figure whose target does not apply here (a GPU's target on a
CPU, beating constant velocity in the small mode's few steps); ``skip`` not run.
The exit status is 1 if any check failed. Samples/s are wall-clock rates of timed
steps after warm-up steps.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import gc
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

T_START = time.perf_counter()  # the budget counts the imports too
HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(HERE))

import learning  # noqa: E402
import torch  # noqa: E402

#: Training-step target on an H100: xception71, batch 48, bf16 (samples/s).
STEP_TARGET = 1000.0
#: End to end must reach this fraction of the step alone (the loader never the bottleneck).
LOADER_RATIO = 0.9
#: The overfit check: the mean loss of the last steps below this fraction of the first.
OVERFIT_RATIO = 0.5
#: The samples of the store and of the shards: every agent with a valid current state
#: and future (about 60 per scene, so that an epoch is many batches long).
SELECT = "all"
#: Seconds kept free at the end of the whole budget.
MARGIN_S = 10.0


# ------------------------------------------------------------------------ the settings


#: Seconds per section of the full check (8 minutes with the start-up and the margin).
FULL_BUDGETS = {
    "data": 30.0,
    "step": 190.0,
    "e2e": 45.0,
    "overfit": 20.0,
    "predict": 15.0,
    "ddp": 40.0,
    "learning": 110.0,
}


@dataclasses.dataclass
class Mode:
    """The sizes of one run; the defaults are the full GPU check's (:func:`make_mode`
    gives the small CPU mode its own)."""

    device: torch.device
    workers: int
    learning: learning.LearningSetup
    small: bool = False
    size: int | None = None  # store rasters: the preset's 224 x 224
    backbones: tuple[str, str] = ("xception71", "resnet18")
    batch: int = 48
    batch_cap: int = 8192
    seconds: float = 4.0
    warmup: int = 3
    min_steps: int = 5
    scenes: int = 96
    overfit: tuple[int, int] = (16, 40)  # samples, steps
    overfit_lr: float = 1e-2  # as tests/motioncnn_model/test_train.py overfits
    ddp_steps: int = 6
    compile: bool = True
    budgets: dict[str, float] = dataclasses.field(default_factory=lambda: dict(FULL_BUDGETS))

    @property
    def cuda(self) -> bool:
        """Whether the device is a GPU."""
        return self.device.type == "cuda"

    @property
    def main(self) -> str:
        """The backbone of the end-to-end, overfit and predict checks."""
        return self.backbones[0]


def make_mode(args: argparse.Namespace) -> Mode:
    """The run's sizes from the command line (``--small`` or the full check)."""
    if args.device == "auto":
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(args.device)
    workers = min(8, os.cpu_count() or 1)
    if not args.small:
        setup = learning.LearningSetup(
            size=224, backbone="resnet18", batch_size=64, train_scenarios=300,
            val_scenarios=60, reserve_s=20, workers=workers, data_procs=workers,
            device=str(device),
        )  # fmt: skip
        return Mode(device, workers, setup, seconds=args.seconds)
    setup = learning.LearningSetup(
        size=64, backbone="test_resnet", batch_size=8, train_scenarios=3, val_scenarios=2,
        steps=4, reserve_s=0, workers=0, data_procs=1, device=str(device),
    )  # fmt: skip
    return Mode(
        device, min(2, workers), setup, small=True, size=64,
        backbones=("test_resnet", "resnet18"), batch=4, batch_cap=8, seconds=0.5,
        warmup=1, min_steps=2, scenes=6, overfit=(8, 25), ddp_steps=2,
        compile=args.compile, budgets=dict.fromkeys(FULL_BUDGETS, 120.0),
    )  # fmt: skip


# ------------------------------------------------------------------ rows and the clock


@dataclasses.dataclass
class Row:
    """One line of the table."""

    section: str
    check: str
    setting: str
    result: str = ""
    samples_per_s: float | None = None
    peak_mib: float | None = None
    status: str = "pass"
    seconds: float = 0.0


class Run:
    """The state of one check: the settings, the clock, the rows, the data built."""

    def __init__(self, mode: Mode, total_s: float, tmp: Path) -> None:
        self.mode = mode
        self.start = T_START
        self.total_s = total_s
        self.tmp = tmp
        self.rows: list[Row] = []
        self.deadline = self.start + total_s
        self.store = ""
        self.shards: list[str] = []
        self.step_rates: dict[tuple[str, int, bool], float] = {}
        self.checkpoint: Path | None = None

    def left(self) -> float:
        """Seconds left of the whole budget (less the final margin)."""
        return self.start + self.total_s - MARGIN_S - time.perf_counter()

    def section_left(self) -> float:
        """Seconds left of the current section's budget."""
        return min(self.deadline - time.perf_counter(), self.left())

    def add(self, row: Row) -> Row:
        """Record ``row`` (and echo it on stderr)."""
        self.rows.append(row)
        rate = f", {row.samples_per_s:.1f} samples/s" if row.samples_per_s else ""
        log(f"{row.status:4s} {row.section}/{row.check} [{row.setting}] {row.result}{rate}")
        return row


def log(msg: str) -> None:
    """A progress line on stderr."""
    print(f"[gpu_check {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------- helpers


def sync(device: torch.device) -> None:
    """Wait for the device's queued work."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def free_memory() -> None:
    """Release what the last row held (Python garbage, then CUDA's cache)."""
    gc.collect()
    if torch.cuda.is_available():
        torch.cuda.empty_cache()


@contextlib.contextmanager
def peak_memory(device: torch.device) -> Iterator[dict[str, float | None]]:
    """Yields a dict whose ``mib`` is, after the block, the peak GPU memory allocated
    in it (torch.cuda.max_memory_allocated; None on a CPU)."""
    out: dict[str, float | None] = {"mib": None}
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    try:
        yield out
    finally:
        if device.type == "cuda":
            out["mib"] = torch.cuda.max_memory_allocated(device) / 2**20


def timed(fn: Callable[[], Any], mode: Mode, budget_s: float) -> tuple[float, int, float]:
    """Seconds per call of ``fn`` after ``mode.warmup`` calls: at least
    ``mode.min_steps`` timed calls for about ``mode.seconds`` (less if ``budget_s``
    runs out). Returns (seconds per call, timed calls, seconds of the warm-up)."""
    t_start = time.perf_counter()
    t_end = t_start + budget_s
    for _ in range(mode.warmup):
        fn()
    sync(mode.device)
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        now = time.perf_counter()
        if n >= mode.min_steps and (now - t0 >= mode.seconds or now >= t_end):
            break
    sync(mode.device)
    return (time.perf_counter() - t0) / n, n, t0 - t_start


def trainer_for(run: Run, train: list[str], out: str, **options: Any) -> Any:
    """A :class:`~motioncnn_model.train.Trainer` on ``train`` with the check's device
    (no validation, no TensorBoard, no progress bar; ``options``, by option name, on
    top)."""
    from motioncnn_model.config import TrainConfig
    from motioncnn_model.train import Trainer
    from rasterkit.options import from_values

    base: dict[str, Any] = {
        "train": train,
        "out": str(run.tmp / out),
        "device": str(run.mode.device),
        "val_every": 0,
        "checkpoint_every": 0,
        "tensorboard": False,
        "progress": False,
        "workers": 0,
        "steps": 10**9,
    }
    base.update(options)
    return Trainer(from_values(TrainConfig, base))


#: The trainer's batches, epoch after epoch (its loader, its sampler).
batches = learning.batches


def mode_name(mode: Mode, compiled: bool) -> str:
    """How the step runs: precision, memory format, compiled or eager."""
    base = "bf16 channels-last" if mode.cuda else "fp32"
    return f"{base} {'compiled' if compiled else 'eager'}"


# ---------------------------------------------------------------------- section: data


def section_data(run: Run) -> None:
    """Synthetic shards and the store converted from them."""
    mode = run.mode
    t0 = time.perf_counter()
    procs = 1 if mode.small else mode.workers
    run.shards = learning.write_scenes(run.tmp / "shards", "training", mode.scenes, 7, procs)
    from rasterkit.store import open_store

    run.store = learning.convert_store(run.shards, str(run.tmp / "check.zarr"), mode.size, SELECT)
    store = open_store(run.store)
    run.add(
        Row(
            "data",
            "store and shards",
            f"{mode.scenes} synthetic scenes, {len(run.shards)} shards, --select {SELECT}",
            f"{len(store)} samples of {store.raster_shape}",
            status="pass",
            seconds=time.perf_counter() - t0,
        )
    )


# ---------------------------------------------------------------------- section: step


def device_batch(mode: Mode, shape: tuple[int, int, int], batch: int) -> dict[str, torch.Tensor]:
    """A fixed batch on the device as the loader delivers it (float / 255, channels-last
    on CUDA), random uint8 rasters and random-walk targets."""
    g = torch.Generator().manual_seed(batch)
    raster = torch.randint(0, 256, (batch, *shape), dtype=torch.uint8, generator=g)
    fmt = torch.channels_last if mode.cuda else torch.contiguous_format
    raster = raster.to(mode.device).to(dtype=torch.float32, memory_format=fmt).div_(255.0)
    xy = torch.cumsum(torch.randn(batch, 80, 2, generator=g), 1).to(mode.device)
    valid = torch.ones(batch, 80, dtype=torch.bool, device=mode.device)
    return {"raster": raster, "future_xy": xy, "future_valid": valid}


def is_oom(exc: BaseException) -> bool:
    """Whether ``exc`` is CUDA running out of memory (torch's error, or cuDNN's or
    the compiler's RuntimeError saying so)."""
    return isinstance(exc, torch.cuda.OutOfMemoryError) or "out of memory" in str(exc)


def fits(trainer: Any, mode: Mode, shape: tuple[int, int, int], batch: int) -> bool:
    """Whether two training steps at ``batch`` run without CUDA running out of memory
    (the error is caught and the memory freed)."""
    ok = True
    b: dict[str, torch.Tensor] | None = None
    try:
        b = device_batch(mode, shape, batch)
        for _ in range(2):
            trainer.train_step(b)
        sync(mode.device)
    except RuntimeError as exc:  # torch.cuda.OutOfMemoryError is one
        if not is_oom(exc):
            raise
        ok = False
    b = None
    trainer.optimizer.zero_grad(set_to_none=True)
    free_memory()
    return ok


def largest_batch(run: Run, trainer: Any, shape: tuple[int, int, int]) -> tuple[int, str]:
    """The largest batch that fits, doubling from ``mode.batch`` until out of memory
    (or ``batch_cap``, or the section's time); the batch and how the search ended."""
    mode = run.mode
    best = mode.batch
    while best * 2 <= mode.batch_cap:
        if run.section_left() < 15:
            return best, "time budget"
        if not fits(trainer, mode, shape, best * 2):
            return best, f"OOM at {best * 2}"
        best *= 2
    return best, f"cap {mode.batch_cap}"


def step_row(run: Run, trainer: Any, backbone: str, batch: int, compiled: bool, note: str) -> None:
    """Time ``trainer.train_step`` on a fixed device batch; one row."""
    mode = run.mode
    shape = trainer.train_set.raster_shape
    t0 = time.perf_counter()
    try:
        with peak_memory(mode.device) as mem:
            b = device_batch(mode, shape, batch)
            sec, n, warm = timed(
                lambda: trainer.train_step(b), mode, max(run.section_left() - 5, 1)
            )
    except RuntimeError as exc:
        if not is_oom(exc):
            raise
        b = None
        free_memory()
        run.add(
            Row(
                "step",
                f"{backbone} step alone",
                f"{mode_name(mode, compiled)}, batch {batch}",
                "out of memory when timed",
                status="fail",
            )
        )
        return
    rate = batch / sec
    run.step_rates[(backbone, batch, compiled)] = rate
    status, result = "pass", f"{n} steps, {sec * 1e3:.1f} ms/step, warm-up {warm:.1f} s{note}"
    if backbone == "xception71" and batch == 48 and mode.cuda:
        met = rate >= STEP_TARGET
        status = "pass" if met else "fail"
        result += f"; target >= {STEP_TARGET:,.0f}/s on an H100: {'met' if met else 'MISSED'}"
    run.add(
        Row(
            "step",
            f"{backbone} step alone",
            f"{mode_name(mode, compiled)}, batch {batch}",
            result,
            rate,
            mem["mib"],
            status,
            time.perf_counter() - t0,
        )
    )
    b = None
    free_memory()


def _compile_cost(mode: Mode, backbone: str) -> float:
    """Seconds a compiled row needs at least (the compilation itself)."""
    if not mode.cuda:
        return 60.0
    return 75.0 if backbone == "xception71" else 35.0


def _skip_compile(run: Run, backbone: str, batch: int) -> bool:
    """Whether a compiled row is left out (a skip row says why): not asked for in the
    small mode, or too little time left to compile."""
    mode = run.mode
    why = ""
    if not mode.compile:
        why = "torch.compile skipped (small mode; --compile tries it)"
    elif run.section_left() < _compile_cost(mode, backbone):
        why = "skipped: too little time left to compile"
    if why:
        setting = f"{mode_name(mode, True)}, batch {batch}"
        run.add(Row("step", f"{backbone} step alone", setting, why, status="skip"))
    return bool(why)


def eager_rows(run: Run, backbone: str) -> int:
    """Eager rows of ``backbone``: batch 48, then the largest batch that fits (which
    is returned)."""
    mode = run.mode
    trainer = trainer_for(run, [run.store], f"step-{backbone}", backbone=backbone, batch_size=1)
    step_row(run, trainer, backbone, mode.batch, False, "")
    best, why = largest_batch(run, trainer, trainer.train_set.raster_shape)
    if best > mode.batch:
        step_row(run, trainer, backbone, best, False, f"; largest batch ({why})")
    else:
        setting = f"{mode_name(mode, False)}, largest batch"
        result = f"no larger batch than {best} ({why})"
        run.add(Row("step", f"{backbone} step alone", setting, result, status="pass"))
    trainer = None
    free_memory()
    return best


def compiled_rows(run: Run, backbone: str, largest: int) -> None:
    """Compiled rows of ``backbone``: batch 48, then ``largest`` (each compiled only
    while the section has time for it)."""
    mode = run.mode
    if _skip_compile(run, backbone, mode.batch):
        return
    trainer = trainer_for(
        run, [run.store], f"compiled-{backbone}", backbone=backbone, batch_size=1, compile=True
    )
    step_row(run, trainer, backbone, mode.batch, True, "")
    if largest > mode.batch and not _skip_compile(run, backbone, largest):
        step_row(run, trainer, backbone, largest, True, "; the eager largest batch")
    trainer = None
    free_memory()


def section_step(run: Run) -> None:
    """The training step alone: xception71 eager (batch 48, largest) and compiled, then
    resnet18 the same (in the small mode test_resnet, then resnet18)."""
    for backbone in run.mode.backbones:
        largest = eager_rows(run, backbone)
        compiled_rows(run, backbone, largest)


# ----------------------------------------------------------------------- section: e2e


def e2e_rate(run: Run, what: str, train: list[str], **options: Any) -> dict[str, Any]:
    """Time the Trainer's loader feeding its step (``mode.workers`` workers): samples/s,
    steps, seconds to open the inputs, the loader's setting, samples, peak MiB."""
    mode = run.mode
    t0 = time.perf_counter()
    with peak_memory(mode.device) as mem:
        trainer = trainer_for(
            run, train, f"e2e-{what}", backbone=mode.main, batch_size=mode.batch,
            workers=mode.workers, **options,
        )  # fmt: skip
        t_open = time.perf_counter() - t0
        it = batches(trainer)
        loader = trainer.loader
        try:
            budget = max(run.section_left() - 5, 1)
            sec, n, _ = timed(lambda: trainer.train_step(next(it)), mode, budget)
        finally:
            it.close()
            loader.close()
    setting = (
        f"{mode_name(mode, False)}, batch {mode.batch}, {mode.workers} workers, "
        f"transport {loader.transport}, pin_memory {loader.pin_memory}"
    )
    n_samples = len(trainer.train_set)
    trainer = None
    free_memory()
    return {"rate": mode.batch / sec, "steps": n, "open_s": t_open, "setting": setting,
            "samples": n_samples, "mib": mem["mib"]}  # fmt: skip


def e2e_row(run: Run, what: str, train: list[str], compare: bool, **options: Any) -> None:
    """One end-to-end row, compared with the step alone (same backbone, batch, eager)
    where ``compare``: on a GPU it fails below :data:`LOADER_RATIO` of it."""
    mode = run.mode
    t0 = time.perf_counter()
    e = e2e_rate(run, what, train, **options)
    alone = run.step_rates.get((mode.main, mode.batch, False))
    result = f"{e['steps']} steps, {e['samples']} samples, opened in {e['open_s']:.1f} s"
    status = "pass"
    if compare and alone:
        ratio = e["rate"] / alone
        result += f"; {ratio:.0%} of the step alone (target >= {LOADER_RATIO:.0%}"
        if not mode.cuda:  # the target is a GPU's: on a CPU the figure is information
            status, result = "info", result + ", on a GPU)"
        elif ratio < LOADER_RATIO:
            status, result = "fail", result + "): loader-bound"
        else:
            result += ")"
    elif compare:
        result += "; no step-alone row to compare with"
    else:
        result += "; rasters of another size than the step-alone rows"
    check = f"{mode.main} end to end from {what}"
    seconds = time.perf_counter() - t0
    run.add(Row("e2e", check, e["setting"], result, e["rate"], e["mib"], status, seconds))


def section_e2e(run: Run) -> None:
    """End to end from the store, then from the TFRecord shards (the same samples)."""
    e2e_row(run, "the store", [run.store], compare=True)
    if run.section_left() < 10:
        check = f"{run.mode.main} end to end from shards"
        run.add(Row("e2e", check, "", "skipped: time budget", status="skip"))
        return
    # Shards are drawn with the default preset (224 px); the small mode's store is smaller.
    e2e_row(run, "shards", run.shards, compare=run.mode.size is None, selection=SELECT)


# ------------------------------------------------------------------- section: overfit


def section_overfit(run: Run) -> None:
    """The loss falls on a small fixed set; the run's checkpoint is kept for predict."""
    mode = run.mode
    from rasterkit.store import open_store

    n, steps = mode.overfit
    total = len(open_store(run.store))
    t0 = time.perf_counter()
    with peak_memory(mode.device) as mem:
        trainer = trainer_for(
            run,
            [run.store],
            "overfit",
            backbone=mode.main,
            batch_size=n,
            train_fraction=n / total,
            lr=mode.overfit_lr,
        )
        losses = []
        it = batches(trainer)
        for _ in range(steps):
            losses.append(float(trainer.train_step(next(it))))
            trainer.position.step += 1
            if run.section_left() < 3:
                break
        it.close()
        trainer.loader.close()
        trainer.save()
    run.checkpoint = trainer.out / "last.pt"
    tail = losses[-max(1, len(losses) // 5) :]
    last = sum(tail) / len(tail)
    ok = math.isfinite(last) and last < OVERFIT_RATIO * losses[0]
    seconds = time.perf_counter() - t0
    run.add(
        Row(
            "overfit",
            "loss falls on a fixed set",
            f"{mode.main}, {len(trainer.train_set)} "
            f"samples, {len(losses)} steps, lr {mode.overfit_lr:g}, {mode_name(mode, False)}",
            f"loss {losses[0]:.0f} -> {last:.0f} (must be < {OVERFIT_RATIO:.0%} of the first)",
            len(losses) * n / seconds,
            mem["mib"],
            "pass" if ok else "fail",
            seconds,
        )
    )
    trainer = None
    free_memory()


# ------------------------------------------------------------------- section: predict


def section_predict(run: Run) -> None:
    """predict on the device from the saved checkpoint, then evaluate its output."""
    import numpy as np

    from motioncnn_model.checkpoint import load_model
    from motioncnn_model.evaluate import evaluate
    from motioncnn_model.predict import predict
    from rasterkit.store import open_store

    mode = run.mode
    if run.checkpoint is None:
        run.add(
            Row(
                "predict", "predict + evaluate", "", "no checkpoint (overfit failed)", status="fail"
            )
        )
        return
    t0 = time.perf_counter()
    with peak_memory(mode.device) as mem:
        model, _ = load_model(run.checkpoint, mode.device)
        t1 = time.perf_counter()
        preds = predict(
            model,
            run.store,
            batch_size=4 * mode.batch,
            device=mode.device,
            num_workers=mode.workers,
        )
        t_pred = time.perf_counter() - t1
    n = len(preds["index"])
    finite = bool(np.isfinite(preds["trajectories_world"]).all())
    t2 = time.perf_counter()
    metrics = evaluate(open_store(run.store), preds)
    t_eval = time.perf_counter() - t2
    ade, fde = metrics["AVG/minADE"], metrics["AVG/minFDE"]
    ok = finite and n == len(open_store(run.store)) and math.isfinite(ade) and ade >= 0
    amp = "bf16 autocast" if mode.cuda else "fp32"
    run.add(
        Row(
            "predict",
            "predict + evaluate",
            f"{amp}, batch {4 * mode.batch}, {mode.workers} workers, {n} samples",
            f"predict {t_pred:.1f} s, evaluate {t_eval:.1f} s; AVG minADE {ade:.2f}, "
            f"minFDE {fde:.2f} (the overfit model)",
            n / t_pred,
            mem["mib"],
            "pass" if ok else "fail",
            time.perf_counter() - t0,
        )
    )
    model = None
    free_memory()


# ----------------------------------------------------------------------- section: ddp


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def ddp_command(run: Run, nproc: int, batch: int, out: Path) -> list[str]:
    """``torchrun --nproc_per_node N -m rasterkit_cli.motioncnn train --ddp ...`` (as
    ``python -m torch.distributed.run``, the same launcher in this interpreter)."""
    mode = run.mode
    launcher = f"-m torch.distributed.run --nproc_per_node {nproc} --master_addr 127.0.0.1"
    train = (
        f"--backbone {mode.backbones[1]} --batch-size {batch} --steps {mode.ddp_steps} "
        f"--log-every 1 --val-every 0 --checkpoint-every 0 --workers {min(2, mode.workers)} "
        f"--device {'cuda' if mode.cuda else 'cpu'} --no-tensorboard --no-progress"
    )
    return [
        sys.executable,
        *launcher.split(),
        *("--master_port", str(_free_port())),
        *["-m", "rasterkit_cli.motioncnn", "train", "--ddp"],
        *("--train", run.store, "--out", str(out)),
        *train.split(),
    ]


def _ddp_env(mode: Mode) -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(key, None)
    if not mode.cuda and sys.platform.startswith("linux"):
        env["GLOO_SOCKET_IFNAME"] = "lo"
    return env


def launch(cmd: list[str], env: dict[str, str], timeout: float) -> tuple[int | None, str, str]:
    """Run ``cmd`` in a session of its own; (exit status, stdout, stderr), the status
    None when it ran past ``timeout`` seconds and was killed with its children."""
    proc = subprocess.Popen(
        cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        start_new_session=True,
    )  # fmt: skip
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
        return None, stdout, stderr
    return proc.returncode, stdout, stderr


def ddp_outcome(out: Path, stdout: str, steps: int, nproc: int) -> tuple[bool, float | None]:
    """Whether the run finished its steps on ``nproc`` ranks (rank 0's one summary line,
    config.json's world size), and its median samples/s after the first step."""
    summary = [json.loads(x) for x in stdout.splitlines() if x.startswith("{")]
    metrics, config = out / "metrics.jsonl", out / "config.json"
    lines = metrics.read_text().splitlines() if metrics.exists() else []
    train = [r for r in map(json.loads, lines) if r.get("kind") == "train"]
    world = json.loads(config.read_text())["resolved"]["world_size"] if config.exists() else None
    rates = sorted(r["samples_per_s"] for r in train[1:])
    ok = (
        len(summary) == 1
        and summary[0].get("status") == "finished"
        and summary[0].get("step") == steps
        and world == nproc
    )
    return ok, rates[len(rates) // 2] if rates else None


def section_ddp(run: Run) -> None:
    """A few DDP steps under torchrun on every GPU present (NCCL; gloo on a CPU)."""
    from rasterkit.store import open_store

    mode = run.mode
    nproc = max(torch.cuda.device_count(), 1) if mode.cuda else 1
    out = run.tmp / "ddp"
    batch = max(1, min(mode.batch, len(open_store(run.store)) // nproc))
    backend = "nccl" if mode.cuda else "gloo"
    setting = f"{backend}, {nproc} process(es), batch {batch} per rank, {mode.ddp_steps} steps"
    t0 = time.perf_counter()
    rc, stdout, stderr = launch(
        ddp_command(run, nproc, batch, out), _ddp_env(mode), max(run.section_left(), 5)
    )
    seconds = time.perf_counter() - t0
    ok, rate = ddp_outcome(out, stdout, mode.ddp_steps, nproc) if rc == 0 else (False, None)
    if ok:
        result = f"finished {mode.ddp_steps} steps, {seconds:.0f} s with the launch"
    elif rc is None:
        result = f"timed out after {seconds:.0f} s (killed)"
    else:
        sys.stderr.write(stderr[-4000:])
        last = (stderr.strip().splitlines() or [stdout[-200:]])[-1]
        result = f"rc {rc}: {last}"
    status = "pass" if ok else "fail"
    run.add(Row("ddp", "torchrun train --ddp", setting, result, rate, None, status, seconds))


# ------------------------------------------------------------------ section: learning


def section_learning(run: Run) -> None:
    """benchmarks/learning.py in the time left: held-out metrics vs constant velocity."""
    mode = run.mode
    setup = dataclasses.replace(mode.learning, budget_s=max(run.section_left(), 1.0))
    if not mode.small and setup.budget_s < 60:
        run.add(
            Row(
                "learning",
                "held out vs constant velocity",
                "",
                "skipped: time budget",
                status="skip",
            )
        )
        return
    t0 = time.perf_counter()
    with peak_memory(mode.device) as mem:
        report = learning.run_learning(setup, run.tmp / "learning", lambda m: log("learning: " + m))
    m, cv = report["summary"]["model"], report["summary"]["constant_velocity"]
    tr = report["train"]
    finite = all(math.isfinite(v) for v in (*m.values(), *cv.values()))
    beats = "beats" if report["beats_constant_velocity"] else "does not beat"
    run.add(
        Row(
            "learning",
            "held out vs constant velocity",
            f"{setup.backbone} {setup.size} px, batch {setup.batch_size}, {tr['steps']} steps "
            f"({tr['seconds']:.0f} s), {report['data']['train_samples']} train / "
            f"{report['data']['val_samples']} held-out samples",
            f"minADE {m['AVG/minADE']:.2f} vs {cv['AVG/minADE']:.2f}, minFDE "
            f"{m['AVG/minFDE']:.2f} vs {cv['AVG/minFDE']:.2f}: the model {beats} constant "
            "velocity",
            tr["samples_per_s"],
            mem["mib"],
            _learning_status(finite, report["beats_constant_velocity"], mode.small),
            time.perf_counter() - t0,
        )
    )


def _learning_status(finite: bool, beats: bool, small: bool) -> str:
    """pass: the model beats constant velocity (the target); fail: it does not, or its
    metrics are not finite; in the small mode (a few CPU steps, where beating it is not
    expected) a finite result is information."""
    if not finite:
        return "fail"
    if beats:
        return "pass"
    return "info" if small else "fail"


# ------------------------------------------------------------------------- the run

SECTIONS: tuple[tuple[str, Callable[[Run], None]], ...] = (
    ("data", section_data),
    ("step", section_step),
    ("e2e", section_e2e),
    ("overfit", section_overfit),
    ("predict", section_predict),
    ("ddp", section_ddp),
    ("learning", section_learning),
)
SECTION_NAMES = tuple(name for name, _ in SECTIONS)


def run_sections(run: Run, only: set[str] | None) -> None:
    """Every section in order within its budget; an error fails the section's row, a
    spent budget skips the rest, and without data nothing else can run."""
    for name, fn in SECTIONS:
        if only and name not in only and name != "data":
            continue
        if run.left() < 5:
            run.add(
                Row(name, "(section)", "", "skipped: the whole time budget is spent", status="skip")
            )
            continue
        if name != "data" and not run.store:
            run.add(Row(name, "(section)", "", "skipped: no data", status="skip"))
            continue
        run.deadline = time.perf_counter() + run.mode.budgets[name]
        t0 = time.perf_counter()
        log(f"section {name} (budget {min(run.mode.budgets[name], run.left()):.0f} s)")
        try:
            fn(run)
        except Exception as exc:
            traceback.print_exc()
            run.add(
                Row(
                    name,
                    "(section)",
                    "",
                    f"{type(exc).__name__}: {exc}"[:300],
                    status="fail",
                    seconds=time.perf_counter() - t0,
                )
            )
        free_memory()


def device_name(mode: Mode) -> str:
    """The device in words."""
    if mode.cuda:
        n = torch.cuda.device_count()
        return f"{n} x {torch.cuda.get_device_name(mode.device)}"
    return f"CPU ({torch.get_num_threads()} threads, {os.cpu_count()} cores)"


def table(run: Run) -> str:
    """The rows as one Markdown table."""
    head = "| check | setting | result | samples/s | peak MiB | status |"
    lines = [head, "|---|---|---|---:|---:|---|"]
    for r in run.rows:
        rate = f"{r.samples_per_s:,.1f}" if r.samples_per_s else ""
        mem = f"{r.peak_mib:,.0f}" if r.peak_mib is not None else ""
        lines.append(
            f"| {r.section}: {r.check} | {r.setting} | {r.result} | {rate} | {mem} | {r.status} |"
        )
    return "\n".join(lines)


def _parse(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--small", action="store_true", help="the small CPU mode (the tests')")
    p.add_argument("--json", type=Path, help="also write the rows to this JSON file")
    p.add_argument("--budget-minutes", type=float, default=8.0, help="the whole run [8]")
    p.add_argument("--seconds", type=float, default=4.0, help="timed seconds per row [4]")
    p.add_argument("--device", default="auto", help="cuda, cuda:1, cpu or auto")
    p.add_argument("--compile", action="store_true", help="small mode: try torch.compile too")
    p.add_argument("--only", nargs="*", choices=SECTION_NAMES, help="only these sections")
    p.add_argument("--keep", type=Path, help="build the data here and keep it")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Run the check; print the table; write the JSON; 1 if any check failed."""
    args = _parse(argv)
    mode = make_mode(args)
    tmp = args.keep or Path(tempfile.mkdtemp(prefix="motioncnn-gpu-check-"))
    tmp.mkdir(parents=True, exist_ok=True)
    os.environ["RASTERKIT_CACHE_DIR"] = str(tmp / "cache")  # shard indexes stay in tmp
    run = Run(mode, args.budget_minutes * 60, tmp)
    try:
        run_sections(run, set(args.only) if args.only else None)
    finally:
        if args.keep is None:
            shutil.rmtree(tmp, ignore_errors=True)
    total = time.perf_counter() - run.start
    head = (
        f"device: {device_name(mode)}; torch {torch.__version__}; "
        f"{'small mode' if mode.small else 'full check'}; {total:.0f} s of "
        f"{run.total_s:.0f} s"
    )
    print(head + "\n\n" + table(run))
    failed = [r for r in run.rows if r.status == "fail"]
    if args.json:
        doc = {
            "device": device_name(mode),
            "torch": torch.__version__,
            "small": mode.small,
            "seconds": total,
            "budget_s": run.total_s,
            "failed": len(failed),
            "rows": [dataclasses.asdict(r) for r in run.rows],
        }
        args.json.write_text(json.dumps(doc, indent=2) + "\n")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
