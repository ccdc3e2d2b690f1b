"""predict(): softmax confidences, agent-frame trajectories and their world-frame images."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")


from motioncnn_model.model import MotionCNN  # noqa: E402
from motioncnn_model.predict import predict  # noqa: E402
from motioncnn_model.predictions import PREDICTION_KEYS, save_predictions  # noqa: E402
from rasterkit.frame import local_to_world  # noqa: E402
from rasterkit.store import open_store  # noqa: E402


def rotate(points: np.ndarray, angle: float) -> np.ndarray:
    """Points (..., 2) rotated by ``angle`` with an explicit matrix, in float64."""
    c, s = math.cos(angle), math.sin(angle)
    r = np.array([[c, -s], [s, c]])
    return np.asarray(points, dtype=np.float64) @ r.T


def test_predict_world_frame_round_trip(small_store, small_val_store, tmp_path: Path) -> None:
    stores = [small_store, small_val_store]
    torch.manual_seed(0)
    model = MotionCNN("test_resnet", in_channels=25)
    with torch.no_grad():  # spread the outputs so that the rotation matters
        model.head.bias.mul_(50.0)
    preds = predict(model, stores, batch_size=16, device="cpu")
    assert set(preds) == set(PREDICTION_KEYS)
    opened = [open_store(s) for s in stores]
    n = sum(len(s) for s in opened)
    assert preds["confidences"].shape == (n, 6)
    np.testing.assert_allclose(preds["confidences"].sum(-1), 1.0, rtol=1e-5)
    assert preds["trajectories"].shape == preds["trajectories_world"].shape == (n, 6, 80, 2)
    assert preds["index"].tolist() == list(range(n))
    samples = [s[i] for s in opened for i in range(len(s))]
    for row, sample in enumerate(samples):
        assert preds["object_id"][row] == sample["object_id"]
        assert preds["scenario_id"][row] == sample["scenario_id"]
        assert preds["agent_type"][row] == sample["agent_type"]
        c = sample["current_xy"].astype(np.float64)
        yaw = float(sample["yaw"])
        local = preds["trajectories"][row]
        world = rotate(local, yaw) + c  # world = R(yaw) local + c
        np.testing.assert_allclose(preds["trajectories_world"][row], world, rtol=1e-6, atol=1e-3)
        back = rotate(preds["trajectories_world"][row].astype(np.float64) - c, -yaw)
        np.testing.assert_allclose(back, local, atol=2e-3)  # local = R(-yaw) (world - c)
    # the same model output, same order, in batches of another size
    again = predict(model, stores, batch_size=5, device="cpu")
    np.testing.assert_allclose(again["trajectories"], preds["trajectories"], rtol=1e-5, atol=1e-4)
    path = tmp_path / "preds.npz"
    save_predictions(preds, path)
    loaded = np.load(path)
    assert set(loaded.files) == set(PREDICTION_KEYS)
    assert np.array_equal(loaded["scenario_id"], preds["scenario_id"])


@pytest.mark.real
def test_world_transform_matches_the_stored_ground_truth(real_store, real_record: Path) -> None:
    """local_to_world of the stored agent-frame futures gives the scene's world tracks."""
    store = open_store(real_store)
    checked = 0
    for i in range(len(store)):
        sample = store[i]
        scene = store.get_sample_scene(i)
        slot = scene["agent_slot"]
        gt_world = scene["gt_trajectory"][slot, 11:, :2].astype(np.float64)
        valid = scene["gt_valid"][slot, 11:]
        assert np.array_equal(valid, sample["future_valid"])
        world = local_to_world(sample["future_xy"][None], sample["current_xy"][None], sample["yaw"])
        np.testing.assert_allclose(world[0][valid], gt_world[valid], atol=2e-3)
        checked += int(valid.sum())
    assert checked > 100


def test_predict_refuses_rasters_the_model_does_not_take(small_store) -> None:
    model = MotionCNN("test_resnet", in_channels=26)
    with pytest.raises(ValueError, match="have 25 raster channels, the model takes 26"):
        predict(model, [small_store], batch_size=4, device="cpu")
    model = MotionCNN("test_resnet", in_channels=25)
    model.channel_names = list(reversed(open_store(small_store).channel_names))
    with pytest.raises(ValueError, match="differ from those the model was trained on"):
        predict(model, [small_store], batch_size=4, device="cpu")


def test_devices_are_checked_with_a_reason() -> None:
    from motioncnn_model.loader import resolve_device

    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="unknown device 'gpu'"):
        resolve_device("gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA GPU is available"):
            resolve_device("cuda")
    else:
        with pytest.raises(ValueError, match="CUDA GPU"):
            resolve_device(f"cuda:{torch.cuda.device_count()}")
