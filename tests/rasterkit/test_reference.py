"""The motioncnn-reference preset reproduces the authors' golden rasters on the real record."""

from __future__ import annotations

import numpy as np
import pytest

from rasterkit.convert import ConvertOptions, convert
from rasterkit.presets import get_preset
from rasterkit.store import open_store

pytestmark = pytest.mark.real


@pytest.fixture(scope="module")
def reference_store(real_record, tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "ref.zarr"
    convert([str(real_record)], str(out), ConvertOptions(spec=get_preset("motioncnn-reference")))
    return open_store(str(out))


def _iou(a: np.ndarray, b: np.ndarray, background: int) -> float:
    x, y = a != background, b != background
    union = (x | y).sum()
    return 1.0 if union == 0 else float((x & y).sum() / union)


def test_every_golden_raster_matches(reference_store, reference_dir):
    goldens = sorted(reference_dir.glob("*.npz"))
    assert len(goldens) == 8
    by_id = {int(s["object_id"]): s for s in reference_store}
    assert len(by_id) == len(reference_store) == 8
    for path in goldens:
        g = np.load(path)
        sample = by_id[int(g["object_id"])]
        assert sample["scenario_id"] == str(g["scenario_id"])
        assert sample["agent_type"] == int(g["self_type"][0])
        golden = g["raster"].transpose(2, 0, 1)  # golden is H x W x C
        assert sample["raster"].shape == golden.shape == (25, 224, 224)
        for c in range(25):
            bg = 255 if c < 3 else 0
            iou = _iou(sample["raster"][c], golden[c], bg)
            assert iou >= 0.99, f"{path.name} channel {c}: IoU {iou:.4f}"


def test_targets_match_golden_to_0_1_mm(reference_store, reference_dir):
    by_id = {int(s["object_id"]): s for s in reference_store}
    for path in sorted(reference_dir.glob("*.npz")):
        g = np.load(path)
        s = by_id[int(g["object_id"])]
        valid = g["future_val_marginal"].astype(bool)
        np.testing.assert_array_equal(s["future_valid"], valid)
        np.testing.assert_allclose(s["future_xy"][valid], g["gt_marginal"][valid], atol=1e-4)
        np.testing.assert_allclose(s["current_xy"], g["shift"][0], atol=1e-4)
        assert s["yaw"] == pytest.approx(float(g["yaw"]), abs=1e-6)
        # The stored transform maps the local future back to the golden world future.
        c, si = np.cos(s["yaw"]), np.sin(s["yaw"])
        world = s["future_xy"] @ np.array([[c, si], [-si, c]]) + s["current_xy"]
        np.testing.assert_allclose(world[valid], g["_gt_marginal"][valid], atol=1e-3)


def test_default_preset_differs_where_the_spec_says(real_record, reference_store, tmp_path):
    out = tmp_path / "default.zarr"
    convert([str(real_record)], str(out), ConvertOptions(spec=get_preset("motioncnn")))
    store = open_store(str(out))
    assert store.attrs["raster"]["preset"] == "motioncnn"
    assert store.channel_names != reference_store.channel_names
    assert len(store) == 8
    scene = store.get_scene(0)
    slot0 = int(np.flatnonzero(scene["gt_object_id"] == 0)[0])
    assert scene["gt_valid"][slot0, 10]  # the record has a valid agent with id 0
    p = scene["gt_trajectory"][slot0, 10, :2]
    seen = 0
    for new, ref in zip(store, reference_store):
        # Three map channels that carry different information.
        lanes, bounds = new["raster"][0] > 0, new["raster"][1] > 0
        assert lanes.any() and bounds.any() and (lanes != bounds).mean() > 0.01
        # Where the id-0 agent stands now: drawn by the default, never by the reference.
        c, si = np.cos(new["yaw"]), np.sin(new["yaw"])
        local = (p - new["current_xy"]) @ np.array([[c, -si], [si, c]])
        col, row = np.round(local * 1.3125 + (56, 112)).astype(int)
        if 0 <= col < 224 and 0 <= row < 224:
            seen += 1
            assert new["raster"][24, row, col] == 255
            assert ref["raster"][24, row, col] == 0
    assert seen > 0


def test_coverage_fill_draws_the_golden_boxes(real_record, reference_dir):
    """The default ``coverage`` box fill, swapped into the reference preset, against the
    authors' OpenCV boxes: the same boxes, each pixel a box touches (so slightly more)."""
    from rasterkit.rasterize import Rasterizer
    from rasterkit.womd import iter_records, parse_scene

    coverage = {"fill": "coverage"}
    spec = get_preset("motioncnn-reference").with_layers(
        params={"target_history": coverage, "other_agents": coverage}
    )
    rasterizer = Rasterizer(spec)
    ((_, raw),) = list(iter_records(str(real_record)))
    scene = parse_scene(raw)
    for path in sorted(reference_dir.glob("*.npz")):
        g = np.load(path)
        (slot,) = np.flatnonzero(scene.agents.id == int(g["object_id"]))
        ours = rasterizer.render(scene, rasterizer.frames(scene, [int(slot)]))[0] > 0
        golden = g["raster"].transpose(2, 0, 1) > 0
        for channels in (slice(3, 14), slice(14, 25)):  # target history, other agents
            a, b = ours[channels], golden[channels]
            overlap = (a & b).sum()
            assert overlap / b.sum() >= 0.95, f"{path.name}: golden pixels missed"
            assert overlap / (a | b).sum() >= 0.75, f"{path.name}: boxes differ"
            assert a.sum() <= 1.4 * b.sum(), f"{path.name}: boxes too large"
