"""The map of a synthetic WOMD scenario: a crossing of two curved roads, as WOMD
roadgraph samples.

Lane centers (approach, intersection and exit segments, plus turning lanes), road
lines between lanes, road edges (and sometimes a median), crosswalk polygons,
sometimes a stop sign (a single point) and a speed bump; sampled every 0.5 m,
polylines stored in an order unrelated to their ids, padded with -1 up to the
roadgraph capacity (20000 samples, 30000 for v1.2) and truncated there like WOMD
maps. :func:`make_map` also returns what the agents and traffic lights of
:mod:`rasterkit.womd.synthetic_scene` need: driving routes, walking points, lanes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SyntheticMap", "make_map", "roadgraph_features", "tangents"]

LANE_WIDTH = 3.7
SAMPLE_SPACING = 0.5

# WOMD roadgraph codes.
LANE_SURFACE, LANE_BIKE = 2, 3
BROKEN_WHITE, SOLID_WHITE = 6, 7
YELLOW_LINES = (9, 10, 11, 12, 13)
ROAD_EDGE, MEDIAN = 15, 16
STOP_SIGN, CROSSWALK, SPEED_BUMP = 17, 18, 19


# --------------------------------------------------------------------------- geometry


def _resample(points: np.ndarray, spacing: float = SAMPLE_SPACING) -> np.ndarray:
    """Points every ``spacing`` metres of arc length along a polyline (ends kept)."""
    seg = np.linalg.norm(np.diff(points[:, :2], axis=0), axis=1)
    s = np.concatenate(([0.0], np.cumsum(seg)))
    if s[-1] <= 0:
        return points[:1].copy()
    n = max(int(np.floor(s[-1] / spacing)), 1)
    t = np.linspace(0.0, n * spacing, n + 1)
    if s[-1] - t[-1] > 1e-6:
        t = np.append(t, s[-1])
    return np.stack([np.interp(t, s, points[:, k]) for k in range(points.shape[1])], axis=1)


def tangents(points: np.ndarray) -> np.ndarray:
    """Unit tangents (K, 2) of a polyline (K, 2), by central differences."""
    d = np.gradient(points, axis=0)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)


def _bezier(p0: np.ndarray, t0: np.ndarray, p3: np.ndarray, t3: np.ndarray) -> np.ndarray:
    k = 0.4 * float(np.linalg.norm(p3 - p0))
    p1, p2 = p0 + t0 * k, p3 - t3 * k
    u = np.linspace(0.0, 1.0, 64)[:, None]
    return (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * p1 + 3 * (1 - u) * u**2 * p2 + u**3 * p3


@dataclass
class _Road:
    center: np.ndarray  # (M, 2) dense centerline, s from -half_length to +half_length
    normal: np.ndarray  # (M, 2) left normal of the centerline
    s: np.ndarray  # (M,)
    lanes: int  # lanes per direction
    inner: float  # half width of the intersection box along this road
    edge: float  # lateral offset of the road edge
    bike: bool

    def line(self, offset: float, s0: float, s1: float) -> np.ndarray:
        """The curve at lateral ``offset`` between arc positions s0 < s1."""
        m = (self.s >= s0) & (self.s <= s1)
        return self.center[m] + offset * self.normal[m]


def _make_road(rng: np.random.Generator, origin: np.ndarray, heading: float) -> _Road:
    half = rng.uniform(110.0, 190.0)
    s = np.arange(-half, half + 1e-9, 0.25)
    u = np.array([np.cos(heading), np.sin(heading)])
    n = np.array([-u[1], u[0]])
    amp, wave, phase = rng.uniform(0.0, 4.0), rng.uniform(250.0, 500.0), rng.uniform(0, 2 * np.pi)
    lateral = amp * (np.sin(2 * np.pi * s / wave + phase) - np.sin(phase))
    center = origin + s[:, None] * u + lateral[:, None] * n
    tangent = tangents(center)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
    lanes = int(rng.choice([1, 2, 2, 3]))
    bike = bool(rng.random() < 0.3)
    edge = lanes * LANE_WIDTH + (1.8 if bike else 0.4)
    return _Road(center, normal, s, lanes, 0.0, edge, bike)


# --------------------------------------------------------------------------- roadgraph


@dataclass
class _Polyline:
    type: int
    points: np.ndarray  # (K, 2)
    kind: str = ""  # "approach", "interior", "exit", "turn" for lanes
    road: int = -1
    direction: int = 0
    lane: int = -1


@dataclass
class SyntheticMap:
    """A scenario's map: its roadgraph polylines with their ids, and what agents and
    traffic lights are placed on (routes, walking points, the two roads)."""

    polylines: list[_Polyline]
    ids: list[int]
    routes: list[np.ndarray]  # dense driving paths (K, 2) for vehicles
    bike_routes: list[np.ndarray]
    walk_points: np.ndarray  # (W, 2) sidewalk / crosswalk points for pedestrians
    roads: list[_Road]


def _across(road: _Road, i0: int, i1: int) -> np.ndarray:
    """A closed polygon spanning the road between centre samples ``i0`` and ``i1``
    (crosswalks, speed bumps): five points, the first repeated last."""
    e = road.edge
    left0, left1 = road.center[i0] + e * road.normal[i0], road.center[i1] + e * road.normal[i1]
    right0, right1 = road.center[i0] - e * road.normal[i0], road.center[i1] - e * road.normal[i1]
    return np.array([left0, left1, right1, right0, left0])


def _road_polylines(road: _Road, r: int, rng: np.random.Generator) -> list[_Polyline]:
    out: list[_Polyline] = []
    lo, hi, inner = float(road.s[0]), float(road.s[-1]), road.inner
    for direction in (1, -1):  # +1 drives toward +s on the right side (-normal)
        for j in range(road.lanes):
            offset = -direction * (j + 0.5) * LANE_WIDTH
            parts = (("approach", lo, -inner), ("interior", -inner, inner), ("exit", inner, hi))
            if direction < 0:
                parts = (("approach", inner, hi), ("interior", -inner, inner), ("exit", lo, -inner))
            for kind, s0, s1 in parts:
                pts = road.line(offset, s0, s1)
                if direction < 0:
                    pts = pts[::-1]
                out.append(_Polyline(LANE_SURFACE, pts, kind, r, direction, j))
        if road.bike:
            offset = -direction * (road.lanes * LANE_WIDTH + 0.9)
            for s0, s1 in ((lo, -inner), (inner, hi)):
                pts = road.line(offset, s0, s1)
                out.append(_Polyline(LANE_BIKE, pts if direction > 0 else pts[::-1]))
    # Road lines and edges, interrupted by the intersection.
    median = rng.random() < 0.25
    center_type = MEDIAN if median else int(rng.choice(YELLOW_LINES))
    line_type = int(rng.choice([BROKEN_WHITE, BROKEN_WHITE, SOLID_WHITE]))
    lines = [(0.0, center_type)]
    for j in range(1, road.lanes):
        lines += [(j * LANE_WIDTH, line_type), (-j * LANE_WIDTH, line_type)]
    lines += [(road.edge, ROAD_EDGE), (-road.edge, ROAD_EDGE)]
    for offset, ptype in lines:
        for s0, s1 in ((lo, -inner - 4.0), (inner + 4.0, hi)):
            out.append(_Polyline(ptype, road.line(offset, s0, s1)))
    # Crosswalks just outside the intersection box on both arms.
    for sign in (1, -1):
        s0 = sign * (inner + 0.5)
        s1 = sign * (inner + 4.0)
        i0 = int(np.argmin(np.abs(road.s - s0)))
        i1 = int(np.argmin(np.abs(road.s - s1)))
        corners = _across(road, i0, i1)
        out.append(_Polyline(CROSSWALK, corners))
    return out


def _turns(roads: list[_Road], lanes: list[_Polyline]) -> list[_Polyline]:
    """Right turns from outermost and left turns from innermost approach lanes."""
    out: list[_Polyline] = []
    approaches = [p for p in lanes if p.kind == "approach"]
    exits = [p for p in lanes if p.kind == "exit"]
    for a in approaches:
        p0 = a.points[-1]
        t0 = tangents(a.points[-3:])[-1]
        for e in exits:
            if e.road == a.road:
                continue
            p3 = e.points[0]
            t3 = tangents(e.points[:3])[0]
            cross = t0[0] * t3[1] - t0[1] * t3[0]
            if np.dot(p3 - p0, t0) <= 0:
                continue
            right = cross < -0.5 and a.lane == 0 and e.lane == 0
            left = (
                cross > 0.5
                and a.lane == roads[a.road].lanes - 1
                and e.lane == roads[e.road].lanes - 1
            )
            if right or left:
                out.append(_Polyline(LANE_SURFACE, _bezier(p0, t0, p3, t3), "turn", a.road))
    return out


def make_map(rng: np.random.Generator, origin: np.ndarray) -> SyntheticMap:
    """A crossing of two curved roads at ``origin``, with random lanes, lines, crosswalks,
    maybe a stop sign and a speed bump (see the module docstring)."""
    heading = rng.uniform(-np.pi, np.pi)
    roads = [
        _make_road(rng, origin, heading),
        _make_road(rng, origin, heading + np.pi / 2 + rng.uniform(-0.25, 0.25)),
    ]
    roads[0].inner = roads[1].edge + 1.5
    roads[1].inner = roads[0].edge + 1.5
    polylines: list[_Polyline] = []
    for r, road in enumerate(roads):
        polylines += _road_polylines(road, r, rng)
    lanes = [p for p in polylines if p.kind]
    polylines += _turns(roads, lanes)
    if rng.random() < 0.5:  # a stop sign at a road-edge corner of one arm
        road = roads[int(rng.integers(2))]
        i = int(np.argmin(np.abs(road.s + road.inner + 6.0)))
        polylines.append(
            _Polyline(
                STOP_SIGN, road.center[i : i + 1] - (road.edge + 1.0) * road.normal[i : i + 1]
            )
        )
    if rng.random() < 0.3:  # a speed bump across one road
        road = roads[int(rng.integers(2))]
        i0 = int(np.argmin(np.abs(road.s - (road.inner + 30.0))))
        i1 = i0 + 2
        corners = _across(road, i0, i1)
        polylines.append(_Polyline(SPEED_BUMP, corners))

    # Sample every 0.5 m; ids unique and unrelated to the storage order.
    for p in polylines:
        if p.points.shape[0] > 1:
            p.points = _resample(p.points)
    first_id = int(rng.integers(1, 300))
    ids = (first_id + rng.permutation(len(polylines)) * int(rng.integers(1, 4))).tolist()

    # Driving routes: through lanes across the whole road, and turns with their lanes.
    routes: list[np.ndarray] = []
    bike_routes: list[np.ndarray] = []
    for road in roads:
        for direction in (1, -1):
            for j in range(road.lanes):
                pts = road.line(-direction * (j + 0.5) * LANE_WIDTH, road.s[0], road.s[-1])
                routes.append(pts if direction > 0 else pts[::-1])
            if road.bike:
                pts = road.line(-direction * (road.lanes * LANE_WIDTH + 0.9), road.s[0], road.s[-1])
                bike_routes.append(pts if direction > 0 else pts[::-1])
    for t in (p for p in polylines if p.kind == "turn"):
        start = next(
            (
                a
                for a in polylines
                if a.kind == "approach" and np.allclose(a.points[-1], t.points[0])
            ),
            None,
        )
        end = next(
            (e for e in polylines if e.kind == "exit" and np.allclose(e.points[0], t.points[-1])),
            None,
        )
        if start is not None and end is not None:
            routes.append(np.concatenate([start.points, t.points[1:], end.points[1:]]))
    if not bike_routes:
        bike_routes = routes[:]
    walk = [p.points for p in polylines if p.type == CROSSWALK]
    for road in roads:
        for side in (1, -1):
            walk.append(road.line(side * (road.edge + 2.0), road.s[0], road.s[-1])[::8])
    return SyntheticMap(polylines, ids, routes, bike_routes, np.concatenate(walk), roads)


def roadgraph_features(
    world: SyntheticMap | None, capacity: int, ground: np.ndarray
) -> dict[str, np.ndarray]:
    """The ``roadgraph_samples/*`` features of ``world`` (None: all padding), ``capacity``
    samples, heights from the ground plane ``ground`` (z0, dz/dx, dz/dy)."""
    xyz = np.full((capacity, 3), -1.0, np.float32)
    direction = np.full((capacity, 3), -1.0, np.float32)
    rtype = np.full((capacity, 1), -1, np.int64)
    rid = np.full((capacity, 1), -1, np.int64)
    valid = np.zeros((capacity, 1), np.int64)
    if world is not None:
        blocks_xyz, blocks_dir, blocks_type, blocks_id = [], [], [], []
        for p, pid in zip(world.polylines, world.ids, strict=True):
            pts = p.points
            z = ground[0] + ground[1] * pts[:, 0] + ground[2] * pts[:, 1]
            p3 = np.column_stack([pts, z])
            d = np.zeros_like(p3)
            if pts.shape[0] > 1:
                step = np.diff(p3, axis=0)
                d[:-1] = step / np.maximum(np.linalg.norm(step, axis=1, keepdims=True), 1e-9)
            blocks_xyz.append(p3)
            blocks_dir.append(d)
            blocks_type.append(np.full(pts.shape[0], p.type))
            blocks_id.append(np.full(pts.shape[0], pid))
        all_xyz = np.concatenate(blocks_xyz)[:capacity]
        n = all_xyz.shape[0]
        xyz[:n] = all_xyz
        direction[:n] = np.concatenate(blocks_dir)[:capacity]
        rtype[:n, 0] = np.concatenate(blocks_type)[:capacity]
        rid[:n, 0] = np.concatenate(blocks_id)[:capacity]
        valid[:n] = 1
    return {
        "roadgraph_samples/xyz": xyz,
        "roadgraph_samples/dir": direction,
        "roadgraph_samples/type": rtype,
        "roadgraph_samples/id": rid,
        "roadgraph_samples/valid": valid,
    }
