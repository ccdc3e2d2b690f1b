"""The map layer: roadgraph polylines and traffic-light states in 3 channels.

Two styles:

``reference``
    The MotionCNN authors' renderer, quirks included: background 255, one open
    polyline per roadgraph id drawn in increasing id order, colour
    ``(linspace(1, 255, 21).astype(uint8)[type], 0, 0)``; lanes named by a valid
    current traffic light take red (255, 0, 0), yellow (255, 211, 0) or green
    (0, 255, 0), red winning over yellow over green; unknown states change nothing.
``semantic`` (default)
    Three channels that carry distinct information on background 0: ``lanes``
    (lane centrelines by lane type), ``boundaries`` (road lines and road edges by
    type) and ``control`` (crosswalks and speed bumps as closed polygons, stop signs
    as filled disks, and lanes under a traffic light at the current step, valued
    by its state with red > yellow > green > unknown). Overlaps inside a channel
    are resolved by a fixed class order, not by roadgraph id.

The roadgraph is grouped by id once per scene (in the scene model); each target
transforms all points in one pass and culls polylines outside the image. The
semantic style then draws each channel's polylines in one compiled call
(:func:`~rasterkit.layers.draw.draw_polylines`: 1-pixel 8-connected lines on the
sub-pixel geometry); the reference style hands runs of equal colour to OpenCV, as
the authors' renderer does.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from rasterkit.frame import AgentFrame
from rasterkit.layers.base import Layer
from rasterkit.layers.draw import (
    draw_polylines,
    draw_polylines_runs,
    simplify_polylines,
    visible_polylines,
)
from rasterkit.scene import (
    CURRENT,
    TL_GREEN_STATES,
    TL_RED_STATES,
    TL_UNKNOWN,
    TL_YELLOW_STATES,
    Scene,
)

# Reference palette: what the authors' code passes to OpenCV.
REFERENCE_TYPE_VALUES = np.linspace(1, 255, 21).astype(np.uint8)
REFERENCE_TL_COLOURS = {"green": (0, 255, 0), "yellow": (255, 211, 0), "red": (255, 0, 0)}

# Semantic palette: roadgraph type -> (channel, value).
LANE_VALUES = {0: 60, 1: 255, 2: 190, 3: 120}
BOUNDARY_VALUES = {
    15: 255,  # road edge boundary
    16: 230,  # road edge median
    12: 200,  # solid double yellow
    11: 185,  # solid single yellow
    13: 170,  # passing double yellow
    10: 155,  # broken double yellow
    9: 140,  # broken single yellow
    8: 120,  # solid double white
    7: 105,  # solid single white
    6: 90,  # broken single white
}
CROSSWALK, SPEED_BUMP, STOP_SIGN = 18, 19, 17
CONTROL_VALUES = {"crosswalk": 70, "speed_bump": 40, "stop_sign": 230}
TL_VALUES = {"unknown": 110, "green": 150, "yellow": 200, "red": 255}


@dataclass(frozen=True)
class RoadmapParams:
    """Parameters of the map layer.

    ``style``: ``semantic`` (default) or ``reference`` (the authors' renderer).
    ``stop_sign_radius``: metres, semantic style only.
    ``simplify_tolerance``: metres of Douglas-Peucker simplification of polylines
    before drawing, semantic style only (0 disables; the reference never simplifies).
    """

    style: Literal["semantic", "reference"] = "semantic"
    stop_sign_radius: float = 1.5
    simplify_tolerance: float = 0.05

    def __post_init__(self) -> None:
        if self.style not in ("semantic", "reference"):
            raise ValueError("style must be 'semantic' or 'reference'")
        if self.stop_sign_radius < 0:
            raise ValueError("stop_sign_radius must be >= 0")


@dataclass(frozen=True, eq=False)
class DrawList:
    """Polylines to draw into one channel (or all three, as colours), in order."""

    channel: int | None  # None: all channels, ``values`` holds (L, 3) colours
    order: np.ndarray  # polyline indices, drawing order
    values: np.ndarray  # (L,) or (L, 3) value per polyline index (all polylines)
    closed: bool


@dataclass(frozen=True, eq=False)
class PreparedMap:
    """Per-scene map data: points (world), polyline offsets (also as a list, which
    slices the points faster per target), draw lists and disks."""

    points: np.ndarray
    offsets: np.ndarray
    offset_list: list[int]
    draw_lists: tuple[DrawList, ...]
    disks: np.ndarray  # (n, 2) world centres, drawn into the control channel
    disk_value: int


def _lookup(table: dict[int, int], types: np.ndarray) -> np.ndarray:
    """(L,) int64 value of each polyline's type in ``table`` (0 for other types)."""
    lut = np.zeros(max(table) + 1, np.int64)
    lut[list(table)] = list(table.values())
    inside = (types >= 0) & (types < len(lut))
    return np.where(inside, lut[np.clip(types, 0, len(lut) - 1)], 0)


def current_light_states(scene: Scene) -> dict[str, set[int]]:
    """Lane ids under a valid current traffic light, by colour (green/yellow/red/unknown)."""
    tl = scene.traffic_lights
    out: dict[str, set[int]] = {"unknown": set(), "green": set(), "yellow": set(), "red": set()}
    if tl.state.shape[1] == 0:
        return out
    valid = tl.valid[CURRENT]
    for state, lane in zip(tl.state[CURRENT][valid].tolist(), tl.lane_id[CURRENT][valid].tolist()):
        if state in TL_RED_STATES:
            out["red"].add(lane)
        elif state in TL_YELLOW_STATES:
            out["yellow"].add(lane)
        elif state in TL_GREEN_STATES:
            out["green"].add(lane)
        elif state == TL_UNKNOWN:
            out["unknown"].add(lane)
    return out


class RoadmapLayer(Layer):
    """Roadgraph and traffic lights in three channels (see the module docstring)."""

    name = "roadmap"
    Params = RoadmapParams

    @property
    def channel_names(self) -> tuple[str, ...]:
        if self.params.style == "reference":
            return ("map_r", "map_g", "map_b")
        return ("map_lanes", "map_boundaries", "map_control")

    @property
    def background(self) -> tuple[int, ...]:
        return (255, 255, 255) if self.params.style == "reference" else (0, 0, 0)

    def prepare(self, scene: Scene) -> PreparedMap:
        rg = scene.roadgraph
        points, offsets = rg.xy.astype(np.float64), rg.offsets
        if self.params.style == "reference":
            lists, disks, disk_value = self._reference_lists(scene), np.zeros((0, 2)), 0
        else:
            lists = self._semantic_lists(scene)
            stop = np.flatnonzero(rg.types == STOP_SIGN)
            disks = points[rg.offsets[stop]] if len(points) else np.zeros((0, 2))
            disk_value = CONTROL_VALUES["stop_sign"]
            points, offsets = simplify_polylines(points, offsets, self.params.simplify_tolerance)
        return PreparedMap(points, offsets, offsets.tolist(), tuple(lists), disks, disk_value)

    def _reference_lists(self, scene: Scene) -> list[DrawList]:
        rg = scene.roadgraph
        colours = np.zeros((len(rg), 3), np.int64)
        colours[:, 0] = REFERENCE_TYPE_VALUES[np.clip(rg.types, 0, 20)]
        lights = current_light_states(scene)
        for name in ("green", "yellow", "red"):  # later colours win
            hit = np.isin(rg.ids, np.fromiter(lights[name], np.int64))
            colours[hit] = REFERENCE_TL_COLOURS[name]
        order = np.flatnonzero(rg.ids >= 0)
        return [DrawList(None, order, colours, closed=False)]

    def _semantic_lists(self, scene: Scene) -> list[DrawList]:
        rg = scene.roadgraph
        types = rg.types
        lists = []
        for channel, table in ((0, LANE_VALUES), (1, BOUNDARY_VALUES)):
            values = _lookup(table, types)
            # Higher values (more important classes) are drawn last, on top.
            member = np.flatnonzero(values > 0)
            order = member[np.argsort(values[member], kind="stable")]
            lists.append(DrawList(channel, order, values, closed=False))
        polygon_values = {
            CROSSWALK: CONTROL_VALUES["crosswalk"],
            SPEED_BUMP: CONTROL_VALUES["speed_bump"],
        }
        values = _lookup(polygon_values, types)
        polygons = np.flatnonzero(values > 0)
        order = polygons[np.argsort(values[polygons], kind="stable")]
        lists.append(DrawList(2, order, values.copy(), closed=True))
        lights = current_light_states(scene)
        values = np.zeros(len(rg), np.int64)
        for name in ("unknown", "green", "yellow", "red"):  # later colours win
            values[np.isin(rg.ids, np.fromiter(lights[name], np.int64))] = TL_VALUES[name]
        lit = np.flatnonzero(values > 0)
        order = lit[np.argsort(values[lit], kind="stable")]
        lists.append(DrawList(2, order, values, closed=False))
        return lists

    def render(self, prepared: PreparedMap, frame: AgentFrame, out: np.ndarray) -> None:
        if len(prepared.points):
            if self.params.style == "semantic":
                self._draw_semantic(prepared, frame, out)
            else:
                self._draw_reference(prepared, frame, out)
        if len(prepared.disks):
            shift = frame.geometry.subpixel_bits
            g = frame.geometry
            radius = round(self.params.stop_sign_radius * g.pixels_per_metre * (1 << shift))
            for cx, cy in frame.to_fixed(prepared.disks).tolist():
                cv2.circle(out[2], (cx, cy), radius, prepared.disk_value, -1, cv2.LINE_8, shift)

    @staticmethod
    def _draw_semantic(prepared: PreparedMap, frame: AgentFrame, out: np.ndarray) -> None:
        """Every draw list in one compiled call (float pixels)."""
        pixels = frame.to_pixels(prepared.points)
        visible = visible_polylines(pixels, prepared.offsets, frame.pixel_bounds())
        for dl in prepared.draw_lists:
            order = dl.order[visible[dl.order]]
            draw_polylines(out[dl.channel], pixels, prepared.offsets, order, dl.values, dl.closed)

    @staticmethod
    def _draw_reference(prepared: PreparedMap, frame: AgentFrame, out: np.ndarray) -> None:
        """OpenCV, as the authors draw: fixed-point corners truncated towards zero."""
        shift = frame.geometry.subpixel_bits
        fixed = frame.to_fixed(prepared.points)
        visible = visible_polylines(fixed, prepared.offsets, frame.pixel_bounds_fixed())
        for dl in prepared.draw_lists:
            order = dl.order[visible[dl.order]]
            # All-channel colours are drawn once into an HWC scratch image.
            img = out[dl.channel] if dl.channel is not None else out.transpose(1, 2, 0).copy()
            draw_polylines_runs(
                img, fixed, prepared.offset_list, order, dl.values, dl.closed, shift
            )
            if dl.channel is None:
                out[:] = img.transpose(2, 0, 1)
