"""Does MotionCNN learn? Held-out minADE/minFDE of a short training run beside a
constant-velocity baseline, both through the WOMD motion metrics.

The scenes are rasterkit's synthetic WOMD scenarios (:mod:`rasterkit.womd.synthetic_scene`,
used as they are): vehicles drive along the lanes of two crossing curved roads, through
and turning (left and right turn lanes), each with its own constant acceleration
(-1.2 .. 1.2 m/s^2, speed kept in 0 .. 18 m/s: they speed up, slow down, stop), some
parked; cyclists ride bike lanes and pedestrians walk. The training and held-out sets
are different scenarios (shards written from different seeds; their scenario ids are
checked to be disjoint). Training uses every agent with a valid current state and
future (``--select all``, many samples per scene); the held-out set the scenes'
``tracks_to_predict``, as WOMD validation does.

Both are converted with the default preset, the geometry scaled to ``--size`` pixels
(the same metres covered, the target on the middle row, as the tests' small stores).
A :class:`~motioncnn_model.train.Trainer` trains ``--backbone`` (no pretrained weights)
through its own loader and step for the budget: ``--steps``, or the time left of
``--budget-minutes`` (the whole run: data, training, evaluation) after the data is
built; the learning rate follows one cosine from ``--lr`` to the recipe's ``eta_min``
over the steps the budget buys (measured after a few steps). Then
:func:`motioncnn_model.predict.predict` predicts the held-out store and
:func:`motioncnn_model.evaluate.evaluate` scores it. The baseline goes through the same
evaluation: each target's current velocity (the store's ``velocity``, world frame)
turned into the agent frame and extrapolated over the 80 future steps, the same
trajectory as all 6 modes with equal confidences, mapped to the world frame as
:func:`~rasterkit.frame.local_to_world` maps the model's.

Usage (a CPU run takes the whole budget, about 15 minutes by default)::

    python benchmarks/learning.py                       # CPU: resnet18 at 64 x 64
    python benchmarks/learning.py --budget-minutes 5 --size 224 --train-scenarios 300
    python benchmarks/learning.py --json learning.json

``benchmarks/gpu_check.py`` runs it as one of its sections (:func:`run_learning`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

#: The metrics printed (the full result dicts go to the JSON report).
#: (``AVG/...``: the mean over the object types and the 3, 5 and 8 s horizons, the
#: leaderboard's; ``..._15/``: the 8 s horizon, 2 Hz step 15.)
SUMMARY_KEYS = (
    "AVG/minADE",
    "AVG/minFDE",
    "AVG/MissRate",
    "AVG/mAP",
    "AVG_15/minFDE",
    "TYPE_VEHICLE_15/minADE",
    "TYPE_VEHICLE_15/minFDE",
)
FUTURE_STEPS = 80
DT = 0.1
Log = Callable[[str], None]


@dataclasses.dataclass
class LearningSetup:
    """The sizes and budget of one learning run (the command-line options)."""

    size: int = 64
    backbone: str = "resnet18"
    batch_size: int = 32
    train_scenarios: int = 120
    val_scenarios: int = 40
    train_selection: str = "all"
    budget_s: float = 900.0
    steps: int | None = None
    reserve_s: float = 60.0
    lr: float = 1e-3
    workers: int = 0
    data_procs: int = 2
    device: str = "auto"
    seed: int = 0


# ------------------------------------------------------------------------------ data


def scaled_spec(size: int | None) -> Any:
    """The default preset with its geometry scaled to ``size`` x ``size`` pixels (same
    metres covered, target on the middle row); the preset itself for None or 224."""
    from rasterkit.presets import get_preset

    spec = get_preset("motioncnn")
    g = spec.geometry
    if size is None or size == g.image_size[0]:
        return spec
    scale = size / g.image_size[0]
    geometry = dataclasses.replace(
        g,
        image_size=(size, size),
        pixels_per_metre=g.pixels_per_metre * scale,
        target_pixel=(g.target_pixel[0] * scale, g.target_pixel[1] * scale),
    )
    return dataclasses.replace(spec, geometry=geometry)


def write_scenes(root: Path, split: str, n: int, seed: int, procs: int) -> list[str]:
    """``n`` synthetic scenarios in shards under ``root/split`` (written by up to
    ``procs`` processes, one seed per shard derived from ``seed``); the shard paths."""
    from rasterkit.womd import write_example_dataset

    n_shards = max(1, min(n, 2 * max(procs, 1)))
    sizes = [n // n_shards + (k < n % n_shards) for k in range(n_shards)]
    dirs = [root / split / f"{k:03d}" for k in range(n_shards)]
    for d in dirs:
        d.mkdir(parents=True, exist_ok=True)
    jobs = [(str(d), 1, m, seed * 1000 + k) for k, (d, m) in enumerate(zip(dirs, sizes))]
    if procs <= 1 or n_shards == 1:
        return [write_example_dataset(*j, split=split)[0] for j in jobs]
    with ProcessPoolExecutor(min(procs, n_shards), mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(write_example_dataset, *j, split=split) for j in jobs]
        return [f.result()[0] for f in futures]


def convert_store(shards: list[str], out: str, size: int | None, selection: str) -> str:
    """Convert ``shards`` into the store ``out`` with :func:`scaled_spec` geometry."""
    from rasterkit.convert import ConvertOptions, convert

    options = ConvertOptions(spec=scaled_spec(size), selection=selection)
    convert(shards, out, options, workers=min(4, os.cpu_count() or 1))
    return out


def build_data(root: Path, setup: LearningSetup, log: Log) -> dict[str, Any]:
    """The training and held-out stores (disjoint scenarios) and their sizes."""
    from rasterkit.store import open_store

    t0 = time.perf_counter()
    train_shards = write_scenes(
        root, "training", setup.train_scenarios, 2 * setup.seed, setup.data_procs
    )
    val_shards = write_scenes(
        root, "validation", setup.val_scenarios, 2 * setup.seed + 1, setup.data_procs
    )
    train = convert_store(train_shards, str(root / "train.zarr"), setup.size, setup.train_selection)
    val = convert_store(val_shards, str(root / "val.zarr"), setup.size, "tracks_to_predict")
    tf, vf = open_store(train).sample_fields, open_store(val).sample_fields
    shared = set(tf["scenario_id"].tolist()) & set(vf["scenario_id"].tolist())
    if shared:
        raise RuntimeError(f"training and held-out sets share scenarios: {sorted(shared)[:5]}")
    data = {
        "train_store": train,
        "val_store": val,
        "train_scenarios": len(set(tf["scenario_id"].tolist())),
        "val_scenarios": len(set(vf["scenario_id"].tolist())),
        "train_samples": len(tf["scenario_id"]),
        "val_samples": len(vf["scenario_id"]),
        "val_agent_types": np.bincount(vf["agent_type"].astype(np.int64), minlength=4)[1:].tolist(),
        "seconds": time.perf_counter() - t0,
    }
    log(
        f"data: {data['train_samples']} training samples ({data['train_scenarios']} scenes, "
        f"--select {setup.train_selection}), {data['val_samples']} held-out samples "
        f"({data['val_scenarios']} scenes, tracks_to_predict), {setup.size} px, "
        f"{data['seconds']:.0f} s"
    )
    return data


# -------------------------------------------------------------------------- training


def make_trainer(setup: LearningSetup, train_store: str, out: Path) -> Any:
    """A :class:`~motioncnn_model.train.Trainer` of ``setup`` on ``train_store`` (no
    validation, no checkpoints: the loop here drives its loader and step)."""
    from motioncnn_model.config import (
        DataConfig,
        LoopConfig,
        ModelConfig,
        OptimConfig,
        RuntimeConfig,
        ScheduleConfig,
        TrainConfig,
    )
    from motioncnn_model.train import Trainer

    config = TrainConfig(
        data=DataConfig(train=[train_store]),
        model=ModelConfig(backbone=setup.backbone),
        optim=OptimConfig(batch_size=setup.batch_size, lr=setup.lr),
        schedule=ScheduleConfig(steps=setup.steps or 10**9),
        loop=LoopConfig(val_every=0, checkpoint_every=0, seed=setup.seed),
        runtime=RuntimeConfig(
            out=str(out),
            workers=setup.workers,
            device=setup.device,
            tensorboard=False,
            progress=False,
        ),
    )
    return Trainer(config)


def batches(trainer: Any) -> Iterator[dict[str, Any]]:
    """The trainer's batches, epoch after epoch (its loader, its sampler)."""
    while True:
        trainer.sampler.set_epoch(trainer.position.epoch, 0)
        yield from trainer.loader
        trainer.position.epoch += 1


