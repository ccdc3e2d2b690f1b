"""The batch transform of stored samples (``rasterkit.frame.local_to_world`` and
``world_to_local``: predictions to the world, the world to a sample's frame) agrees
with each :class:`AgentFrame`'s own, and the two invert each other."""

from __future__ import annotations

import numpy as np

from rasterkit.frame import AgentFrame, Geometry, local_to_world, world_to_local


def test_batch_transform_equals_each_frames_own() -> None:
    rng = np.random.default_rng(0)
    n = 7
    centers = rng.normal(size=(n, 2)) * 500
    yaws = rng.uniform(-10, 10, n)  # WOMD yaws are not wrapped
    local = rng.normal(size=(n, 6, 80, 2)) * 30  # modes x steps per frame
    world = local_to_world(local, centers, yaws)
    for k in range(n):
        frame = AgentFrame(Geometry(), 0, centers[k], float(yaws[k]))
        np.testing.assert_allclose(world[k], frame.to_world(local[k]), rtol=0, atol=1e-9)
        np.testing.assert_allclose(frame.to_local(world[k]), local[k], rtol=0, atol=1e-9)
    np.testing.assert_allclose(world_to_local(world, centers, yaws), local, rtol=0, atol=1e-9)
    one = world_to_local(world[:1, 0, 0], centers[:1], yaws[:1])  # (1, 2): one frame, one point
    np.testing.assert_allclose(one, local[:1, 0, 0], rtol=0, atol=1e-9)
