"""Pictures of predictions: frames, pixels of the drawn modes and ground truth, grid, CLI."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from motioncnn_model.visualize import (
    GT_COLOUR,
    RASTER_ORIGIN,
    agent_to_pixel,
    mode_colour,
    prediction_figure,
    prediction_grid,
    render_predictions,
    sample_prediction_figure,
    world_to_agent,
)
from rasterkit import viz
from rasterkit_cli.motioncnn_visualize import visualize_command

SCALE = 3


@pytest.fixture(scope="module")
def store(example_store):
    return example_store


def fan_local(k: int = 6) -> np.ndarray:
    """(K, 80, 2) agent-frame modes: straight lines fanning out, ending 8 m apart."""
    t = (np.arange(80) + 1) / 80.0
    ends = np.stack([np.full(k, 40.0), 8.0 * (np.arange(k) - (k - 1) / 2)], axis=-1)
    return t[None, :, None] * ends[:, None, :]


def fan_predictions(rotation, store) -> dict[str, np.ndarray]:
    """Predictions whose every sample has the fan of modes in its own agent frame."""
    f = store.sample_fields
    local = np.broadcast_to(fan_local(), (len(store), 6, 80, 2))
    world = np.stack(
        [local[i] @ rotation(float(f["yaw"][i])).T + f["current_xy"][i] for i in range(len(store))]
    ).astype(np.float32)
    conf = np.array([0.1, 0.3, 0.05, 0.25, 0.2, 0.1], np.float32)
    return {
        "confidences": np.tile(conf, (len(store), 1)),
        "trajectories_world": world,
        "object_id": f["object_id"],
        "scenario_id": f["scenario_id"],
    }


def figure_pixel(store, local_xy: np.ndarray) -> tuple[int, int]:
    """(row, column) in a figure of agent-frame metres ``local_xy`` (2,)."""
    x, y = agent_to_pixel(local_xy, store.raster_spec["geometry"], SCALE)
    return round(y) + RASTER_ORIGIN[1], round(x) + RASTER_ORIGIN[0]


def test_world_to_agent_inverts_the_store_frame(rotation, store):
    i = 5
    sample = store[i]
    local = np.array([[3.0, -2.0], [10.0, 4.0]])
    world = local @ rotation(float(sample["yaw"])).T + sample["current_xy"]
    np.testing.assert_allclose(world_to_agent(world, sample["current_xy"], sample["yaw"]), local)
    # The store's own future, in the world, comes back to future_xy.
    scene = store.get_sample_scene(i)
    gt = scene["gt_trajectory"][scene["agent_slot"], 11:, :2]
    ok = sample["future_valid"]
    back = world_to_agent(gt, sample["current_xy"], sample["yaw"])
    np.testing.assert_allclose(back[ok], sample["future_xy"][ok], atol=1e-3)


def test_figure_shows_each_mode_in_its_colour_at_its_pixels(rotation, store):
    preds = fan_predictions(rotation, store)
    index = 3
    fig = sample_prediction_figure(store, preds, index, scale=SCALE)
    assert fig.dtype == np.uint8 and fig.ndim == 3
    local = fan_local()
    plain = prediction_figure(
        store[index],
        store.channel_names,
        store.raster_spec,
        np.zeros((0, 80, 2)),
        np.zeros(0),
        scale=SCALE,
        show_ground_truth=False,
    )
    for k in range(6):
        colour = np.array(mode_colour(k))
        # The end dot and a mid-line point of mode k carry its exact colour ...
        for step in (79, 39):
            r, c = figure_pixel(store, local[k, step])
            assert (fig[r, c] == colour).all(), (k, step, fig[r, c])
        # ... which the raster alone never shows.
        x0, y0 = RASTER_ORIGIN
        raster_area = plain[y0 : y0 + 224 * SCALE, x0 : x0 + 224 * SCALE]
        assert not (raster_area == colour).all(-1).any()
        # The legend shows every mode's colour beside the raster.
        legend = fig[:, RASTER_ORIGIN[0] + 224 * SCALE + 1 :]
        assert (legend == colour).all(-1).sum() > 20
    # The ground truth (green) is drawn where the store's future is, unless a mode covers it.
    sample = store[index]
    ok = np.nonzero(sample["future_valid"])[0]
    assert ok.size
    hits = [
        (fig[figure_pixel(store, sample["future_xy"][j])] == GT_COLOUR).all() for j in ok[9::10]
    ]
    assert np.mean(hits) > 0.5
    no_gt = sample_prediction_figure(store, preds, index, scale=SCALE, show_ground_truth=False)
    assert (no_gt == GT_COLOUR).all(-1).sum() < (fig == GT_COLOUR).all(-1).sum()


def test_the_most_confident_mode_is_drawn_on_top(rotation, store):
    preds = fan_predictions(rotation, store)
    preds["trajectories_world"] = preds["trajectories_world"].copy()
    preds["trajectories_world"][:, :] = preds["trajectories_world"][:, 1:2]  # all modes equal
    fig = sample_prediction_figure(store, preds, 0, scale=SCALE)
    r, c = figure_pixel(store, fan_local()[1, 79])
    assert (fig[r, c] == mode_colour(1)).all()  # mode 1 has the highest confidence, 0.3


def test_grid_and_png(rotation, store, tmp_path):
    preds = fan_predictions(rotation, store)
    one = sample_prediction_figure(store, preds, 0, scale=2)
    grid = prediction_grid(store, preds, [0, 7, 20], columns=2, scale=2)
    assert grid.shape == (2 * one.shape[0], 2 * one.shape[1], 3)
    np.testing.assert_array_equal(grid[: one.shape[0], : one.shape[1]], one)
    path = render_predictions(store, preds, [1], tmp_path / "pics" / "one.png", scale=2)
    png = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(png, sample_prediction_figure(store, preds, 1, scale=2))
    missing = {k: v[1:] for k, v in preds.items()}
    with pytest.raises(KeyError, match="no prediction for sample 0"):
        sample_prediction_figure(store, missing, 0)


def test_cli_visualize_writes_a_png(rotation, store, tmp_path):
    np.savez(tmp_path / "p.npz", **fan_predictions(rotation, store))
    out = tmp_path / "grid.png"
    args = ["--store", store.url, "--predictions", str(tmp_path / "p.npz"), "-o", str(out)]
    result = CliRunner().invoke(visualize_command, [*args, "--index", "2", "--index", "9"])
    assert result.exit_code == 0, result.output
    img = cv2.imread(str(out))
    one = sample_prediction_figure(store, fan_predictions(rotation, store), 2)
    assert img.shape == (one.shape[0], 2 * one.shape[1], 3)
    result = CliRunner().invoke(visualize_command, [*args, "--index", "999"])
    assert result.exit_code != 0 and "out of range" in result.output
    help_text = CliRunner().invoke(visualize_command, ["--help"]).output
    for option in ("--store", "--predictions", "--index", "--out", "--scale"):
        assert option in help_text
    assert viz.save_png  # the PNG writer used
