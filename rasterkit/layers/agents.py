"""Agent box layers: the target's own history and all other agents, one mask per step.

Channel ``t`` of ``n_steps`` holds the filled boxes of the agents valid at history
step ``t`` (the first channel is the oldest step, the last the current one), value
``value`` on background 0. Box corners of every agent at every history step are
computed once per scene in world coordinates; each target then transforms them in
one pass.

Two fill rules (``fill``): ``coverage`` (default) sets every pixel a box touches,
with a compiled scan-line loop (:func:`~rasterkit.layers.draw.fill_parallelograms`);
``opencv`` is the authors' renderer, OpenCV ``fillPoly`` on fixed-point corners
truncated towards zero, kept for the reference preset. OpenCV fills several
polygons of one call with the even-odd rule, so that path groups overlapping boxes
into separate calls (a per-scene overlap test) and draws parked agents once.
"""

from __future__ import annotations

import functools
from abc import abstractmethod
from dataclasses import dataclass
from typing import Literal

import numpy as np

from rasterkit.frame import AgentFrame
from rasterkit.layers.base import Layer
from rasterkit.layers.draw import cull_boxes, fill_boxes, fill_parallelograms, overlap_groups
from rasterkit.scene import CURRENT, N_HISTORY, Scene

# Slack (metres) of the per-scene overlap test; far above sub-pixel rounding (~2 mm).
OVERLAP_MARGIN_M = 0.05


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


@functools.lru_cache(maxsize=2)
def world_boxes(scene: Scene, n_steps: int, box_size: str) -> np.ndarray:
    """Box corners (A, n_steps, 4, 2) of every agent at the last ``n_steps`` history
    steps, world metres, read-only.

    Computed once per scene and shared by the layers that draw boxes with the same
    settings (target history and other agents), so a scene's arrays must not change
    once it is being rasterized. ``box_size`` as in :class:`AgentBoxParams`.
    """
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
    unit = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    local = unit[None, None] * half[:, :, None, :]  # (A, T, 4, 2)
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    corners = np.stack(
        [local[..., 0] * c - local[..., 1] * s, local[..., 0] * s + local[..., 1] * c], axis=-1
    )
    corners += xy[:, :, None, :]
    corners.setflags(write=False)
    return corners


@dataclass(frozen=True, eq=False)
class PreparedBoxes:
    """World-frame box corners (A, T, 4, 2) and the boxes to draw per step (A, T).

    For the ``opencv`` fill only: drawing groups (A, T), which keep overlapping boxes
    of a step apart, and the agents whose box is the same at every step (A,), drawn
    once for all steps (and then not in ``drawable``). The ``coverage`` fill needs
    neither: its groups are all 0 and no agent is static.
    """

    corners: np.ndarray
    drawable: np.ndarray
    groups: np.ndarray
    static: np.ndarray


class _AgentBoxLayer(Layer):
    """Shared machinery of the two agent layers; subclasses choose whose boxes to draw."""

    Params = AgentBoxParams
    _prefix: str
    _may_overlap: bool  # whether boxes of one channel can overlap each other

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
            if self._may_overlap:
                groups = overlap_groups(corners, drawable, margin=OVERLAP_MARGIN_M)
            # Parked agents: the same box at every step is drawn once and copied to all steps.
            static = drawable.all(axis=1) & (corners == corners[:, :1]).all(axis=(1, 2, 3))
            static &= p.n_steps > 1
        return PreparedBoxes(corners, drawable & ~static[:, None], groups, static)

    @abstractmethod
    def _agents_mask(self, n_agents: int, target: int) -> np.ndarray:
        """Which agent slots this layer draws for the target in slot ``target``."""

    def render(self, prepared: PreparedBoxes, frame: AgentFrame, out: np.ndarray) -> None:
        who = self._agents_mask(prepared.drawable.shape[0], frame.agent_index)
        if self.params.fill == "coverage":
            agent_idx, step_idx = np.nonzero(prepared.drawable & who[:, None])
            boxes = frame.to_pixels(prepared.corners[agent_idx, step_idx])
            fill_parallelograms(out, boxes, step_idx, self.params.value)
            return
        shift, value = frame.geometry.subpixel_bits, self.params.value
        static = np.flatnonzero(prepared.static & who)
        if len(static):
            boxes = frame.to_fixed(prepared.corners[static, 0])
            seen = cull_boxes(boxes, frame.pixel_bounds_fixed())
            if seen.any():
                once = np.zeros(out.shape[1:], np.uint8)
                # A parked box that overlaps anything at any step gets a call of its own.
                clash = prepared.groups[static[seen]].any(axis=1)
                groups = np.where(clash, np.arange(1, len(clash) + 1), 0)
                fill_boxes(once, boxes[seen], value, shift, groups)
                for t in range(out.shape[0]):
                    np.maximum(out[t], once, out=out[t])
        drawable = prepared.drawable & who[:, None]
        agent_idx, step_idx = np.nonzero(drawable)
        if len(agent_idx) == 0:
            return
        boxes = frame.to_fixed(prepared.corners[agent_idx, step_idx])  # (n, 4, 2)
        seen = cull_boxes(boxes, frame.pixel_bounds_fixed())
        if not seen.all():
            boxes, step_idx, agent_idx = boxes[seen], step_idx[seen], agent_idx[seen]
        groups = prepared.groups[agent_idx, step_idx]
        _fill_steps(out, boxes, step_idx, groups, value, shift)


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
