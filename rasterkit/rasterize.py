"""Rasterization: a spec's layers drawn for many targets of one scene.

Per-scene preparation runs once per layer; each target then gets its own
:class:`~rasterkit.frame.AgentFrame` and every layer draws into its slice of a
pre-filled (N, C, H, W) uint8 array.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np

from rasterkit.frame import AgentFrame
from rasterkit.layers.base import Layer
from rasterkit.presets import RasterSpec
from rasterkit.scene import Scene


class Rasterizer:
    """Draws the rasters of a :class:`~rasterkit.presets.RasterSpec`."""

    def __init__(self, spec: RasterSpec, layers: Sequence[Layer] | None = None) -> None:
        self.spec = spec
        self.geometry = spec.geometry
        self.layers = list(layers) if layers is not None else spec.build_layers()
        self.channel_names = tuple(c for layer in self.layers for c in layer.channel_names)
        bounds = np.cumsum([0] + [layer.n_channels for layer in self.layers])
        self._slices = [slice(a, b) for a, b in itertools.pairwise(bounds.tolist())]
        self.background = np.array(
            [v for layer in self.layers for v in layer.background], dtype=np.uint8
        )
        # Runs of channels with the same background value: one fill (a memset) each.
        edges = np.flatnonzero(np.diff(self.background)) + 1
        cuts = [0, *edges.tolist(), len(self.background)]
        self._background_runs = [
            (a, b, int(self.background[a])) for a, b in itertools.pairwise(cuts) if b > a
        ]

    @property
    def n_channels(self) -> int:
        """Channels of one raster."""
        return len(self.channel_names)

    def frames(self, scene: Scene, agent_indices: Sequence[int]) -> list[AgentFrame]:
        """The agent frame of each target."""
        return [AgentFrame.for_agent(scene, int(a), self.geometry) for a in agent_indices]

    def render(
        self,
        scene: Scene,
        frames: Sequence[AgentFrame],
        out: np.ndarray | None = None,
        rows: Sequence[int] | None = None,
    ) -> np.ndarray:
        """Rasters (N, C, H, W) uint8 for the targets of ``frames`` in ``scene``.

        With ``out`` (M, C, H, W) uint8, frame ``i`` is drawn straight into
        ``out[rows[i]]`` (``rows`` default ``0..N-1``) and ``out`` is returned: a loader
        that gathers many scenes' targets into one batch saves a copy per raster.
        """
        g = self.geometry
        if out is None:
            out = np.empty((len(frames), self.n_channels, g.height, g.width), np.uint8)
        targets = range(len(frames)) if rows is None else [int(r) for r in rows]
        for r in targets:
            for a, b, value in self._background_runs:
                out[r, a:b].fill(value)
        if not frames:
            return out
        prepared = [layer.prepare(scene) for layer in self.layers]
        for r, frame in zip(targets, frames):
            for layer, prep, sl in zip(self.layers, prepared, self._slices):
                layer.render(prep, frame, out[r, sl])
        return out
