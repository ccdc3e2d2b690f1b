"""The agent frame: the one place that owns the world -> agent -> pixel transform.

A raster is centred on a target agent: its current position ``c`` sits at
``Geometry.target_pixel`` and its direction (heading or velocity) points along
increasing column. For a world point ``p``::

    local = R(-yaw) (p - c)                      # metres, agent frame
    pixel = local * pixels_per_metre + target_pixel   # (column, row)

The agent's left (+y in its frame) points to increasing row. Points handed to
OpenCV carry ``subpixel_bits`` fractional bits (OpenCV's ``shift``), truncated
towards zero as the MotionCNN authors' renderer does.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import cached_property

import cv2
import numpy as np

from rasterkit.scene import CURRENT, Scene

ROTATION_SOURCES = ("heading", "velocity")


def local_to_world(local: np.ndarray, center: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Agent-frame points of N frames to world metres: ``R(yaw) local + center``.

    ``local`` is (N, ..., 2), ``center`` (N, 2) and ``yaw`` (N,) (one frame: add a
    leading axis of 1); float64 result of ``local``'s shape. The batch form of
    :meth:`AgentFrame.to_world`, for stored samples (``current_xy``, ``yaw``)."""
    local = np.asarray(local, dtype=np.float64)
    cos, sin, c = _frames(center, yaw, local.ndim)
    x, y = local[..., 0], local[..., 1]
    return np.stack([cos * x - sin * y + c[0], sin * x + cos * y + c[1]], axis=-1)


def world_to_local(world: np.ndarray, center: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World points of N frames in their agent frames, the inverse of
    :func:`local_to_world` (same shapes)."""
    world = np.asarray(world, dtype=np.float64)
    cos, sin, c = _frames(center, yaw, world.ndim)
    dx, dy = world[..., 0] - c[0], world[..., 1] - c[1]
    return np.stack([cos * dx + sin * dy, -sin * dx + cos * dy], axis=-1)


def _frames(
    center: np.ndarray, yaw: np.ndarray, ndim: int
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """cos, sin and the centre's x, y of N frames, shaped to broadcast over points of
    ``ndim`` dimensions (N leading, 2 trailing)."""
    shape = (-1,) + (1,) * (ndim - 2)
    yaw = np.asarray(yaw, dtype=np.float64).reshape(shape)
    c = np.asarray(center, dtype=np.float64).reshape(-1, 2)
    return np.cos(yaw), np.sin(yaw), (c[:, 0].reshape(shape), c[:, 1].reshape(shape))


@dataclass(frozen=True)
class Geometry:
    """Raster geometry shared by every layer of a spec.

    ``image_size`` is (width, height) in pixels, ``target_pixel`` the (column, row)
    of the target's current position. ``rotation`` picks the frame's x axis: the
    agent's box heading (``bbox_yaw``) or its velocity direction (falling back to the
    heading below ``min_speed_for_velocity`` m/s).
    """

    image_size: tuple[int, int] = (224, 224)
    pixels_per_metre: float = 1.3125
    target_pixel: tuple[float, float] = (56.0, 112.0)
    rotation: str = "heading"
    subpixel_bits: int = 9
    min_speed_for_velocity: float = 0.5

    def __post_init__(self) -> None:
        if self.rotation not in ROTATION_SOURCES:
            raise ValueError(f"rotation must be one of {ROTATION_SOURCES}, got {self.rotation!r}")
        if self.pixels_per_metre <= 0:
            raise ValueError("pixels_per_metre must be positive")
        if not 0 <= self.subpixel_bits <= 16:
            raise ValueError("subpixel_bits must be in 0..16")
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        object.__setattr__(self, "target_pixel", tuple(float(v) for v in self.target_pixel))

    @property
    def width(self) -> int:
        """Raster width in pixels."""
        return self.image_size[0]

    @property
    def height(self) -> int:
        """Raster height in pixels."""
        return self.image_size[1]

    def to_dict(self) -> dict:
        """A JSON-able description, stored in the store's attributes."""
        d = asdict(self)
        d["image_size"] = list(self.image_size)
        d["target_pixel"] = list(self.target_pixel)
        return d


