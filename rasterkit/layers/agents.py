"""Agent box layers: the target's own history and all other agents, one mask per step.

:class:`TargetHistoryLayer` and :class:`OtherAgentsLayer` fill the agents' boxes, one
channel per history step, with the ``coverage`` (compiled) or ``opencv`` (the authors')
fill rule; far and huge boxes are clipped first (:mod:`rasterkit.layers.clip`).

Specification: docs/user-guide.md, "The built-in layers" (and "Far and huge geometry").
"""

from __future__ import annotations

import functools
from abc import abstractmethod
from dataclasses import dataclass
from typing import Literal

import numpy as np

from rasterkit.frame import AgentFrame
from rasterkit.layers.base import Layer
from rasterkit.layers.clip import (
    CLIP_MARGIN_PX,
    Rect,
    clip_boxes,
    image_rect,
    inside,
    inside_mask,
    surely_inside,
    world_bounds,
)
from rasterkit.layers.draw import cull_boxes, fill_boxes, fill_parallelograms, overlap_groups
from rasterkit.scene import CURRENT, N_HISTORY, Scene

# Slack (metres) of the per-scene overlap test; far above sub-pixel rounding (~2 mm).
OVERLAP_MARGIN_M = 0.05
#: Boxes of the ``coverage`` fill with a corner farther than this (pixels) outside the
#: raster are rebuilt from centre and half-axes and clipped (:func:`clip_boxes`);
#: nearer corners are precise to ~1e-11 px and the fill kernel skips what is outside.
COVERAGE_SAFE_PX = 2.0**16
#: The same for the ``opencv`` fill, among the boxes that meet the raster: fillPoly
#: walks every scan line of a polygon, so none taller than the raster and this
#: margin reaches it (real boxes are far smaller), and no corner overflows int32.
OPENCV_SAFE_PX = 256.0
#: Boxes with a half-axis longer than this (metres) get a drawing group of their own
#: in the ``opencv`` fill, without the overlap test: the pairs that such boxes make
#: would cost time, and for 1e30 m their corners are too coarse for the test.
HUGE_BOX_M = 1000.0


@dataclass(frozen=True)
class AgentBoxParams:
    """Parameters of the agent box layers.

    ``n_steps``: history steps drawn, ending at the current step (at most 11).
    ``box_size``: ``step`` takes each step's own length and width; ``current`` takes
    the current step's for every step (the reference renderer; an agent invalid now
    then has -1 x -1, drawn as a 1 m x 1 m square).
    ``min_id``: agents whose ``state/id`` is below it are not drawn (the reference
    renderer uses 1, which hides a real agent with id 0); None draws all.
    ``fill``: ``coverage`` sets every pixel a box touches; ``opencv`` draws as the
    reference renderer does (see the module docstring).
    """

    n_steps: int = N_HISTORY
    box_size: Literal["step", "current"] = "step"
    min_id: int | None = None
    value: int = 255
    fill: Literal["coverage", "opencv"] = "coverage"

    def __post_init__(self) -> None:
        if not 1 <= self.n_steps <= N_HISTORY:
            raise ValueError(f"n_steps must be in 1..{N_HISTORY}")
        if self.box_size not in ("step", "current"):
            raise ValueError("box_size must be 'step' or 'current'")
        if not 0 <= self.value <= 255:
            raise ValueError("value must be in 0..255")
        if self.fill not in ("coverage", "opencv"):
            raise ValueError("fill must be 'coverage' or 'opencv'")


