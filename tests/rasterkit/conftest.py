"""Shared helpers of the rasterkit tests, as fixtures.

``tiny``: small schema-exact stores written part by part (test_store.py,
test_store_damage.py). ``hand``: hand-built scenes, no WOMD parsing, and a layer drawn
on one of them (test_layers.py, test_drawing_limits.py).
"""

from __future__ import annotations

import numpy as np
import pytest

from rasterkit import store as rks
from rasterkit.frame import AgentFrame, Geometry
from rasterkit.scene import N_STEPS, Agents, Roadgraph, Scene, TrafficLights

# ---------------------------------------------------------------------- small stores

C, H, W = 25, 20, 16  # small rasters keep the tests fast; W != H catches axis mix-ups
SHARD = 8  # small shards: several shards per part and a partial last shard
SPEC = {
    "preset": "test",
    "geometry": {"image_size": [W, H], "pixels_per_metre": 1.3125, "target_pixel": [4.0, 10.0]},
    "layers": [{"layer": "roadmap", "style": "semantic"}],
    "channel_names": [f"ch{k}" for k in range(C)],
}
CHANNELS = SPEC["channel_names"]


def make_part(n: int, s: int, seed: int) -> tuple[dict, dict]:
    """Random but schema-exact samples and scenes (distinct per seed)."""
    rng = np.random.default_rng(seed)
    raster = (rng.random((n, C, H, W)) < 0.1).astype(np.uint8) * 255
    raster[:, :3] = rng.integers(0, 256, (n, 3, H, W), dtype=np.uint8)
    samples = {
        "raster": raster,
        "future_xy": rng.normal(size=(n, 80, 2)).astype(np.float32),
        "future_valid": rng.random((n, 80)) < 0.8,
        "history_xy": rng.normal(size=(n, 11, 2)).astype(np.float32),
        "history_valid": rng.random((n, 11)) < 0.8,
        "current_xy": rng.normal(size=(n, 2)).astype(np.float32) * 1000,
        "yaw": rng.uniform(-np.pi, np.pi, n).astype(np.float32),
        "velocity": rng.normal(size=(n, 2)).astype(np.float32),
        "length": rng.uniform(1, 6, n).astype(np.float32),
        "width": rng.uniform(0.5, 2.5, n).astype(np.float32),
        "object_id": rng.integers(0, 2**40, n).astype(np.int64),
        "agent_type": rng.integers(0, 5, n).astype(np.int8),
        "scene_index": np.sort(rng.integers(0, max(s, 1), n)).astype(np.int32),
        "record_index": rng.integers(0, 500, n).astype(np.int32),
        "agent_slot": rng.integers(0, 128, n).astype(np.int16),
    }
    scenes = {
        "scenario_id": np.array([f"{seed:03d}{rng.integers(2**48):013x}" for _ in range(s)]),
        "gt_trajectory": rng.normal(size=(s, 128, 91, 7)).astype(np.float32),
        "gt_valid": rng.random((s, 128, 91)) < 0.5,
        "gt_object_id": rng.integers(-1, 10**6, (s, 128)).astype(np.int64),
        "gt_object_type": rng.integers(0, 5, (s, 128)).astype(np.int8),
    }
    return samples, scenes


def new_store(path, **kw) -> rks.StoreWriter:
    """A store writer for ``SPEC`` at ``path``, in shards of ``SHARD`` samples unless
    ``shard_samples`` is given (other keywords go to ``create_store``)."""
    kw.setdefault("shard_samples", SHARD)
    kw.setdefault("options", {"selection": "test"})
    return rks.create_store(path, raster_spec=SPEC, channel_names=CHANNELS, **kw)


def write_parts(writer: rks.StoreWriter, parts: dict[str, tuple[int, int, int]]) -> dict:
    """Write and record parts {name: (n, s, seed)} in the given order; returns the data."""
    data = {}
    for name, (n, s, seed) in parts.items():
        data[name] = make_part(n, s, seed)
        rks.write_part(writer.url, name, *data[name], {"source": {"path": f"src-{name}"}})
        writer.record_part(name, {"path": f"src-{name}", "records": s, "samples": n})
    return data