@dataclass(frozen=True, eq=False)
class AgentFrame:
    """The frame of one target agent in one scene.

    ``agent_index`` is the target's slot in ``scene.agents``; ``center`` (world
    metres) and ``yaw`` (radians) define the agent frame.
    """

    geometry: Geometry
    agent_index: int
    center: np.ndarray  # (2,) float64
    yaw: float

    @classmethod
    def for_agent(cls, scene: Scene, agent_index: int, geometry: Geometry) -> AgentFrame:
        """The frame of ``scene.agents[agent_index]`` at the current step."""
        agents = scene.agents
        center = agents.xy[agent_index, CURRENT].astype(np.float64)
        yaw = float(agents.heading[agent_index, CURRENT])
        if geometry.rotation == "velocity":
            vx, vy = agents.velocity[agent_index, CURRENT].astype(np.float64)
            if np.hypot(vx, vy) >= geometry.min_speed_for_velocity:
                yaw = float(np.arctan2(vy, vx))
        return cls(geometry=geometry, agent_index=agent_index, center=center, yaw=yaw)

    def moved(self, shift: np.ndarray | tuple[float, float], turn: float) -> AgentFrame:
        """This frame with its origin moved by ``shift`` (metres, in this frame's axes)
        and its axes turned by ``turn`` radians (counter-clockwise): the frame of an
        augmented sample, whose raster and targets are drawn from it as from any frame."""
        offset = np.asarray(shift, np.float64) @ self.rotation.T  # agent axes -> world
        return AgentFrame(
            geometry=self.geometry,
            agent_index=self.agent_index,
            center=self.center + offset,
            yaw=float(self.yaw + turn),
        )

    @cached_property
    def rotation(self) -> np.ndarray:
        """R(-yaw) as a (2, 2) matrix acting on row vectors: ``local = (p - c) @ rotation``."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s], [s, c]])

    def to_local(self, xy: np.ndarray) -> np.ndarray:
        """World (..., 2) -> agent frame (..., 2), metres."""
        return (np.asarray(xy, np.float64) - self.center) @ self.rotation

    def to_world(self, local: np.ndarray) -> np.ndarray:
        """Agent frame (..., 2) -> world (..., 2), metres: world = R(yaw) local + c."""
        return np.asarray(local, np.float64) @ self.rotation.T + self.center

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """World (..., 2) -> float64 pixel coordinates (column, row); integers are pixel centres."""
        return _apply_affine(xy, self.pixel_affine)

    @cached_property
    def pixel_affine(self) -> np.ndarray:
        """The (2, 3) affine map world -> pixels (OpenCV's layout)."""
        return self._affine(1.0)

    @cached_property
    def fixed_affine(self) -> np.ndarray:
        """The (2, 3) affine map world -> fixed-point pixels (``subpixel_bits`` fraction bits)."""
        return self._affine(float(1 << self.geometry.subpixel_bits))

    def _affine(self, scale: float) -> np.ndarray:
        g = self.geometry
        rot = self.rotation * (g.pixels_per_metre * scale)
        offset = np.asarray(g.target_pixel) * scale - self.center @ rot
        return np.hstack([rot.T, offset[:, None]])

    def to_fixed(self, xy: np.ndarray) -> np.ndarray:
        """World (..., 2) -> int32 fixed-point pixels for OpenCV's ``shift=subpixel_bits``.

        Truncates towards zero, as the reference renderer's ``astype(int)`` does.
        Pass float64 arrays to avoid a conversion on every call. Points more than
        about 2**31 / 2**subpixel_bits pixels from the origin do not fit in int32:
        the built-in layers check with :meth:`to_fixed_float` first and clip
        (:mod:`rasterkit.layers.clip`).
        """
        return self.to_fixed_float(xy).astype(np.int32)

    def to_fixed_float(self, xy: np.ndarray) -> np.ndarray:
        """World (..., 2) -> fixed-point pixels as float64, not yet truncated: exactly
        ``2**subpixel_bits`` times :meth:`to_pixels`, and what :meth:`to_fixed` truncates."""
        return _apply_affine(xy, self.fixed_affine)

    def pixel_bounds(self, margin_px: float = 1.0) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the image in pixels, with a margin."""
        g, m = self.geometry, margin_px
        return (-m, -m, g.width + m, g.height + m)

    def pixel_bounds_fixed(self, margin_px: float = 1.0) -> tuple[int, int, int, int]:
        """(xmin, ymin, xmax, ymax) of the image in fixed-point units, with a margin."""
        g = self.geometry
        scale = 1 << g.subpixel_bits
        m = margin_px * scale
        return (-m, -m, g.width * scale + m, g.height * scale + m)


def _apply_affine(xy: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """Points (..., 2) through a (2, 3) affine map, float64 (OpenCV's ``transform``: one
    pass over the points, faster than a numpy product for the thousands a layer moves)."""
    xy = np.ascontiguousarray(xy, dtype=np.float64)
    if xy.size == 0:
        return np.zeros(xy.shape, np.float64)
    return cv2.transform(xy.reshape(-1, 1, 2), affine).reshape(xy.shape)
