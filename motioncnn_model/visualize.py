"""Pictures of predictions: a sample's raster with its predicted modes and ground truth.

In the style of figure 1 of the MotionCNN paper: the raster's colour composite
(:func:`rasterkit.viz.composite`) enlarged, the ground-truth future in green, each predicted
mode as a line coloured by mode index with a dot every second, and a legend of the modes'
confidences (most confident first). Only OpenCV and numpy are used.

The predicted modes drawn are the predictions' world-frame trajectories brought into the
sample's agent frame (``local = R(yaw)^T (world - current_xy)``), i.e. exactly what is
evaluated and submitted.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from motioncnn_model.metrics import ObjectType
from motioncnn_model.predictions import Predictions, subsample_2hz
from rasterkit import viz
from rasterkit.frame import world_to_local
from rasterkit.sample_index import SampleSource

__all__ = [
    "GT_COLOUR",
    "MODE_COLOURS",
    "RASTER_ORIGIN",
    "agent_to_pixel",
    "mode_colour",
    "prediction_figure",
    "prediction_grid",
    "render_predictions",
    "sample_prediction_figure",
    "world_to_agent",
]

#: RGB colour of mode k is ``MODE_COLOURS[k % 6]``; none of them occurs in a composite.
MODE_COLOURS: tuple[tuple[int, int, int], ...] = (
    (255, 0, 255),  # magenta
    (0, 200, 230),  # cyan
    (230, 210, 0),  # yellow
    (0, 0, 0),  # black
    (255, 120, 170),  # pink
    (0, 120, 120),  # teal
)
#: RGB colour of the ground-truth future (as ``rasterkit.viz.draw_trajectory``).
GT_COLOUR: tuple[int, int, int] = (0, 160, 0)
_FONT = cv2.FONT_HERSHEY_SIMPLEX
_TEXT = (0, 0, 0)
_TITLE_H = 40
_LEGEND_W = 200
_MARGIN = 10
#: (x, y) of the enlarged raster's top-left pixel in a :func:`prediction_figure`.
RASTER_ORIGIN: tuple[int, int] = (_MARGIN, _TITLE_H)


def mode_colour(k: int) -> tuple[int, int, int]:
    """The RGB colour of mode ``k``."""
    return MODE_COLOURS[k % len(MODE_COLOURS)]


def world_to_agent(world_xy: np.ndarray, current_xy: np.ndarray, yaw: float) -> np.ndarray:
    """World positions ``[..., 2]`` in one sample's agent frame
    (:func:`rasterkit.frame.world_to_local` of that one frame)."""
    world = np.asarray(world_xy, dtype=np.float64)
    return world_to_local(world[None], np.asarray(current_xy)[None], np.asarray([yaw]))[0]


def agent_to_pixel(
    local_xy: np.ndarray, geometry: Mapping[str, Any], scale: float = 1.0
) -> np.ndarray:
    """Pixel coordinates ``[..., 2]`` (x = column, y = row) of agent-frame metres in a raster
    enlarged ``scale`` times, as :func:`rasterkit.viz.draw_trajectory` places them."""
    ppm = float(geometry["pixels_per_metre"]) * scale
    cx, cy = (float(v) * scale for v in geometry["target_pixel"])
    xy = np.asarray(local_xy, dtype=np.float64)
    return np.stack([xy[..., 0] * ppm + cx, xy[..., 1] * ppm + cy], axis=-1)


def _type_name(agent_type: Any) -> str:
    try:
        return ObjectType(int(agent_type)).name.removeprefix("TYPE_").lower()
    except (TypeError, ValueError):
        return str(agent_type)


def _min_errors(
    local: np.ndarray, future_xy: np.ndarray, future_valid: np.ndarray
) -> tuple[float, float] | None:
    """(minADE, minFDE) of one sample at 2 Hz over 8 s, as the metrics define them (FDE is
    NaN when the last step is invalid); None without a valid 2 Hz step or without modes."""
    valid = subsample_2hz(np.asarray(future_valid)[:, None])[:, 0]
    if not valid.any() or not len(local):
        return None
    dist = np.linalg.norm(subsample_2hz(local) - subsample_2hz(future_xy)[None], axis=-1)
    ade = float(np.where(valid, dist, 0.0).sum(-1).min() / valid.sum())
    fde = float(dist[:, -1].min()) if valid[-1] else float("nan")
    return ade, fde


def _draw_raster(
    sample: Mapping[str, Any],
    channel_names: Sequence[str],
    spec: Mapping[str, Any],
    traj: np.ndarray,
    order: np.ndarray,
    scale: int,
    show_ground_truth: bool,
) -> np.ndarray:
    """The enlarged colour composite with the ground truth and the modes (the best on top)."""
    geometry = spec["geometry"]
    raster = np.asarray(sample["raster"])
    comp = viz.composite(raster, channel_names, viz.channel_roles(spec), viz.map_background(spec))
    big = cv2.resize(comp, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    thickness = max(2, scale)
    if show_ground_truth:
        viz.draw_trajectory(
            big,
            np.asarray(sample["future_xy"]),
            np.asarray(sample["future_valid"]),
            geometry,
            colour=GT_COLOUR,
            thickness=thickness + 1,
            scale=scale,
        )
    all_valid = np.ones(traj.shape[1], dtype=bool)
    for k in order[::-1].tolist():  # least confident drawn first, the best on top
        viz.draw_trajectory(
            big,
            traj[k],
            all_valid,
            geometry,
            colour=mode_colour(k),
            thickness=thickness,
            scale=scale,
        )
    return big


def _draw_title(fig: np.ndarray, sample: Mapping[str, Any], traj: np.ndarray) -> None:
    """The sample's ids and type and, with its ground truth, the modes' minADE / minFDE."""
    title = (
        f"scenario {sample.get('scenario_id', '?')}  object {sample.get('object_id', '?')}"
        f"  {_type_name(sample.get('agent_type', '?'))}"
    )
    cv2.putText(fig, title, (_MARGIN, 16), _FONT, 0.5, _TEXT, 1, cv2.LINE_AA)
    errors = None
    if "future_xy" in sample and "future_valid" in sample:
        errors = _min_errors(traj, np.asarray(sample["future_xy"]), sample["future_valid"])
    if errors is not None:
        ade, fde = errors
        fde_text = "n/a" if math.isnan(fde) else f"{fde:.2f} m"
        cv2.putText(
            fig,
            f"minADE {ade:.2f} m  minFDE {fde_text}  (2 Hz, 8 s)",
            (_MARGIN, 33),
            _FONT,
            0.42,
            _TEXT,
            1,
            cv2.LINE_AA,
        )


def _draw_legend(
    fig: np.ndarray, x0: int, conf: np.ndarray, order: np.ndarray, show_ground_truth: bool
) -> None:
    """The legend panel from column ``x0``: one line per mode (most confident first)."""
    y = _TITLE_H + 14
    cv2.putText(fig, "mode  confidence", (x0, y), _FONT, 0.45, _TEXT, 1, cv2.LINE_AA)
    for k in order.tolist():
        y += 22
        cv2.line(fig, (x0, y - 5), (x0 + 26, y - 5), mode_colour(k), 3, cv2.LINE_AA)
        cv2.putText(fig, f"{k}  {conf[k]:.3f}", (x0 + 34, y), _FONT, 0.45, _TEXT, 1, cv2.LINE_AA)
    if show_ground_truth:
        y += 26
        cv2.line(fig, (x0, y - 5), (x0 + 26, y - 5), GT_COLOUR, 4, cv2.LINE_AA)
        cv2.putText(fig, "ground truth", (x0 + 34, y), _FONT, 0.45, _TEXT, 1, cv2.LINE_AA)


def prediction_figure(
    sample: Mapping[str, Any],
    channel_names: Sequence[str],
    spec: Mapping[str, Any],
    trajectories: np.ndarray,
    confidences: np.ndarray,
    *,
    scale: int = 3,
    show_ground_truth: bool = True,
) -> np.ndarray:
    """An RGB picture of one sample with its predicted modes.

    Args:
        sample: a store sample (``raster``, ``future_xy``, ``future_valid`` and, for the
            title, ``scenario_id``, ``object_id``, ``agent_type``).
        channel_names: the store's channel names (for the composite).
        spec: the store's raster spec (its geometry places the trajectories).
        trajectories: ``(K, 80, 2)`` predicted modes in the sample's agent frame (metres).
        confidences: ``(K,)`` mode confidences.
        scale: enlargement of the raster.
        show_ground_truth: draw the ground-truth future (green).

    Returns:
        ``(40 + 224 * scale + 10, 224 * scale + 220, 3)`` uint8 RGB for a 224 px raster:
        a title bar, the enlarged composite and a legend panel on its right.
    """
    traj = np.asarray(trajectories, dtype=np.float64)
    conf = np.asarray(confidences, dtype=np.float64).reshape(-1)
    if traj.ndim != 3 or traj.shape[0] != conf.shape[0] or traj.shape[2] != 2:
        raise ValueError(f"trajectories {traj.shape} and confidences {conf.shape} do not fit")
    order = np.argsort(-conf, kind="stable")  # legend order: most confident first
    big = _draw_raster(sample, channel_names, spec, traj, order, scale, show_ground_truth)
    h, w = big.shape[:2]
    fig = np.full((_TITLE_H + h + _MARGIN, _MARGIN + w + _LEGEND_W, 3), 255, np.uint8)
    fig[_TITLE_H : _TITLE_H + h, _MARGIN : _MARGIN + w] = big
    cv2.rectangle(fig, (_MARGIN - 1, _TITLE_H - 1), (_MARGIN + w, _TITLE_H + h), (160,) * 3)
    _draw_title(fig, sample, traj)
    _draw_legend(fig, _MARGIN + w + 12, conf, order, show_ground_truth)
    return fig


def _matched_row(preds: Predictions, sample: Mapping[str, Any], index: int) -> int:
    key = (str(sample["scenario_id"]), int(sample["object_id"]))
    row = preds.row_index().get(key)
    if row is None:
        raise KeyError(f"no prediction for sample {index} (scenario {key[0]!r}, object {key[1]})")
    return row


def sample_prediction_figure(
    store: SampleSource,
    predictions: Predictions | Mapping[str, Any] | str | os.PathLike[str],
    index: int,
    *,
    scale: int = 3,
    show_ground_truth: bool = True,
) -> np.ndarray:
    """:func:`prediction_figure` of store sample ``index``, its prediction found by
    ``(scenario_id, object_id)``.

    Raises:
        KeyError: when the predictions have no row for that sample.
    """
    preds = Predictions.load(predictions)
    sample = store[index]
    row = _matched_row(preds, sample, index)
    local = world_to_agent(preds.trajectories_world[row], sample["current_xy"], sample["yaw"])
    return prediction_figure(
        sample,
        store.channel_names,
        store.raster_spec,
        local,
        preds.confidences[row],
        scale=scale,
        show_ground_truth=show_ground_truth,
    )


def prediction_grid(
    store: SampleSource,
    predictions: Predictions | Mapping[str, Any] | str | os.PathLike[str],
    indices: Sequence[int],
    *,
    columns: int | None = None,
    scale: int = 3,
    show_ground_truth: bool = True,
) -> np.ndarray:
    """Figures of several samples in a grid (``columns`` default: about a square)."""
    if not len(indices):
        raise ValueError("no sample indices given")
    preds = Predictions.load(predictions)
    figs = [
        sample_prediction_figure(store, preds, i, scale=scale, show_ground_truth=show_ground_truth)
        for i in indices
    ]
    cols = columns or math.ceil(math.sqrt(len(figs)))
    if cols < 1:
        raise ValueError(f"columns must be >= 1, got {cols}")
    rows = math.ceil(len(figs) / cols)
    fh = max(f.shape[0] for f in figs)
    fw = max(f.shape[1] for f in figs)
    grid = np.full((rows * fh, cols * fw, 3), 255, np.uint8)
    for n, fig in enumerate(figs):
        r, c = divmod(n, cols)
        grid[r * fh : r * fh + fig.shape[0], c * fw : c * fw + fig.shape[1]] = fig
    return grid


def render_predictions(
    store: SampleSource,
    predictions: Predictions | Mapping[str, Any] | str | os.PathLike[str],
    indices: Sequence[int],
    path: str | os.PathLike[str],
    *,
    columns: int | None = None,
    scale: int = 3,
    show_ground_truth: bool = True,
) -> Path:
    """Write the figure of one sample, or a grid of several, to a PNG; returns the path."""
    img = prediction_grid(
        store,
        predictions,
        indices,
        columns=columns,
        scale=scale,
        show_ground_truth=show_ground_truth,
    )
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    viz.save_png(str(out), img)
    return out