class TinyStores:
    """The small stores' constants and helpers: rasters ``C`` x ``H`` x ``W``, shards of
    ``SHARD`` samples, raster spec ``SPEC`` with channels ``CHANNELS``."""

    C, H, W = C, H, W
    SHARD = SHARD
    SPEC = SPEC
    CHANNELS = CHANNELS
    make_part = staticmethod(make_part)
    new_store = staticmethod(new_store)
    write_parts = staticmethod(write_parts)


@pytest.fixture(scope="session")
def tiny() -> TinyStores:
    """The small stores' constants and helpers (``tiny.SHARD``, ``tiny.new_store(path)``,
    ``tiny.write_parts(writer, parts)``, ...)."""
    return TinyStores()


# ----------------------------------------------------- hand-built scenes (no WOMD parsing)


def agents(
    xy: list[tuple[float, float]],
    heading: list[float] | None = None,
    size: list[tuple[float, float]] | None = None,
    ids: list[int] | None = None,
    valid: np.ndarray | None = None,
    types: list[int] | None = None,
) -> Agents:
    """Agents standing still at ``xy`` for all 91 steps (unless ``valid`` says otherwise)."""
    n = len(xy)
    heading = heading or [0.0] * n
    size = size or [(4.0, 2.0)] * n
    pos = np.repeat(np.asarray(xy, np.float32)[:, None, :], N_STEPS, axis=1)
    return Agents(
        xy=pos,
        valid=np.ones((n, N_STEPS), bool) if valid is None else valid,
        length=np.repeat(np.asarray([s[0] for s in size], np.float32)[:, None], N_STEPS, 1),
        width=np.repeat(np.asarray([s[1] for s in size], np.float32)[:, None], N_STEPS, 1),
        heading=np.repeat(np.asarray(heading, np.float32)[:, None], N_STEPS, 1),
        velocity=np.zeros((n, N_STEPS, 2), np.float32),
        id=np.asarray(ids if ids is not None else range(1, n + 1), np.int64),
        type=np.asarray(types or [1] * n, np.int64),
        tracks_to_predict=np.ones(n, bool),
        objects_of_interest=np.zeros(n, bool),
        is_sdc=np.zeros(n, bool),
    )


def roadgraph(polylines: list[tuple[int, int, list[tuple[float, float]]]]) -> Roadgraph:
    """Polylines given as (id, type, points); sorted by id like the parser does."""
    polylines = sorted(polylines, key=lambda p: p[0])
    xy = np.concatenate([np.asarray(p[2], np.float32).reshape(-1, 2) for p in polylines])
    lengths = [len(p[2]) for p in polylines]
    return Roadgraph(
        xy=xy,
        offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        ids=np.asarray([p[0] for p in polylines], np.int64),
        types=np.asarray([p[1] for p in polylines], np.int64),
    )


def scene(a: Agents, rg: Roadgraph | None = None, tl: TrafficLights | None = None) -> Scene:
    """A scene from parts, with an empty roadgraph and no lights by default."""
    return Scene(
        scenario_id="test",
        agents=a,
        roadgraph=rg if rg is not None else Roadgraph.empty(),
        traffic_lights=tl if tl is not None else TrafficLights.empty(),
    )


def render(layer, sc, target=0):
    """The 224 x 224 channels ``layer`` draws of scene ``sc`` around agent ``target``, in the
    default geometry, on the layer's background."""
    frame = AgentFrame.for_agent(sc, target, Geometry())
    out = np.empty((layer.n_channels, 224, 224), np.uint8)
    out[:] = np.asarray(layer.background, np.uint8)[:, None, None]
    layer.render(layer.prepare(sc), frame, out)
    return out


class HandBuilt:
    """Builders of hand-built scenes: ``agents``, ``roadgraph``, ``scene``, and ``render``
    (a layer drawn on a scene)."""

    agents = staticmethod(agents)
    roadgraph = staticmethod(roadgraph)
    scene = staticmethod(scene)
    render = staticmethod(render)


@pytest.fixture(scope="session")
def hand() -> HandBuilt:
    """Builders of hand-built scenes (``hand.scene(hand.agents([(0.0, 0.0)]))``, ...)."""
    return HandBuilt()
