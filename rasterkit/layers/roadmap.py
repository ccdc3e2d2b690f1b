"""The map layers: roadgraph polylines and traffic-light states in 3 channels.

Two layers, two renderers of the same data, sharing :class:`_MapLayer`:
:class:`RoadmapLayer` (``roadmap``, the default preset's semantic map) and
:class:`ReferenceRoadmapLayer` (``roadmap_reference``, the MotionCNN authors' renderer).

Specification: docs/user-guide.md, "The built-in layers" (and "Presets and what they
draw", "Older stores").
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from typing import ClassVar

import cv2
import numpy as np

from rasterkit.frame import AgentFrame
from rasterkit.layers.base import Layer
from rasterkit.layers.clip import (
    CLIP_MARGIN_PX,
    Rect,
    clip_polylines,
    image_rect,
    inside,
    inside_mask,
    surely_inside,
    world_bounds,
)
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

#: Map points farther than this (pixels) outside the raster make the semantic layer
#: clip the segments they end (:func:`~rasterkit.layers.clip.clip_polylines`) to
#: :data:`~rasterkit.layers.clip.CLIP_MARGIN_PX` around the raster; nearer ones are
#: drawn as they are (precise to ~1e-11 px).
LINE_SAFE_PX = 2.0**16
#: The same for the reference layer, in fixed-point units around the origin: OpenCV
#: takes int32 coordinates, so segments ending beyond are clipped to this square,
#: far enough that rounding the new endpoint moves the line in the raster by ~1e-7 px.
REFERENCE_SAFE_FIXED = 2.0**30


@dataclass(frozen=True)
class RoadmapParams:
    """Parameters of the semantic map layer (``roadmap``).

    ``style``: always ``semantic``. Kept so that specs and stores record this layer
    as they always have; the authors' renderer is its own layer,
    ``roadmap_reference`` (:class:`ReferenceRoadmapLayer`).
    ``stop_sign_radius``: metres.
    ``simplify_tolerance``: metres of Douglas-Peucker simplification of polylines
    before drawing (0 disables).
    """

    style: str = "semantic"  # a str, so that "reference" gets the message below
    stop_sign_radius: float = 1.5
    simplify_tolerance: float = 0.05

    def __post_init__(self) -> None:
        if self.style == "reference":
            raise ValueError("the reference style is its own layer now: roadmap_reference")
        if self.style != "semantic":
            raise ValueError("style must be 'semantic'")
        if self.stop_sign_radius < 0:
            raise ValueError("stop_sign_radius must be >= 0")


@dataclass(frozen=True, eq=False)
class DrawList:
    """Polylines to draw into one channel (or all three, as colours), in order."""

    channel: int | None  # None: all channels (the reference's), ``values`` holds (L, 3) colours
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
    bounds: Rect | None = None  # world bounds of ``points`` (None: check every target)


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


class _MapLayer(Layer):
    """What the two map layers share: three channels on one background, the roadgraph
    as draw lists prepared once per scene, and the per-target culling of polylines."""

    _channels: ClassVar[tuple[str, str, str]]
    _background: ClassVar[int]

    @property
    def channel_names(self) -> tuple[str, ...]:
        return self._channels

    @property
    def background(self) -> tuple[int, ...]:
        return (self._background,) * 3

    @property
    def channel_roles(self) -> tuple[str | None, ...]:
        return ("map",) * 3

    @abstractmethod
    def prepare(self, scene: Scene) -> PreparedMap:
        """The scene's map as points, offsets and draw lists (see :class:`PreparedMap`)."""

    @staticmethod
    def _visible_orders(
        prepared: PreparedMap, coords: np.ndarray, bounds: tuple
    ) -> Iterator[tuple[DrawList, np.ndarray]]:
        """Each draw list with its polylines that meet ``bounds`` (in the units of
        ``coords``, the target's pixels), in drawing order."""
        visible = visible_polylines(coords, prepared.offsets, bounds)
        for dl in prepared.draw_lists:
            yield dl, dl.order[visible[dl.order]]


