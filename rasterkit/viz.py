"""Pictures of samples: every channel in a labelled grid, plus a colour composite.

The composite follows the MotionCNN paper's figure 3: the map, the target's history
in shades of red (older is fainter), other agents in shades of blue, and the ground
truth future as a green line with a dot per valid second. Only OpenCV is needed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np

from rasterkit.layers.roadmap import ReferenceRoadmapLayer, RoadmapLayer
from rasterkit.presets import LayerSpec

FONT = cv2.FONT_HERSHEY_SIMPLEX
LABEL_H = 16


def composite(
    raster: np.ndarray,
    channel_names: Sequence[str],
    roles: Sequence[str | None],
    map_background: Sequence[int] | None = None,
) -> np.ndarray:
    """An RGB (H, W, 3) uint8 picture of one raster (C, H, W).

    Channels go by the role their layer declares (``roles``, one per channel, see
    :func:`channel_roles`): ``map`` channels form the base image, ``target`` and
    ``others`` masks are blended on top, oldest first. Channels of no role are shown
    in the grid only.
    """
    _, h, w = raster.shape
    img = np.full((h, w, 3), 255, np.uint8)
    names = list(channel_names)
    map_idx = [i for i, r in enumerate(roles) if r == "map"]
    if map_idx:
        bg = map_background if map_background is not None else _guess_background(raster, map_idx)
        if [names[i] for i in map_idx] == ["map_r", "map_g", "map_b"]:
            # The reference map layer's three channels are an RGB image.
            rgb = np.stack([raster[i] for i in map_idx], axis=-1)
            ink = (rgb != np.asarray(bg[:3], np.uint8)).any(axis=-1)
            img[ink] = rgb[ink]
        else:
            colours = [(90, 90, 90), (200, 120, 0), (160, 0, 200)]
            for k, i in enumerate(map_idx):
                ink = raster[i] != bg[k]
                strength = raster[i][ink].astype(np.float32)[:, None] / 255.0
                base = np.asarray(colours[k % len(colours)], np.float32)
                img[ink] = (255 - (255 - base) * (0.45 + 0.55 * strength)).astype(np.uint8)
    for role, colour in (("others", (30, 90, 220)), ("target", (220, 30, 30))):
        idx = [i for i, r in enumerate(roles) if r == role]
        for rank, i in enumerate(idx):
            mask = raster[i] > 0
            alpha = 0.25 + 0.75 * (rank + 1) / len(idx)
            img[mask] = (img[mask] * (1 - alpha) + np.asarray(colour) * alpha).astype(np.uint8)
    return img


def _guess_background(raster: np.ndarray, idx: Sequence[int]) -> list[int]:
    return [int(np.bincount(raster[i].ravel(), minlength=256).argmax()) for i in idx]


def draw_trajectory(
    img: np.ndarray,
    local_xy: np.ndarray,
    valid: np.ndarray,
    geometry: Mapping[str, Any],
    colour: tuple[int, int, int] = (0, 160, 0),
    thickness: int = 1,
    scale: float = 1.0,
) -> None:
    """Draw an agent-frame trajectory (T, 2) metres onto ``img`` (scaled by ``scale``)."""
    ppm = float(geometry["pixels_per_metre"]) * scale
    cx, cy = (float(v) * scale for v in geometry["target_pixel"])
    pts = np.stack([local_xy[:, 0] * ppm + cx, local_xy[:, 1] * ppm + cy], axis=-1)
    pts = pts[np.asarray(valid, bool)]
    if len(pts) >= 2:
        cv2.polylines(
            img, [np.round(pts * 16).astype(np.int32)], False, colour, thickness, cv2.LINE_AA, 4
        )
    for p in pts[9::10]:
        cv2.circle(img, (round(p[0] * 16), round(p[1] * 16)), 3 * 16, colour, -1, cv2.LINE_AA, 4)


def channel_grid(raster: np.ndarray, channel_names: Sequence[str], columns: int = 5) -> np.ndarray:
    """Every channel as a grey tile with its index and name above it, in a grid."""
    c, h, w = raster.shape
    rows = -(-c // columns)
    grid = np.full((rows * (h + LABEL_H), columns * w, 3), 255, np.uint8)
    for i in range(c):
        r, k = divmod(i, columns)
        y0, x0 = r * (h + LABEL_H), k * w
        grid[y0 + LABEL_H : y0 + LABEL_H + h, x0 : x0 + w] = raster[i][..., None]
        cv2.rectangle(grid, (x0, y0 + LABEL_H), (x0 + w - 1, y0 + LABEL_H + h - 1), (180, 180, 180))
        label = f"{i}: {channel_names[i]}" if i < len(channel_names) else str(i)
        cv2.putText(grid, label, (x0 + 3, y0 + 12), FONT, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    return grid


def sample_figure(
    sample: Mapping[str, Any], channel_names: Sequence[str], spec: Mapping[str, Any]
) -> np.ndarray:
    """One picture of a sample: an enlarged composite with the future, beside the grid.

    Returns an RGB image; ``spec`` is the store's raster spec (its geometry places
    the trajectory).
    """
    raster = sample["raster"]
    grid = channel_grid(raster, channel_names)
    scale = 2
    comp = composite(raster, channel_names, channel_roles(spec), map_background(spec))
    big = cv2.resize(comp, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    draw_trajectory(
        big, sample["future_xy"], sample["future_valid"], spec["geometry"], scale=scale, thickness=2
    )
    title = (
        f"scenario {sample.get('scenario_id', '?')}  object {sample.get('object_id', '?')}"
        f"  type {sample.get('agent_type', '?')}"
    )
    panel_h = max(grid.shape[0], big.shape[0] + 2 * LABEL_H)
    panel = np.full((panel_h, big.shape[1] + 20, 3), 255, np.uint8)
    panel[LABEL_H * 2 : LABEL_H * 2 + big.shape[0], 10 : 10 + big.shape[1]] = big
    cv2.putText(panel, title, (10, 20), FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    out = np.full((panel_h, panel.shape[1] + grid.shape[1], 3), 255, np.uint8)
    out[:, : panel.shape[1]] = panel
    out[: grid.shape[0], panel.shape[1] :] = grid
    return out


def channel_roles(spec: Mapping[str, Any]) -> list[str | None]:
    """The role of each channel of a store's raster spec, as its layer declares it
    (:attr:`~rasterkit.layers.Layer.channel_roles`); None for the channels of a layer
    that cannot be built here (a plugin not installed: shown in the grid only)."""
    roles: list[str | None] = []
    for entry in spec.get("layers", []):
        n = len(entry.get("channels", []))
        try:
            declared = list(LayerSpec.from_dict(entry).build().channel_roles)
        except Exception:  # an unknown or broken plugin must not stop a picture
            declared = []
        roles.extend(declared if len(declared) == n else [None] * n)
    return roles


def map_background(spec: Mapping[str, Any]) -> list[int] | None:
    """The map channels' background value in a store's raster spec (None: unknown).

    Older stores' layer names are read as today's (:meth:`LayerSpec.from_dict`).
    """
    map_layers = {cls.name: cls for cls in (RoadmapLayer, ReferenceRoadmapLayer)}
    for entry in spec.get("layers", []):
        name = LayerSpec.from_dict(entry).layer
        cls = map_layers.get(name) or map_layers.get(entry.get("name", ""))
        if cls is not None:
            return list(cls().background)
    return None


def save_png(path: str, rgb: np.ndarray) -> None:
    """Write an RGB image to ``path`` as PNG."""
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
