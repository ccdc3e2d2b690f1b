"""Per-sample random numbers that are pure functions of (seed, epoch, sample), and the
agent-frame augmentation drawn from them.

:func:`uniform` is the counter-based generator behind every augmentation;
:class:`FrameAugment` turns and shifts the agent frames of samples rasterized in the
loader (TFRecord shard input).

Specification: docs/model.md, "Augmentation that a store cannot give".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rasterkit.frame import AgentFrame

__all__ = ["FrameAugment", "uniform"]

#: Streams of :func:`uniform`: one per random quantity.
MIRROR_STREAM, TURN_STREAM, SHIFT_X_STREAM, SHIFT_Y_STREAM = 0, 1, 2, 3


def uniform(seed: int, epoch: int, index: np.ndarray, stream: int = 0) -> np.ndarray:
    """Uniform [0, 1) float64 per index, a pure function of (seed, epoch, index, stream):
    splitmix64's finaliser over a mix of the four (counter-based, no RNG state)."""
    with np.errstate(over="ignore"):
        z = (
            np.uint64(seed % 2**64) * np.uint64(0x9E3779B97F4A7C15)
            + np.uint64(epoch % 2**64) * np.uint64(0xD1B54A32D192ED03)
            + np.asarray(index).astype(np.uint64)
            + np.uint64(0x9E3779B97F4A7C15)
            + np.uint64(stream % 2**64) * np.uint64(0xA0761D6478BD642F)
        )
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z ^= z >> np.uint64(31)
    return (z >> np.uint64(11)).astype(np.float64) * 2.0**-53


@dataclass(frozen=True)
class FrameAugment:
    """Random turns and shifts of the agent frame, seeded per (seed, epoch, sample).

    ``rotate_deg``: the largest turn (degrees, either way); ``shift_m``: the largest
    shift of the origin along each of the target's axes (metres). Zero for both: off.
    """

    rotate_deg: float = 0.0
    shift_m: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.rotate_deg < 0 or self.shift_m < 0:
            raise ValueError("rotate_deg and shift_m must be >= 0")

    @property
    def enabled(self) -> bool:
        """Whether any frame is moved."""
        return self.rotate_deg > 0 or self.shift_m > 0

    def draws(self, epoch: int, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(turn (N,) radians, shift (N, 2) metres in the target's frame) of samples
        ``index`` (global indices) in ``epoch``."""
        index = np.asarray(index, np.int64)

        def centred(stream: int) -> np.ndarray:
            return 2.0 * uniform(self.seed, epoch, index, stream) - 1.0

        turn = centred(TURN_STREAM) * math.radians(self.rotate_deg)
        shift = np.stack([centred(SHIFT_X_STREAM), centred(SHIFT_Y_STREAM)], -1) * self.shift_m
        return turn, shift

    def moved_frames(
        self, epoch: int, index: np.ndarray, frames: list[AgentFrame]
    ) -> list[AgentFrame]:
        """``frames`` (of samples ``index``) turned and shifted for ``epoch``."""
        turn, shift = self.draws(epoch, index)
        return [f.moved(shift[n], float(turn[n])) for n, f in enumerate(frames)]
