"""Synthetic WOMD scenarios as feature arrays, for tests and demos without the real data.

:func:`make_features` returns exactly the keys, shapes and dtypes of the feature table
(:mod:`rasterkit.womd.features`), deterministic from the seed; the roadgraph is
:mod:`rasterkit.womd.synthetic_map`'s, encoding and writing shards
:mod:`rasterkit.womd.synthetic`'s. What a scenario holds: docs/womd-input.md,
"Synthetic shards".
"""

from __future__ import annotations

import numpy as np

from rasterkit.womd.features import (
    AGENT_STEP_FIELDS,
    N_AGENTS,
    N_TL,
    SEGMENTS,
    TL_STEP_FIELDS,
    feature_specs,
    normalize_version,
    roadgraph_samples,
)
from rasterkit.womd.synthetic_map import SyntheticMap, make_map, roadgraph_features, tangents

__all__ = ["make_features"]

N_STEPS = 91
CURRENT = 10
DT = 0.1

# WOMD codes.
VEHICLE, PEDESTRIAN, CYCLIST = 1, 2, 3
TL_ARROW = (1, 2, 3)  # stop, caution, go
TL_BALL = (4, 5, 6)


# --------------------------------------------------------------------------- agents


def _point_along(route: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions and headings at arc lengths ``s`` along ``route`` (extrapolated past ends)."""
    seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
    cum = np.concatenate(([0.0], np.cumsum(seg)))
    xy = np.stack([np.interp(s, cum, route[:, 0]), np.interp(s, cum, route[:, 1])], axis=1)
    tan = tangents(route)
    head = np.unwrap(np.arctan2(tan[:, 1], tan[:, 0]))
    heading = np.interp(s, cum, head)
    over = s > cum[-1]
    if over.any():
        xy[over] = route[-1] + (s[over] - cum[-1])[:, None] * tan[-1]
    under = s < 0
    if under.any():
        xy[under] = route[0] + s[under][:, None] * tan[0]
    return xy, heading


def _drive(
    rng: np.random.Generator, route: np.ndarray, speed_range: tuple[float, float]
) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(N_STEPS) * DT
    total = float(np.linalg.norm(np.diff(route, axis=0), axis=1).sum())
    v0 = rng.uniform(*speed_range)
    accel = rng.uniform(-1.2, 1.2)
    speed = np.clip(v0 + accel * t, 0.0, 18.0)
    s = rng.uniform(0.0, max(total - 60.0, 1.0)) + np.concatenate(
        ([0.0], np.cumsum(speed[:-1] * DT))
    )
    xy, heading = _point_along(route, s)
    xy = xy + rng.normal(0.0, 0.15) * np.stack([-np.sin(heading), np.cos(heading)], axis=1)
    return xy, heading


def _walk(rng: np.random.Generator, start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    heading = rng.uniform(-np.pi, np.pi) + np.cumsum(rng.normal(0.0, 0.03, N_STEPS))
    speed = 0.0 if rng.random() < 0.2 else rng.uniform(0.6, 1.8)
    steps = speed * DT * np.stack([np.cos(heading), np.sin(heading)], axis=1)
    xy = (
        start
        + rng.normal(0.0, 1.0, 2)
        + np.concatenate([[[0.0, 0.0]], np.cumsum(steps[:-1], axis=0)])
    )
    return xy, heading


def _validity(rng: np.random.Generator, pattern: str) -> np.ndarray:
    valid = np.ones(N_STEPS, bool)
    if pattern == "history":  # full history and current, leaves during the future
        valid[int(rng.integers(45, N_STEPS)) :] = False
    elif pattern == "late":
        valid[: int(rng.integers(1, 80))] = False
    elif pattern == "early":
        valid[int(rng.integers(1, 80)) :] = False
    elif pattern == "gaps":
        for _ in range(int(rng.integers(1, 4))):
            start = int(rng.integers(1, N_STEPS - 6))
            valid[start : start + int(rng.integers(1, 6))] = False
    elif pattern == "short":
        length = int(rng.integers(1, 16))
        start = int(rng.integers(0, N_STEPS - length + 1))
        valid[:] = False
        valid[start : start + length] = True
    return valid


_PATTERNS = ("full", "history", "late", "early", "gaps", "short")
_PATTERN_P = (0.35, 0.15, 0.15, 0.1, 0.15, 0.1)


def _agent_features(
    rng: np.random.Generator,
    world: SyntheticMap,
    n_agents: int,
    n_predict: int,
    timestamps: np.ndarray,
    ground: np.ndarray,
) -> dict[str, np.ndarray]:
    """The ``state/*`` features of ``n_agents`` agents on ``world``, ``n_predict`` of them
    to predict (docs/womd-input.md, "Synthetic shards")."""
    fields = {
        name: np.full((N_AGENTS, N_STEPS), -1.0, np.float32)
        for name, k in AGENT_STEP_FIELDS
        if k == "float"
    }
    valid = np.zeros((N_AGENTS, N_STEPS), bool)
    types = np.full(N_AGENTS, -1.0, np.float32)
    ids = np.full(N_AGENTS, -1.0, np.float32)
    ids[:n_agents] = rng.choice(4000, size=n_agents, replace=False)
    n_core = min(n_agents, max(n_predict + 4, 12))  # agents with full history, SDC first
    sdc_slot = int(rng.integers(0, n_core))
    for a in range(n_agents):
        if a == sdc_slot:
            kind, pattern = VEHICLE, "full"
        else:
            kind = int(rng.choice([VEHICLE, PEDESTRIAN, CYCLIST], p=[0.75, 0.18, 0.07]))
            pattern = (
                str(rng.choice(["full", "history"]))
                if a < n_core
                else str(rng.choice(_PATTERNS, p=_PATTERN_P))
            )
        xy, heading, dims = _motion(rng, world, kind, may_park=a != sdc_slot)
        values = _step_values(xy, heading, dims, kind, ground)
        row_valid = _validity(rng, pattern)
        for name, series in values.items():
            fields[name][a, row_valid] = series[row_valid]
        valid[a] = row_valid
        types[a] = kind
    tracks_to_predict, interest = _choose_targets(rng, valid, n_predict)
    is_sdc = np.zeros(N_AGENTS, np.int64)
    is_sdc[sdc_slot] = 1
    return {
        "state/id": ids,
        "state/type": types,
        "state/is_sdc": is_sdc,
        "state/tracks_to_predict": tracks_to_predict,
        "state/objects_of_interest": interest,
        "state/difficulty_level": np.zeros(N_AGENTS, np.int64),
        **_agent_segments(fields, valid, timestamps),
    }


def _motion(
    rng: np.random.Generator, world: SyntheticMap, kind: int, *, may_park: bool
) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float]]:
    """One agent's positions (N_STEPS, 2), headings (N_STEPS,) and box (length, width,
    height): a vehicle drives a route or is parked at the road edge (unless not
    ``may_park``), a cyclist rides a bike route, a pedestrian walks."""
    if kind == VEHICLE:
        parked = may_park and rng.random() < 0.15
        route = world.routes[int(rng.integers(len(world.routes)))]
        xy, heading = _drive(rng, route, (0.0, 0.0) if parked else (0.0, 15.0))
        if parked:
            road = world.roads[int(rng.integers(len(world.roads)))]
            i = int(rng.integers(len(road.s)))
            side = float(rng.choice([-1.0, 1.0]))
            xy = np.repeat(
                road.center[i] + side * (road.edge - 1.2) * road.normal[i][None], N_STEPS, 0
            )
            tangent = np.arctan2(-road.normal[i][0], road.normal[i][1])
            heading = np.full(N_STEPS, tangent + (np.pi if side > 0 else 0.0))
        big = rng.random() < 0.08
        dims = (
            (rng.uniform(8.0, 12.0), rng.uniform(2.4, 2.6), rng.uniform(3.0, 3.8))
            if big
            else (rng.uniform(4.0, 5.4), rng.uniform(1.8, 2.2), rng.uniform(1.4, 2.0))
        )
    elif kind == CYCLIST:
        route = world.bike_routes[int(rng.integers(len(world.bike_routes)))]
        xy, heading = _drive(rng, route, (2.0, 7.0))
        dims = (rng.uniform(1.6, 2.0), rng.uniform(0.6, 0.9), rng.uniform(1.5, 1.9))
    else:
        start = world.walk_points[int(rng.integers(len(world.walk_points)))]
        xy, heading = _walk(rng, start)
        dims = (rng.uniform(0.5, 1.0), rng.uniform(0.5, 0.9), rng.uniform(1.5, 1.9))
    return xy, heading, dims


def _step_values(
    xy: np.ndarray,
    heading: np.ndarray,
    dims: tuple[float, float, float],
    kind: int,
    ground: np.ndarray,
) -> dict[str, np.ndarray]:
    """Every float per-step state feature of one agent from its motion (velocities by
    differences; a pedestrian faces where it walks)."""
    velocity = np.gradient(xy, DT, axis=0)
    speed = np.linalg.norm(velocity, axis=1)
    moving = speed > 0.05
    vel_yaw = np.where(moving, np.arctan2(velocity[:, 1], velocity[:, 0]), heading)
    if kind == PEDESTRIAN:
        heading = vel_yaw
    z = ground[0] + ground[1] * xy[:, 0] + ground[2] * xy[:, 1] + dims[2] / 2
    return {
        "x": xy[:, 0],
        "y": xy[:, 1],
        "z": z,
        "bbox_yaw": heading,
        "length": np.full(N_STEPS, dims[0]),
        "width": np.full(N_STEPS, dims[1]),
        "height": np.full(N_STEPS, dims[2]),
        "velocity_x": velocity[:, 0],
        "velocity_y": velocity[:, 1],
        "vel_yaw": vel_yaw,
        "speed": speed,
    }


def _choose_targets(
    rng: np.random.Generator, valid: np.ndarray, n_predict: int
) -> tuple[np.ndarray, np.ndarray]:
    """``tracks_to_predict`` (up to ``n_predict`` agents with a valid history and current
    step and a future) and ``objects_of_interest`` (a few of those), (N_AGENTS,) int64."""
    history_ok = valid[:, : CURRENT + 1].all(axis=1) & (valid[:, CURRENT + 1 :].sum(axis=1) >= 30)
    candidates = np.flatnonzero(history_ok)
    chosen = rng.choice(candidates, size=min(n_predict, candidates.size), replace=False)
    tracks_to_predict = np.zeros(N_AGENTS, np.int64)
    tracks_to_predict[chosen] = 1
    interest = np.zeros(N_AGENTS, np.int64)
    if chosen.size:
        interest[
            rng.choice(chosen, size=int(rng.integers(0, min(2, chosen.size) + 1)), replace=False)
        ] = 1
    return tracks_to_predict, interest


def _agent_segments(
    fields: dict[str, np.ndarray], valid: np.ndarray, timestamps: np.ndarray
) -> dict[str, np.ndarray]:
    """The per-step features ``state/{past,current,future}/*`` of all 91 steps' arrays."""
    out: dict[str, np.ndarray] = {}
    ts = np.where(valid, timestamps[None, :], -1).astype(np.int64)
    start = 0
    for segment, steps in SEGMENTS:
        sl = slice(start, start + steps)
        for name, _ in AGENT_STEP_FIELDS:
            if name == "valid":
                out[f"state/{segment}/valid"] = valid[:, sl].astype(np.int64)
            elif name == "timestamp_micros":
                out[f"state/{segment}/timestamp_micros"] = ts[:, sl].copy()
            else:
                out[f"state/{segment}/{name}"] = fields[name][:, sl].copy()
        start += steps
    return out


# --------------------------------------------------------------------------- traffic lights


def _traffic_light_features(
    rng: np.random.Generator, world: SyntheticMap | None, timestamps: np.ndarray, ground: np.ndarray
) -> dict[str, np.ndarray]:
    state = np.full((N_STEPS, N_TL), -1, np.int64)
    lane = np.full((N_STEPS, N_TL), -1, np.int64)
    valid = np.zeros((N_STEPS, N_TL), bool)
    xyz = np.full((N_STEPS, N_TL, 3), -1.0, np.float32)
    if world is not None and rng.random() < 0.75:
        approaches = [
            (p, pid)
            for p, pid in zip(world.polylines, world.ids, strict=True)
            if p.kind == "approach"
        ]
        n = min(N_TL, len(approaches))
        order = rng.permutation(len(approaches))[:n]
        green = int(rng.integers(25, 60))
        yellow = 30
        period = 2 * (green + yellow)
        phase = int(rng.integers(0, period))
        t = np.arange(N_STEPS)
        for slot, k in enumerate(order):
            poly, pid = approaches[int(k)]
            end = poly.points[-1]
            tau = (t + phase + poly.road * (green + yellow)) % period
            codes = (
                TL_ARROW
                if poly.lane == world.roads[poly.road].lanes - 1 and rng.random() < 0.5
                else TL_BALL
            )
            s = np.where(tau < green, codes[2], np.where(tau < green + yellow, codes[1], codes[0]))
            if rng.random() < 0.1:
                s[:] = 0  # unknown state
            row_valid = np.ones(N_STEPS, bool)
            if rng.random() < 0.25:
                row_valid[int(rng.integers(20, N_STEPS)) :] = False
            state[row_valid, slot] = s[row_valid]
            lane[row_valid, slot] = pid
            valid[row_valid, slot] = True
            z = ground[0] + ground[1] * end[0] + ground[2] * end[1] + 5.0
            xyz[row_valid, slot] = (end[0], end[1], z)
    out: dict[str, np.ndarray] = {}
    start = 0
    for segment, steps in SEGMENTS:
        sl = slice(start, start + steps)
        columns = {
            "state": state[sl],
            "valid": valid[sl].astype(np.int64),
            "x": xyz[sl, :, 0],
            "y": xyz[sl, :, 1],
            "z": xyz[sl, :, 2],
            "id": lane[sl],
        }
        for name, _ in TL_STEP_FIELDS:
            out[f"traffic_light_state/{segment}/{name}"] = np.ascontiguousarray(columns[name])
        out[f"traffic_light_state/{segment}/timestamp_micros"] = timestamps[sl].astype(np.int64)
        start += steps
    return out


# --------------------------------------------------------------------------- features


def _rng(rng: np.random.Generator | int | None) -> np.random.Generator:
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def make_features(
    rng: np.random.Generator | int | None = None,
    *,
    scenario_id: str | None = None,
    version: str = "1.1",
    n_agents: int | None = None,
    n_tracks_to_predict: int | None = None,
    empty_roadgraph: bool = False,
) -> dict[str, np.ndarray]:
    """One synthetic scenario as ``{feature name: array}`` in the feature table's layout.

    ``rng`` is a seed or a Generator; ``version`` picks the roadgraph size (20000
    samples for "1.0"/"1.1", 30000 for "1.2"+); ``n_agents`` (default 60-100) and
    ``n_tracks_to_predict`` (default 4-8, at most 8) size the agents;
    ``empty_roadgraph`` writes all 20000/30000 samples as invalid -1 padding (and
    no traffic lights), like WOMD test records.
    """
    rng = _rng(rng)
    version = normalize_version(version)
    if n_agents is None:
        n_agents = int(rng.integers(60, 101))
    if not 1 <= n_agents <= N_AGENTS:
        raise ValueError(f"n_agents must be in 1..{N_AGENTS}, got {n_agents}")
    if n_tracks_to_predict is None:
        n_tracks_to_predict = int(rng.integers(4, 9))
    if not 0 <= n_tracks_to_predict <= 8:
        raise ValueError(f"n_tracks_to_predict must be in 0..8, got {n_tracks_to_predict}")
    if scenario_id is None:
        scenario_id = rng.bytes(8).hex()
    origin = rng.uniform(-3000.0, 3000.0, 2)
    ground = np.array([rng.uniform(-50.0, 150.0), rng.normal(0, 0.01), rng.normal(0, 0.01)])
    drift = rng.uniform(0.0, 100.0)
    timestamps = np.round(np.arange(N_STEPS) * (100000.0 - drift)).astype(np.int64)

    world = make_map(rng, origin)
    features: dict[str, np.ndarray] = {}
    features.update(
        roadgraph_features(None if empty_roadgraph else world, roadgraph_samples(version), ground)
    )
    features["scenario/id"] = np.array([scenario_id.encode()], dtype=object)
    features.update(_agent_features(rng, world, n_agents, n_tracks_to_predict, timestamps, ground))
    features.update(
        _traffic_light_features(rng, None if empty_roadgraph else world, timestamps, ground)
    )
    # Keep the table's order and dtypes exactly.
    return {
        spec.name: np.asarray(features[spec.name], dtype=spec.dtype).reshape(spec.shape)
        for spec in feature_specs(version)
    }
