"""A user-defined layer, as a plugin author would write it (used by the extension tests)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from rasterkit.layers import Layer
from rasterkit.scene import CURRENT


@dataclass(frozen=True)
class SpeedParams:
    """``metres_per_second_at_255``: the speed drawn as 255."""

    metres_per_second_at_255: float = 25.5


class SpeedLayer(Layer):
    """Every agent's current box, valued by its speed (one channel)."""

    name = "speed"
    Params = SpeedParams

    @property
    def channel_names(self) -> tuple[str, ...]:
        return ("speed",)

    def prepare(self, scene):
        a = scene.agents
        speed = np.hypot(a.velocity[:, CURRENT, 0], a.velocity[:, CURRENT, 1])
        value = np.clip(speed / self.params.metres_per_second_at_255 * 255, 1, 255)
        c, s = np.cos(a.heading[:, CURRENT]), np.sin(a.heading[:, CURRENT])
        hl, hw = a.length[:, CURRENT] / 2, a.width[:, CURRENT] / 2
        corners = []
        for dx, dy in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            x, y = dx * hl, dy * hw
            corners.append(np.stack([x * c - y * s, x * s + y * c], -1))
        corners = np.stack(corners, 1) + a.xy[:, CURRENT, None, :]
        return corners.astype(np.float64), value.astype(np.uint8), a.valid[:, CURRENT]

    def render(self, prepared, frame, out):
        corners, value, valid = prepared
        fixed = frame.to_fixed(corners)
        for k in np.flatnonzero(valid):
            cv2.fillPoly(
                out[0], [fixed[k]], int(value[k]), cv2.LINE_8, frame.geometry.subpixel_bits
            )
