"""The benchmark scripts that check the model: ``benchmarks/gpu_check.py`` in its small
CPU mode (every section runs and passes, so the GPU script does not rot between GPU
runs) and the constant-velocity baseline of ``benchmarks/learning.py``."""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import subprocess
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

pytest.importorskip("torch")

REPO = Path(__file__).resolve().parent.parent
BENCHMARKS = REPO / "benchmarks"
SECTIONS = ("data", "step", "e2e", "overfit", "predict", "ddp", "learning")


def _module(name: str) -> ModuleType:
    """A script of benchmarks/ imported as a module (its folder on sys.path, as when
    it runs)."""
    if str(BENCHMARKS) not in sys.path:
        sys.path.insert(0, str(BENCHMARKS))
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_gpu_check_small_mode_runs_and_passes_every_section(tmp_path: Path) -> None:
    out = tmp_path / "out.json"
    proc = subprocess.run(
        [sys.executable, str(BENCHMARKS / "gpu_check.py"), "--small", "--json", str(out)],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    doc = json.loads(out.read_text())
    rows = doc["rows"]
    assert doc["small"] is True and doc["failed"] == 0
    assert {r["section"] for r in rows} == set(SECTIONS)
    for row in rows:
        assert row["check"] != "(section)", row  # no section failed or was skipped whole
        if row["status"] == "skip":  # only torch.compile is left out of the small mode
            assert "compile" in row["result"], row
        elif "on a GPU" in row["result"] or "does not beat" in row["result"]:
            assert row["status"] == "info", row  # a target that does not apply here
        else:
            assert row["status"] == "pass", row  # pass: ran, and met its target if any
            assert "target >=" not in row["result"] and "does not" not in row["result"], row
    checks = {(r["section"], r["check"]) for r in rows if r["status"] in ("pass", "info")}
    assert ("e2e", "test_resnet end to end from the store") in checks
    assert ("e2e", "test_resnet end to end from shards") in checks
    assert ("ddp", "torchrun train --ddp") in checks
    steps = [r for r in rows if r["section"] == "step" and r["status"] == "pass"]
    assert {r["check"] for r in steps} == {"test_resnet step alone", "resnet18 step alone"}
    assert all(r["samples_per_s"] > 0 for r in steps if "batch" in r["setting"])
    # the table on stdout has the same rows
    table = [line for line in proc.stdout.splitlines() if line.startswith("| ")]
    assert len(table) == len(rows) + 1  # and the header


def test_constant_velocity_baseline_extrapolates_the_current_velocity(small_store: str) -> None:
    learning = _module("learning")
    from motioncnn_model.evaluate import evaluate
    from motioncnn_model.predict import local_to_world
    from rasterkit.store import open_store

    store = open_store(small_store)
    f = store.sample_fields
    cv = learning.constant_velocity(store)
    n = len(store)
    assert cv["confidences"].shape == (n, 6) and np.allclose(cv["confidences"], 1 / 6)
    assert cv["trajectories"].shape == (n, 6, 80, 2)
    assert (cv["trajectories"] == cv["trajectories"][:, :1]).all()  # 6 equal modes
    # in the agent frame: speed x time along the velocity's direction
    speed = np.linalg.norm(f["velocity"], axis=1)
    travelled = np.linalg.norm(cv["trajectories"][:, 0, -1], axis=-1)
    np.testing.assert_allclose(travelled, 8.0 * speed, rtol=1e-4, atol=1e-4)
    # the first future step is where the target is 0.1 s later (smooth synthetic motion)
    first = np.linalg.norm(cv["trajectories"][:, 0, 0] - f["future_xy"][:, 0], axis=-1)
    assert first[f["future_valid"][:, 0]].max() < 0.05
    # the world frame is the agent frame mapped back, as predict() maps the model's
    world = local_to_world(cv["trajectories"], f["current_xy"], f["yaw"])
    np.testing.assert_allclose(cv["trajectories_world"], world, atol=1e-3)
    metrics = evaluate(store, cv)
    oracle = dict(cv)
    local = np.repeat(f["future_xy"][:, None], 6, axis=1)
    oracle["trajectories_world"] = local_to_world(local, f["current_xy"], f["yaw"])
    perfect = evaluate(store, oracle)
    assert perfect["AVG/minADE"] < 1e-4 < metrics["AVG/minADE"] < metrics["AVG/minFDE"]


def test_scaled_spec_keeps_the_metres_covered() -> None:
    learning = _module("learning")
    full, small = learning.scaled_spec(None).geometry, learning.scaled_spec(64).geometry
    assert small.image_size == (64, 64)
    assert small.image_size[0] / small.pixels_per_metre == pytest.approx(
        full.image_size[0] / full.pixels_per_metre
    )
    assert small.target_pixel == (16.0, 32.0)


class _OutOfMemoryAbove:
    """A trainer stand-in whose step runs out of CUDA memory above ``limit`` samples."""

    def __init__(self, limit: int) -> None:
        import torch

        self.limit = limit
        self.tried: list[int] = []
        self.optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=0.1)

    def train_step(self, batch: dict) -> None:
        import torch

        n = int(batch["raster"].shape[0])
        self.tried.append(n)
        if n > self.limit:
            raise torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")


@pytest.mark.slow
def test_gpu_check_finds_the_largest_batch_by_doubling_until_out_of_memory(
    tmp_path: Path,
) -> None:
    gpu_check = _module("gpu_check")
    args = argparse.Namespace(small=True, device="cpu", compile=False, seconds=1.0)
    mode = dataclasses.replace(gpu_check.make_mode(args), batch=4, batch_cap=1024)
    run = gpu_check.Run(mode, 60.0, tmp_path)
    run.start = time.perf_counter()  # the whole budget ahead (not since the import)
    run.deadline = run.start + 60.0
    trainer = _OutOfMemoryAbove(limit=40)
    assert gpu_check.largest_batch(run, trainer, (25, 8, 8)) == (32, "OOM at 64")
    assert sorted(set(trainer.tried)) == [8, 16, 32, 64]  # two steps each until the error
    assert gpu_check.largest_batch(run, _OutOfMemoryAbove(limit=10**6), (25, 8, 8)) == (
        1024,
        "cap 1024",
    )
    # other errors are not mistaken for running out of memory
    assert gpu_check.is_oom(RuntimeError("CUDA error: out of memory"))
    assert not gpu_check.is_oom(RuntimeError("shape mismatch"))
