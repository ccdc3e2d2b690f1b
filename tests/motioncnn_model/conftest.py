"""The model tests: timm is imported once, through the package's own import helper
(it works around a torchvision build that does not match torch).

Shared helpers of the evaluation, submission and picture tests, as fixtures:
``example_store`` (the synthetic example store, converted once per session),
``real_cli_store`` (the real record's store) and the helpers that build predictions from
a store's own ground truth (``rotation``, ``to_world``, ``gt_future_world``,
``predictions_from_store``, ``shuffled``).
"""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

if importlib.util.find_spec("torch") and importlib.util.find_spec("timm"):
    from motioncnn_model.model import import_timm

    import_timm()


# ------------------------------------------------------------------------------ helpers


def _convert_store(tmp_path_factory: pytest.TempPathFactory, name: str, args: list[str]) -> Path:
    """Convert once per test session (shared by the test modules) and return the path."""
    from rasterkit_cli.rasterkit import main as rasterkit

    path = tmp_path_factory.getbasetemp() / name
    if not (path / "zarr.json").exists():
        result = CliRunner().invoke(rasterkit, ["convert", *args, str(path), "-j", "1", "-q"])
        assert result.exit_code == 0, result.output
    return path


def _rotation(yaw: float) -> np.ndarray:
    """R(yaw), so that world = R(yaw) local + current_xy."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


def _to_world(store, local: np.ndarray) -> np.ndarray:
    """Agent-frame modes ``(N, K, 80, 2)`` of every store sample in world coordinates."""
    f = store.sample_fields
    out = np.empty(local.shape, np.float64)
    for i in range(len(store)):
        out[i] = local[i] @ _rotation(float(f["yaw"][i])).T + f["current_xy"][i]
    return out.astype(np.float32)


def _gt_future_world(store) -> tuple[np.ndarray, np.ndarray]:
    """The store's own ground-truth futures ``(N, 80, 2)`` (world) and validity ``(N, 80)``."""
    xy = np.empty((len(store), 80, 2), np.float32)
    valid = np.empty((len(store), 80), bool)
    for i in range(len(store)):
        scene = store.get_sample_scene(i)
        xy[i] = scene["gt_trajectory"][scene["agent_slot"], 11:, :2]
        valid[i] = scene["gt_valid"][scene["agent_slot"], 11:]
    return xy, valid


def _predictions_from_store(
    store,
    *,
    offsets: np.ndarray | None = None,
    confidences: np.ndarray | None = None,
    k: int = 6,
) -> dict[str, np.ndarray]:
    """Predictions dict (the keys ``motioncnn predict`` saves) from the store's own ground
    truth: mode m = GT future + ``offsets[m]`` (world metres, (K, 80, 2) or (K, 2));
    default: mode 0 exact, the others 10 m, 20 m, ... off in x."""
    f = store.sample_fields
    gt, _ = _gt_future_world(store)
    if offsets is None:
        offsets = np.zeros((k, 2))
        offsets[:, 0] = 10.0 * np.arange(k)
    offsets = np.asarray(offsets, np.float64)
    if offsets.ndim == 2:
        offsets = np.broadcast_to(offsets[:, None, :], (offsets.shape[0], 80, 2))
    k = offsets.shape[0]
    world = (gt[:, None].astype(np.float64) + offsets[None]).astype(np.float32)
    if confidences is None:
        confidences = np.full(k, 0.02)
        confidences[0] = 0.9
    conf = np.broadcast_to(np.asarray(confidences, np.float32), (len(store), k)).copy()
    local = np.empty_like(world)
    for i in range(len(store)):
        rot = _rotation(float(f["yaw"][i]))
        local[i] = (world[i] - f["current_xy"][i]) @ rot
    return {
        "confidences": conf,
        "trajectories": local,
        "trajectories_world": world,
        "object_id": f["object_id"].copy(),
        "scenario_id": f["scenario_id"].copy(),
        "agent_type": f["agent_type"].copy(),
    }


def _shuffled(preds: dict[str, np.ndarray], seed: int = 0) -> dict[str, np.ndarray]:
    """The same predictions with their rows in a random order."""
    perm = np.random.default_rng(seed).permutation(len(preds["object_id"]))
    return {k: v[perm] for k, v in preds.items()}


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="session")
def example_store(tmp_path_factory: pytest.TempPathFactory):
    """The synthetic example store (8 scenarios, 56 agents over 2 parts)."""
    from rasterkit.store import open_store

    return open_store(_convert_store(tmp_path_factory, "example.zarr", ["--example"]))


@pytest.fixture(scope="session")
def real_cli_store(tmp_path_factory: pytest.TempPathFactory, real_record: Path):
    """The store of the real WOMD record (one scenario, 8 agents), converted by
    ``rasterkit convert`` (an open store; the root conftest's ``real_store`` is a path)."""
    from rasterkit.store import open_store

    return open_store(_convert_store(tmp_path_factory, "real.zarr", [str(real_record)]))


@pytest.fixture(scope="session")
def rotation() -> Callable[[float], np.ndarray]:
    """``rotation(yaw)``: R(yaw), so that world = R(yaw) local + current_xy."""
    return _rotation


@pytest.fixture(scope="session")
def to_world() -> Callable[..., np.ndarray]:
    """``to_world(store, local)``: agent-frame modes of every store sample in the world."""
    return _to_world


@pytest.fixture(scope="session")
def gt_future_world() -> Callable[..., tuple[np.ndarray, np.ndarray]]:
    """``gt_future_world(store)``: the store's own ground-truth futures and validity."""
    return _gt_future_world


@pytest.fixture(scope="session")
def predictions_from_store() -> Callable[..., dict[str, np.ndarray]]:
    """``predictions_from_store(store, *, offsets=None, confidences=None, k=6)``: a
    predictions dict from the store's own ground truth."""
    return _predictions_from_store


@pytest.fixture(scope="session")
def shuffled() -> Callable[..., dict[str, np.ndarray]]:
    """``shuffled(preds, seed=0)``: the same predictions with their rows in a random order."""
    return _shuffled