def _box_inputs(
    scene: Scene, n_steps: int, box_size: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres (A, T, 2), headings (A, T) and half sizes (A, T, 2) (length, width) of
    every agent's box at the last ``n_steps`` history steps, float64 world metres."""
    agents = scene.agents
    steps = slice(CURRENT + 1 - n_steps, CURRENT + 1)
    xy = agents.xy[:, steps].astype(np.float64)
    heading = agents.heading[:, steps].astype(np.float64)
    if box_size == "current":
        length = np.repeat(agents.length[:, CURRENT : CURRENT + 1], n_steps, axis=1)
        width = np.repeat(agents.width[:, CURRENT : CURRENT + 1], n_steps, axis=1)
    else:
        length, width = agents.length[:, steps], agents.width[:, steps]
    half = np.stack([length, width], axis=-1).astype(np.float64) / 2  # (A, T, 2)
    return xy, heading, half


@functools.lru_cache(maxsize=2)
def world_boxes(scene: Scene, n_steps: int, box_size: str) -> np.ndarray:
    """Box corners (A, n_steps, 4, 2) of every agent at the last ``n_steps`` history
    steps, world metres, read-only.

    Computed once per scene and shared by the layers that draw boxes with the same
    settings (target history and other agents), so a scene's arrays must not change
    once it is being rasterized. ``box_size`` as in :class:`AgentBoxParams`.
    """
    xy, heading, half = _box_inputs(scene, n_steps, box_size)
    unit = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    local = unit[None, None] * half[:, :, None, :]  # (A, T, 4, 2)
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    corners = np.stack(
        [local[..., 0] * c - local[..., 1] * s, local[..., 0] * s + local[..., 1] * c], axis=-1
    )
    corners += xy[:, :, None, :]
    corners.setflags(write=False)
    return corners


@functools.lru_cache(maxsize=2)
def _world_box_bounds(scene: Scene, n_steps: int, box_size: str) -> Rect | None:
    """World bounds of every finite corner of :func:`world_boxes`, drawn or not (cheaper
    than picking the drawn ones, and no less useful), once per scene for both layers."""
    return world_bounds(world_boxes(scene, n_steps, box_size))


@functools.lru_cache(maxsize=2)
def world_box_axes(scene: Scene, n_steps: int, box_size: str) -> tuple[np.ndarray, np.ndarray]:
    """Centres (A, n_steps, 2) and half-axes (A, n_steps, 2, 2) of the boxes of
    :func:`world_boxes`, world metres, read-only: row 0 of the half-axes runs along the
    heading (half the length), row 1 across it (half the width). The same boxes,
    precise where corners are not: for a box of 1e30 m, ``centre + half-axis`` rounds
    the centre away."""
    xy, heading, half = _box_inputs(scene, n_steps, box_size)
    c, s = np.cos(heading), np.sin(heading)
    along = np.stack([c, s], axis=-1) * half[..., :1]
    across = np.stack([-s, c], axis=-1) * half[..., 1:]
    axes = np.stack([along, across], axis=-2)
    xy.setflags(write=False)
    axes.setflags(write=False)
    return xy, axes


@dataclass(frozen=True, eq=False)
class PreparedBoxes:
    """World-frame box corners (A, T, 4, 2) and the boxes to draw per step (A, T).

    For the ``opencv`` fill only: drawing groups (A, T), which keep overlapping boxes
    of a step apart, and the agents whose box is the same at every step (A,), drawn
    once for all steps (and then not in ``drawable``). The ``coverage`` fill needs
    neither: its groups are all 0 and no agent is static. ``bounds`` (world) hold every
    finite corner, so that most targets skip the far-box check
    (:func:`~rasterkit.layers.clip.surely_inside`); ``axes_key`` are the arguments of
    :func:`world_box_axes`, which rebuilds the boxes too far or too big to be drawn
    from their corners.
    """

    corners: np.ndarray
    drawable: np.ndarray
    groups: np.ndarray
    static: np.ndarray
    bounds: Rect | None
    axes_key: tuple[Scene, int, str]


class _AgentBoxLayer(Layer):
    """Shared machinery of the two agent layers; subclasses choose whose boxes to draw."""

    Params = AgentBoxParams
    _prefix: str
    _may_overlap: bool  # whether boxes of one channel can overlap each other

    @property
    def channel_roles(self) -> tuple[str | None, ...]:
        return (self._prefix,) * self.n_channels  # "target" or "others"

    @property
    def channel_names(self) -> tuple[str, ...]:
        n = self.params.n_steps
        return tuple(f"{self._prefix}_t{(t - n + 1) / 10:+.1f}s" for t in range(n))

    def prepare(self, scene: Scene) -> PreparedBoxes:
        p = self.params
        agents = scene.agents
        steps = slice(CURRENT + 1 - p.n_steps, CURRENT + 1)
        corners = world_boxes(scene, p.n_steps, p.box_size)
        drawable = agents.valid[:, steps].copy()
        if p.min_id is not None:
            drawable &= (agents.id >= p.min_id)[:, None]
        drawable &= np.isfinite(corners).all(axis=(2, 3))
        static = np.zeros(len(drawable), bool)
        groups = np.zeros(drawable.shape, np.int16)
        if p.fill == "opencv":
            centres, axes = world_box_axes(scene, p.n_steps, p.box_size)
            if self._may_overlap:
                huge = drawable & (np.abs(axes).max(axis=(2, 3)) > HUGE_BOX_M)
                groups = overlap_groups(corners, drawable & ~huge, margin=OVERLAP_MARGIN_M)
                groups = _own_groups(groups, huge)
            # Parked agents: the same box at every step is drawn once and copied to all
            # steps (the same centre and axes too: corners of a 1e30 m box lose the centre).
            static = drawable.all(axis=1) & (corners == corners[:, :1]).all(axis=(1, 2, 3))
            static &= (centres == centres[:, :1]).all(axis=(1, 2))
            static &= (axes == axes[:, :1]).all(axis=(1, 2, 3))
            static &= p.n_steps > 1
        key = (scene, p.n_steps, p.box_size)
        bounds = _world_box_bounds(*key)
        return PreparedBoxes(corners, drawable & ~static[:, None], groups, static, bounds, key)

    @abstractmethod
    def _agents_mask(self, n_agents: int, target: int) -> np.ndarray:
        """Which agent slots this layer draws for the target in slot ``target``."""

    def render(self, prepared: PreparedBoxes, frame: AgentFrame, out: np.ndarray) -> None:
        """Fill this layer's boxes into their step's channel; far or huge boxes are
        clipped first (see the module docstring)."""
        who = self._agents_mask(prepared.drawable.shape[0], frame.agent_index)
        value = self.params.value
        if self.params.fill == "coverage":
            agent_idx, step_idx = np.nonzero(prepared.drawable & who[:, None])
            boxes = frame.to_pixels(prepared.corners[agent_idx, step_idx])
            g = frame.geometry
            safe = image_rect(g.width, g.height, COVERAGE_SAFE_PX)
            if not surely_inside(prepared.bounds, frame, safe) and not inside(boxes, safe):
                which = (agent_idx, step_idx)
                boxes, keep, full = _clip_far_boxes(
                    prepared, frame, boxes, which, COVERAGE_SAFE_PX, 1.0
                )
                step_idx = step_idx[keep]
                rest = _fill_covered_steps(out, step_idx, full, value)
                boxes, step_idx = boxes[rest], step_idx[rest]
            fill_parallelograms(out, boxes, step_idx, value)
            return
        shift = frame.geometry.subpixel_bits
        static = np.flatnonzero(prepared.static & who)
        if len(static):
            boxes, seen, full = _fixed_boxes(prepared, frame, static, np.zeros_like(static))
            if len(seen):
                once = np.zeros(out.shape[1:], np.uint8)
                # A parked box that overlaps anything at any step gets a call of its own.
                clash = prepared.groups[static[seen]].any(axis=1)
                groups = np.where(clash, np.arange(1, len(clash) + 1), 0)
                if full.any():
                    once[:] = value
                else:
                    fill_boxes(once, boxes, value, shift, groups)
                for t in range(out.shape[0]):
                    np.maximum(out[t], once, out=out[t])
        agent_idx, step_idx = np.nonzero(prepared.drawable & who[:, None])
        if len(agent_idx) == 0:
            return
        boxes, seen, full = _fixed_boxes(prepared, frame, agent_idx, step_idx)
        if len(seen) < len(agent_idx):
            step_idx, agent_idx = step_idx[seen], agent_idx[seen]
        if full.any():
            rest = _fill_covered_steps(out, step_idx, full, value)
            boxes, step_idx, agent_idx = boxes[rest], step_idx[rest], agent_idx[rest]
        groups = prepared.groups[agent_idx, step_idx]
        _fill_steps(out, boxes, step_idx, groups, value, shift)


def _fill_covered_steps(
    out: np.ndarray, step_idx: np.ndarray, full: np.ndarray, value: int
) -> np.ndarray:
    """Set every pixel of the channels (of ``out``, (T, H, W)) where a box covers the
    whole raster (``full`` (n,), boxes of channel ``step_idx`` (n,)): the mask (n,) of
    the boxes left to draw, those of the other channels."""
    if not full.any():
        return np.ones(len(step_idx), bool)
    covered = np.zeros(len(out), bool)
    covered[step_idx[full]] = True
    out[covered] = value
    return ~covered[step_idx]


def _own_groups(groups: np.ndarray, alone: np.ndarray) -> np.ndarray:
    """``groups`` (A, T) with every box of ``alone`` (A, T) in a drawing group of its own
    at its step, as if it overlapped every other box of the step."""
    if not alone.any():
        return groups
    groups = groups.copy()
    top = int(groups.max()) + 1
    for t in np.flatnonzero(alone.any(axis=0)).tolist():
        agents = np.flatnonzero(alone[:, t])
        groups[agents, t] = top + np.arange(len(agents))
    return groups


def _clip_far_boxes(
    prepared: PreparedBoxes,
    frame: AgentFrame,
    boxes: np.ndarray,
    which: tuple[np.ndarray, np.ndarray],
    safe_px: float,
    scale: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``boxes`` (n, 4, 2) of (agent, step) ``which``, in 1/``scale`` pixels, with the
    far ones (a corner more than ``safe_px`` outside the raster) rebuilt from centre and
    half-axes and clipped to the raster (:func:`~rasterkit.layers.clip.clip_boxes`):
    (boxes, keep (n,), full), in their order, those that miss the raster left out;
    ``full`` marks the boxes kept that cover the whole raster."""
    g = frame.geometry
    near = inside_mask(boxes, image_rect(g.width, g.height, safe_px, scale))  # (n, 4)
    far = ~(near[:, 0] & near[:, 1] & near[:, 2] & near[:, 3])
    affine = frame.pixel_affine * scale  # exactly the fixed-point map for scale 2**bits
    agent_idx, step_idx = which[0][far], which[1][far]
    centres, axes = world_box_axes(*prepared.axes_key)
    centres = centres[agent_idx, step_idx] @ affine[:, :2].T + affine[:, 2]
    axes = axes[agent_idx, step_idx] @ affine[:, :2].T
    rect = image_rect(g.width, g.height, CLIP_MARGIN_PX, scale)
    clipped, kept, covers = clip_boxes(centres, axes, rect)
    boxes = boxes.copy()
    boxes[far] = clipped
    keep, full = np.ones(len(boxes), bool), np.zeros(len(boxes), bool)
    keep[far], full[far] = kept, covers
    return boxes[keep], keep, full[keep]


def _fixed_boxes(
    prepared: PreparedBoxes, frame: AgentFrame, agent_idx: np.ndarray, step_idx: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """int32 fixed-point corners (m, 4, 2) of the boxes (agent_idx, step_idx) that meet
    the raster, their indices (m,) into ``agent_idx`` and which of them cover the whole
    raster (m,): the reference renderer's corners truncated towards zero, far or huge
    boxes clipped first (only those can be marked as covering)."""
    boxes = np.trunc(frame.to_fixed_float(prepared.corners[agent_idx, step_idx]))
    seen = np.flatnonzero(cull_boxes(boxes, frame.pixel_bounds_fixed()))
    if len(seen) < len(boxes):
        boxes = boxes[seen]
    g, scale = frame.geometry, float(1 << frame.geometry.subpixel_bits)
    full = np.zeros(len(seen), bool)
    safe = image_rect(g.width, g.height, OPENCV_SAFE_PX, scale)
    if not surely_inside(prepared.bounds, frame, safe, scale) and not inside(boxes, safe):
        which = (agent_idx[seen], step_idx[seen])
        boxes, keep, full = _clip_far_boxes(prepared, frame, boxes, which, OPENCV_SAFE_PX, scale)
        boxes, seen = np.trunc(boxes), seen[keep]
    return boxes.astype(np.int32), seen, full


def _fill_steps(
    out: np.ndarray, boxes: np.ndarray, step: np.ndarray, groups: np.ndarray, value: int, shift: int
) -> None:
    """Fill boxes (n, 4, 2) into channel ``step`` (n,) of ``out`` (T, H, W), few calls.

    The T channels of a contiguous ``out`` are one (T * H, W) image: a box that lies
    within its channel's rows is drawn there shifted down by ``step * H`` whole rows
    (an exact translation in fixed point), so one ``fillPoly`` call per drawing group
    covers every step. Boxes that cross their channel's top or bottom edge are drawn
    into their own channel, which clips them.
    """
    height, width = out.shape[1:]
    unit = 1 << shift
    ys = boxes[:, :, 1]
    y_lo = np.minimum(np.minimum(ys[:, 0], ys[:, 1]), np.minimum(ys[:, 2], ys[:, 3]))
    y_hi = np.maximum(np.maximum(ys[:, 0], ys[:, 1]), np.maximum(ys[:, 2], ys[:, 3]))
    inside = (y_lo >= 0) & (y_hi <= (height - 1) * unit)
    if out.flags.c_contiguous and inside.any():
        tall = out.reshape(-1, width)
        moved = boxes[inside]
        moved[:, :, 1] += (step[inside] * (height * unit))[:, None]
        fill_boxes(tall, moved, value, shift, groups[inside])
    else:
        inside[:] = False
    for t in np.unique(step[~inside]).tolist():
        at = (step == t) & ~inside
        fill_boxes(out[t], boxes[at], value, shift, groups[at])


class TargetHistoryLayer(_AgentBoxLayer):
    """The target agent's own box at each history step (11 channels by default)."""

    name = "target_history"
    _prefix = "target"
    _may_overlap = False

    def _agents_mask(self, n_agents: int, target: int) -> np.ndarray:
        mask = np.zeros(n_agents, bool)
        mask[target] = True
        return mask


class OtherAgentsLayer(_AgentBoxLayer):
    """Every other agent's box at each history step (11 channels by default)."""

    name = "other_agents"
    _prefix = "others"
    _may_overlap = True

    def _agents_mask(self, n_agents: int, target: int) -> np.ndarray:
        mask = np.ones(n_agents, bool)
        mask[target] = False
        return mask