class RoadmapLayer(_MapLayer):
    """Roadgraph and traffic lights in three semantic channels (see the module docstring)."""

    name = "roadmap"
    Params = RoadmapParams
    _channels = ("map_lanes", "map_boundaries", "map_control")
    _background = 0

    def prepare(self, scene: Scene) -> PreparedMap:
        rg = scene.roadgraph
        points, offsets = rg.xy.astype(np.float64), rg.offsets
        lists = self._draw_lists(scene)
        stop = np.flatnonzero(rg.types == STOP_SIGN)
        disks = points[rg.offsets[stop]] if len(points) else np.zeros((0, 2))
        points, offsets = simplify_polylines(points, offsets, self.params.simplify_tolerance)
        value = CONTROL_VALUES["stop_sign"]
        bounds = world_bounds(points)
        return PreparedMap(points, offsets, offsets.tolist(), tuple(lists), disks, value, bounds)

    @staticmethod
    def _draw_lists(scene: Scene) -> list[DrawList]:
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
        g = frame.geometry
        if len(prepared.points):
            # Each draw list in one compiled call (float pixels).
            pixels = frame.to_pixels(prepared.points)
            safe = image_rect(g.width, g.height, LINE_SAFE_PX)
            rect = image_rect(g.width, g.height, CLIP_MARGIN_PX)
            far = not surely_inside(prepared.bounds, frame, safe) and not inside(pixels, safe)
            for dl, order in self._visible_orders(prepared, pixels, frame.pixel_bounds()):
                lines = pixels, prepared.offsets, order, dl.values
                if far:
                    lines = clip_polylines(*lines, dl.closed, rect, safe)
                draw_polylines(out[dl.channel], *lines, dl.closed)
        if len(prepared.disks):
            shift = g.subpixel_bits
            radius_px = self.params.stop_sign_radius * g.pixels_per_metre
            radius = round(radius_px * (1 << shift))
            centres = frame.to_fixed_float(prepared.disks)
            # Disks wholly outside the raster draw nothing (and may not fit in int32).
            near = inside_mask(centres, image_rect(g.width, g.height, radius_px + 2, 1 << shift))
            for cx, cy in centres[near].astype(np.int32).tolist():
                cv2.circle(out[2], (cx, cy), radius, prepared.disk_value, -1, cv2.LINE_8, shift)


class ReferenceRoadmapLayer(_MapLayer):
    """The authors' map renderer: one RGB colour per polyline on white (see the module
    docstring). No parameters: the reference never simplifies and has no stop signs."""

    name = "roadmap_reference"
    _channels = ("map_r", "map_g", "map_b")
    _background = 255

    def prepare(self, scene: Scene) -> PreparedMap:
        rg = scene.roadgraph
        colours = np.zeros((len(rg), 3), np.int64)
        colours[:, 0] = REFERENCE_TYPE_VALUES[np.clip(rg.types, 0, 20)]
        lights = current_light_states(scene)
        for name in ("green", "yellow", "red"):  # later colours win
            hit = np.isin(rg.ids, np.fromiter(lights[name], np.int64))
            colours[hit] = REFERENCE_TL_COLOURS[name]
        order = np.flatnonzero(rg.ids >= 0)
        lists = (DrawList(None, order, colours, closed=False),)
        points = rg.xy.astype(np.float64)
        return PreparedMap(
            points,
            rg.offsets,
            rg.offsets.tolist(),
            lists,
            np.zeros((0, 2)),
            0,
            world_bounds(points),
        )

    def render(self, prepared: PreparedMap, frame: AgentFrame, out: np.ndarray) -> None:
        """OpenCV, as the authors draw: fixed-point corners truncated towards zero.

        Segments that end outside :data:`REFERENCE_SAFE_FIXED` (which would overflow
        OpenCV's int32 coordinates) are clipped to it first.
        """
        if not len(prepared.points):
            return
        shift = frame.geometry.subpixel_bits
        fixed = frame.to_fixed_float(prepared.points)
        limit = REFERENCE_SAFE_FIXED
        safe = (-limit, -limit, limit, limit)
        far = not surely_inside(prepared.bounds, frame, safe, 1 << shift) and not inside(
            fixed, safe
        )
        fixed = np.trunc(fixed) if far else fixed.astype(np.int32)
        img = out.transpose(1, 2, 0).copy()  # the colours go into an HWC scratch image
        for dl, order in self._visible_orders(prepared, fixed, frame.pixel_bounds_fixed()):
            lines = fixed, prepared.offset_list, order, dl.values
            if far:
                points, offsets, order, values = clip_polylines(
                    fixed, prepared.offsets, order, dl.values, dl.closed, safe, safe
                )
                # The old points of clipped polylines stay in the array, unused: bound them.
                points = np.clip(np.trunc(points), -limit, limit).astype(np.int32)
                lines = points, offsets.tolist(), order, values
            draw_polylines_runs(img, *lines, dl.closed, shift)
        out[:] = img.transpose(2, 0, 1)