def _sync(device: Any) -> None:
    """Wait for the device's queued work (CUDA steps run asynchronously)."""
    if device.type == "cuda":
        import torch

        torch.cuda.synchronize(device)


def _anneal(trainer: Any, steps_left: int) -> None:
    """One cosine from the base learning rate to ``eta_min`` over ``steps_left`` steps."""
    from motioncnn_model.train import build_scheduler

    schedule = dataclasses.replace(trainer.config.schedule, t0=max(1, steps_left + 1))
    cfg = dataclasses.replace(trainer.config, schedule=schedule)
    trainer.scheduler = build_scheduler(trainer.optimizer, cfg)


def train_for(trainer: Any, deadline: float, steps: int | None, log: Log) -> dict[str, Any]:
    """Train until ``steps`` (if given) or ``deadline`` (perf_counter time); the step
    count is fixed after a few timed steps so that the learning rate anneals to its
    end. Returns steps, seconds, rate and the loss curve (mean per tenth)."""
    calib_at = 12
    total = steps if steps is not None else 10**9
    if steps is not None:
        _anneal(trainer, steps)
    losses: list[Any] = []
    t0 = time.perf_counter()
    t_calib = t0
    step = 0
    try:
        for batch in batches(trainer):
            losses.append(trainer.train_step(batch))
            step += 1
            if step == 2:
                _sync(trainer.device)
                t_calib = time.perf_counter()
            if steps is None and step == calib_at:
                _sync(trainer.device)
                rate = (calib_at - 2) / max(time.perf_counter() - t_calib, 1e-9)
                left = int(rate * max(deadline - time.perf_counter(), 0.0) * 0.97)
                total = step + max(left, 1)
                _anneal(trainer, total - step)
                log(f"train: {rate:.2f} steps/s, {total} steps in the budget")
            if step % max(total // 10, 1) == 0:
                log(f"  step {step}/{total}: loss {float(losses[-1]):.1f}")
            if step >= total or (steps is None and time.perf_counter() >= deadline):
                break
    finally:
        trainer.loader.close()
    seconds = time.perf_counter() - t0
    curve = np.array([float(x) for x in losses])
    tenths = [float(c.mean()) for c in np.array_split(curve, min(10, len(curve)))]
    return {
        "steps": step,
        "seconds": seconds,
        "samples_per_s": step * trainer.config.optim.batch_size / max(seconds, 1e-9),
        "epochs": step * trainer.config.optim.batch_size / len(trainer.train_set),
        "loss_first": float(curve[0]),
        "loss_last": float(curve[-max(1, len(curve) // 10) :].mean()),
        "loss_tenths": tenths,
    }


# ------------------------------------------------------------------------ evaluation


def constant_velocity(store: Any, n_modes: int = 6) -> dict[str, np.ndarray]:
    """Constant-velocity predictions of every sample of ``store``, in the format of
    :func:`motioncnn_model.predict.predict`: the current velocity turned into the agent
    frame, extrapolated over 80 steps of 0.1 s, as ``n_modes`` equal modes."""
    from rasterkit.frame import local_to_world

    f = store.sample_fields
    yaw = f["yaw"].astype(np.float64)
    vx, vy = f["velocity"][:, 0].astype(np.float64), f["velocity"][:, 1].astype(np.float64)
    cos, sin = np.cos(yaw), np.sin(yaw)
    v_local = np.stack([cos * vx + sin * vy, -sin * vx + cos * vy], axis=-1)  # R(-yaw) v
    t = np.arange(1, FUTURE_STEPS + 1) * DT
    local = v_local[:, None, None, :] * t[None, None, :, None]
    local = np.repeat(local, n_modes, axis=1)  # (N, K, 80, 2)
    n = len(yaw)
    return {
        "confidences": np.full((n, n_modes), 1.0 / n_modes, np.float32),
        "trajectories": local.astype(np.float32),
        "trajectories_world": local_to_world(local, f["current_xy"], yaw).astype(np.float32),
        "object_id": f["object_id"],
        "scenario_id": f["scenario_id"],
        "agent_type": f["agent_type"],
    }


def held_out_metrics(trainer: Any, val_store: str) -> dict[str, Any]:
    """The WOMD metrics on ``val_store`` of the trained model (``model``) and of constant
    velocity (``constant_velocity``), and the seconds prediction and evaluation took."""
    from motioncnn_model.evaluate import evaluate
    from motioncnn_model.predict import predict
    from rasterkit.store import open_store

    t0 = time.perf_counter()
    preds = predict(trainer.model, val_store, batch_size=64, device=trainer.device)
    t_predict = time.perf_counter() - t0
    store = open_store(val_store)
    model = evaluate(store, preds)
    cv = evaluate(store, constant_velocity(store, n_modes=preds["confidences"].shape[1]))
    return {
        "model": model,
        "constant_velocity": cv,
        "predict_seconds": t_predict,
        "evaluate_seconds": time.perf_counter() - t0 - t_predict,
    }


# ------------------------------------------------------------------------- the run


def run_learning(
    setup: LearningSetup, workdir: Path, log: Log = print, *, start: float | None = None
) -> dict[str, Any]:
    """Build the data, train, evaluate (see the module doc); the report dict: setup,
    data, train, the metrics of both predictors, whether the model beats constant
    velocity on held-out minADE and minFDE, and the seconds taken."""
    start = time.perf_counter() if start is None else start
    deadline = start + setup.budget_s
    data = build_data(workdir, setup, log)
    trainer = make_trainer(setup, data["train_store"], workdir / "run")
    log(
        f"model: {setup.backbone}, {sum(p.numel() for p in trainer.model.parameters()):,} "
        f"parameters, batch {setup.batch_size}, on {trainer.device}"
    )
    train = train_for(trainer, deadline - setup.reserve_s, setup.steps, log)
    log(
        f"train: {train['steps']} steps in {train['seconds']:.0f} s "
        f"({train['samples_per_s']:.1f} samples/s, {train['epochs']:.1f} epochs), "
        f"loss {train['loss_first']:.0f} -> {train['loss_last']:.0f}"
    )
    metrics = held_out_metrics(trainer, data["val_store"])
    m, cv = metrics["model"], metrics["constant_velocity"]
    beats = all(m[k] < cv[k] for k in ("AVG/minADE", "AVG/minFDE"))
    return {
        "setup": dataclasses.asdict(setup),
        "data": {k: v for k, v in data.items() if not k.endswith("_store")},
        "train": train,
        "metrics": {"model": m, "constant_velocity": cv},
        "summary": {
            "model": {k: m[k] for k in SUMMARY_KEYS},
            "constant_velocity": {k: cv[k] for k in SUMMARY_KEYS},
        },
        "beats_constant_velocity": beats,
        "seconds": time.perf_counter() - start,
        "predict_seconds": metrics["predict_seconds"],
        "evaluate_seconds": metrics["evaluate_seconds"],
    }


def report_table(report: dict[str, Any]) -> str:
    """The held-out metrics of both predictors as a Markdown table."""
    names = [k.replace("TYPE_", "").replace("_15/", " 8 s ") for k in SUMMARY_KEYS]
    lines = ["| predictor | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    label = {
        "model": f"MotionCNN {report['setup']['backbone']}",
        "constant_velocity": "constant velocity",
    }
    for key, values in report["summary"].items():
        cells = " | ".join(f"{values[k]:.3f}" for k in SUMMARY_KEYS)
        lines.append(f"| {label[key]} | {cells} |")
    return "\n".join(lines)


def _parse(argv: list[str] | None) -> argparse.Namespace:
    d = LearningSetup()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument(
        "--budget-minutes",
        type=float,
        default=d.budget_s / 60,
        help="the whole run: data, training, evaluation [15]",
    )
    p.add_argument("--steps", type=int, help="train exactly this many steps instead")
    p.add_argument("--size", type=int, default=d.size, help="raster pixels [64]")
    p.add_argument("--backbone", default=d.backbone)
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--train-scenarios", type=int, default=d.train_scenarios)
    p.add_argument("--val-scenarios", type=int, default=d.val_scenarios)
    p.add_argument(
        "--train-select", default=d.train_selection, help="selection of the training samples [all]"
    )
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--workers", type=int, default=d.workers, help="loader workers [0]")
    p.add_argument("--data-procs", type=int, default=min(8, os.cpu_count() or 1))
    p.add_argument(
        "--reserve-seconds",
        type=float,
        default=d.reserve_s,
        help="time kept for prediction and evaluation [60]",
    )
    p.add_argument("--device", default=d.device)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--workdir", type=Path, help="keep the data and run here")
    p.add_argument("--json", type=Path, help="write the report here")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Command line: run, print the table, optionally write the JSON report."""
    args = _parse(argv)
    setup = LearningSetup(
        size=args.size,
        backbone=args.backbone,
        batch_size=args.batch_size,
        train_scenarios=args.train_scenarios,
        val_scenarios=args.val_scenarios,
        train_selection=args.train_select,
        budget_s=args.budget_minutes * 60,
        steps=args.steps,
        reserve_s=args.reserve_seconds,
        lr=args.lr,
        workers=args.workers,
        data_procs=args.data_procs,
        device=args.device,
        seed=args.seed,
    )
    start = time.perf_counter()
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="motioncnn-learning-"))
    workdir.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("RASTERKIT_CACHE_DIR", str(workdir / "cache"))

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - start:6.0f} s] {msg}", file=sys.stderr, flush=True)

    try:
        report = run_learning(setup, workdir, log, start=start)
    finally:
        if args.workdir is None:
            shutil.rmtree(workdir, ignore_errors=True)
    print(report_table(report))
    verdict = "beats" if report["beats_constant_velocity"] else "does NOT beat"
    print(
        f"\nheld out: the model {verdict} constant velocity on minADE and minFDE "
        f"({report['train']['steps']} steps, {report['seconds'] / 60:.1f} min in all)"
    )
    if args.json:
        args.json.write_text(json.dumps(report, indent=2, default=_json_default) + "\n")
    return 0


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.integer, np.floating)):
        v = value.item()
        return None if isinstance(v, float) and not math.isfinite(v) else v
    raise TypeError(f"not JSON-able: {type(value)}")


if __name__ == "__main__":
    sys.exit(main())
