"""Synthetic WOMD Scenario shards: the scenes of the synthetic tf.Example writer, as
``waymo.open_dataset.Scenario`` protos.

:func:`encode_scenario` writes a scene of :func:`~rasterkit.womd.synthetic.make_features`
as a Scenario (the inverse of Waymo's conversion for what the scene model holds),
:func:`converted_features` is the tf.Example the Scenario reads back as, and
:func:`write_scenario_shard` writes the very scenes
:func:`~rasterkit.womd.synthetic.write_shard` writes, as Scenarios. Specification:
docs/womd-input.md, "Synthetic shards".
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping

import numpy as np

from rasterkit.womd.features import SEGMENTS
from rasterkit.womd.scenario_pb import MapFeature, Scenario
from rasterkit.womd.synthetic import make_features, write_synthetic_shard

__all__ = ["converted_features", "encode_scenario", "make_scenario", "write_scenario_shard"]

CURRENT = 10
N_MODELED = 8

# Roadgraph type -> (MapFeature oneof member, offset of its own type code).
_POLYLINE_KINDS = {
    **{t: ("lane", 0) for t in range(0, 4)},
    **{t: ("road_line", 5) for t in range(5, 14)},
    **{t: ("road_edge", 14) for t in range(14, 17)},
}
_POLYGON_KINDS = {18: "crosswalk", 19: "speed_bump", 20: "driveway"}
STOP_SIGN = 17


def _steps(features: Mapping[str, np.ndarray], prefix: str, name: str, axis: int) -> np.ndarray:
    """A per-step feature over all 91 steps (past, current, future joined)."""
    parts = [np.asarray(features[f"{prefix}/{segment}/{name}"]) for segment, _ in SEGMENTS]
    return np.concatenate(parts, axis=axis)


def _agent_steps(features: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    names = ("x", "y", "z", "length", "width", "height", "bbox_yaw", "velocity_x", "velocity_y")
    out = {name: _steps(features, "state", name, 1) for name in names}
    out["valid"] = _steps(features, "state", "valid", 1) > 0
    return out


def encode_scenario(features: Mapping[str, np.ndarray]) -> bytes:
    """Serialize a scene given in the tf.Example layout (as from
    :func:`~rasterkit.womd.synthetic.make_features`) as a Scenario proto (see the
    module for the mapping). Raises ``ValueError`` for a roadgraph type that has no
    map feature (4, or outside 0..20) or a scene without exactly one SDC."""
    scenario = Scenario(current_time_index=CURRENT)
    sid = np.asarray(features["scenario/id"]).reshape(-1)[0]
    scenario.scenario_id = sid.decode() if isinstance(sid, bytes) else str(sid)
    ts = _steps(features, "traffic_light_state", "timestamp_micros", 0).reshape(-1)
    scenario.timestamps_seconds.extend((ts / 1e6).tolist())

    # Agents: one track per slot with an id, in slot order.
    steps = _agent_steps(features)
    ids = np.asarray(features["state/id"]).reshape(-1)
    types = np.asarray(features["state/type"]).reshape(-1)
    slots = np.flatnonzero(ids >= 0)
    sdc = np.flatnonzero(np.asarray(features["state/is_sdc"]).reshape(-1)[slots] > 0)
    if sdc.size != 1:
        raise ValueError(f"a scene needs exactly one SDC, got {sdc.size}")
    scenario.sdc_track_index = int(sdc[0])
    difficulty = np.asarray(features.get("state/difficulty_level", np.zeros(ids.size)))
    ttp = np.asarray(features["state/tracks_to_predict"]).reshape(-1)
    interest = np.asarray(features["state/objects_of_interest"]).reshape(-1)
    for i, a in enumerate(slots.tolist()):
        track = scenario.tracks.add(id=int(ids[a]), object_type=int(types[a]))
        valid = steps["valid"][a]
        columns = {name: steps[name][a].astype(np.float64).tolist() for name in steps}
        for t in range(valid.size):
            if not valid[t]:
                track.states.add(valid=False)
                continue
            track.states.add(
                center_x=columns["x"][t],
                center_y=columns["y"][t],
                center_z=columns["z"][t],
                length=columns["length"][t],
                width=columns["width"][t],
                height=columns["height"][t],
                heading=columns["bbox_yaw"][t],
                velocity_x=columns["velocity_x"][t],
                velocity_y=columns["velocity_y"][t],
                valid=True,
            )
        if ttp[a] > 0:
            level = int(np.clip(difficulty.reshape(-1)[a], 0, 2))
            scenario.tracks_to_predict.add(track_index=i, difficulty=level)
        if interest[a] > 0:
            scenario.objects_of_interest.append(int(ids[a]))

    # Roadgraph: one map feature per run of valid samples with one id.
    for feature in _map_features(features):
        scenario.map_features.append(feature)

    # Traffic lights: each step's valid slots, in slot order.
    state = _steps(features, "traffic_light_state", "state", 0)
    lane = _steps(features, "traffic_light_state", "id", 0)
    tl_valid = _steps(features, "traffic_light_state", "valid", 0) > 0
    xyz = [_steps(features, "traffic_light_state", c, 0).astype(np.float64) for c in "xyz"]
    for t in range(tl_valid.shape[0]):
        step = scenario.dynamic_map_states.add()
        for k in np.flatnonzero(tl_valid[t]).tolist():
            lane_state = step.lane_states.add(lane=int(lane[t, k]), state=int(state[t, k]))
            point = lane_state.stop_point
            point.x, point.y, point.z = (float(c[t, k]) for c in xyz)
    return scenario.SerializeToString()


def _map_features(features: Mapping[str, np.ndarray]) -> list:  # type: ignore[type-arg]
    valid = np.asarray(features["roadgraph_samples/valid"]).reshape(-1) > 0
    xyz = np.asarray(features["roadgraph_samples/xyz"]).reshape(-1, 3)[valid].astype(np.float64)
    ids = np.asarray(features["roadgraph_samples/id"]).reshape(-1)[valid]
    types = np.asarray(features["roadgraph_samples/type"]).reshape(-1)[valid]
    if ids.size == 0:
        return []
    starts = np.flatnonzero(np.concatenate(([True], ids[1:] != ids[:-1])))
    ends = np.append(starts[1:], ids.size)
    out = []
    for start, end in zip(starts.tolist(), ends.tolist()):
        rtype = int(types[start])
        points = xyz[start:end]
        feature = MapFeature(id=int(ids[start]))
        if rtype in _POLYLINE_KINDS:
            kind, offset = _POLYLINE_KINDS[rtype]
            message = getattr(feature, kind)
            message.type = rtype - offset
            polyline = message.polyline
        elif rtype in _POLYGON_KINDS:
            if points.shape[0] > 1 and np.array_equal(points[0], points[-1]):
                points = points[:-1]  # the conversion closes the ring again
            polyline = getattr(feature, _POLYGON_KINDS[rtype]).polygon
        elif rtype == STOP_SIGN:
            position = feature.stop_sign.position
            position.x, position.y, position.z = points[0].tolist()
            out.append(feature)
            continue
        else:
            raise ValueError(f"roadgraph type {rtype} (id {int(ids[start])}) has no map feature")
        for x, y, z in points.tolist():
            polyline.add(x=x, y=y, z=z)
        out.append(feature)
    return out


def converted_features(features: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The same scene laid out as Waymo's converter lays out a Scenario's tf.Example.

    Agent slots: the tracks to predict that are valid at the current step (at most
    8) by id, then the other agents valid at the current step by distance to the
    SDC there, then the rest by number of valid states, most first (ties in slot
    order), then padding; ``tracks_to_predict`` is set for the first group only.
    Traffic lights: each step's valid slots first, in slot order. Everything else is
    unchanged. A WOMD tf.Example is already laid out so (the real record's is).
    """
    out = {name: np.array(values, copy=True) for name, values in features.items()}
    ids = np.asarray(features["state/id"]).reshape(-1)
    valid = _steps(features, "state", "valid", 1) > 0
    ttp = np.asarray(features["state/tracks_to_predict"]).reshape(-1) > 0
    used = [a for a in range(ids.size) if ids[a] >= 0]
    modeled = [a for a in used if ttp[a] and valid[a, CURRENT]][:N_MODELED]
    modeled.sort(key=lambda a: ids[a])
    x = _steps(features, "state", "x", 1)[:, CURRENT].astype(np.float64)
    y = _steps(features, "state", "y", 1)[:, CURRENT].astype(np.float64)
    sdc = int(np.flatnonzero(np.asarray(features["state/is_sdc"]).reshape(-1) > 0)[0])
    counts = valid.sum(axis=1)

    def key(a: int) -> tuple[int, float]:
        if valid[a, CURRENT]:
            return 0, float(np.hypot(x[a] - x[sdc], y[a] - y[sdc]))
        return 1, -float(counts[a])

    context = sorted((a for a in used if a not in modeled), key=key)
    order = np.array(modeled + context + [a for a in range(ids.size) if ids[a] < 0])
    for name, values in out.items():
        if name.startswith("state/"):
            out[name] = values[order]
    flags = np.zeros(ids.size, np.int64)
    flags[: len(modeled)] = 1
    out["state/tracks_to_predict"] = flags

    for segment, _ in SEGMENTS:
        tl_valid = out[f"traffic_light_state/{segment}/valid"] > 0
        rank = np.argsort(~tl_valid, axis=1, kind="stable")
        for name in ("state", "valid", "x", "y", "z", "id"):
            key_name = f"traffic_light_state/{segment}/{name}"
            out[key_name] = np.take_along_axis(out[key_name], rank, axis=1)
    return out


def make_scenario(rng: np.random.Generator | int | None = None, **options: object) -> bytes:
    """One synthetic scenario (:func:`~rasterkit.womd.synthetic.make_features`,
    same ``rng`` and ``options``) as serialized Scenario bytes."""
    return encode_scenario(make_features(rng, **options))  # type: ignore[arg-type]


def write_scenario_shard(
    path: str | os.PathLike[str],
    n_scenarios: int,
    seed: int | np.random.SeedSequence = 0,
    *,
    scenario_ids: Iterable[str] | None = None,
    **options: object,
) -> str:
    """Write a shard of ``n_scenarios`` synthetic Scenario records; returns its path.

    The scenes, ids and order are those :func:`~rasterkit.womd.synthetic.write_shard`
    writes with the same arguments (same random stream), encoded as Scenarios.
    ``options`` go to :func:`~rasterkit.womd.synthetic.make_features`.
    """
    return write_synthetic_shard(path, n_scenarios, seed, make_scenario, scenario_ids, options)
