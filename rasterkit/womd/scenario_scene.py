"""The parts of a scene made from a decoded Scenario record: agent slots and their
states, roadgraph samples, traffic-light slots, each as Waymo's converter makes the
tf.Example features. The rules: docs/womd-input.md, "Scenario records".
"""

from __future__ import annotations

import math

import numpy as np

from rasterkit.scene import CURRENT, N_STEPS, Agents, Roadgraph, TrafficLights
from rasterkit.womd.scenario_conversion import ScenarioConversion
from rasterkit.womd.scenario_decode import DecodedScenario, decoder, map_loops, track_loops
from rasterkit.womd.scenario_errors import FieldValueError

__all__ = ["agents", "roadgraph", "traffic_lights"]


def _modeled(
    d: DecodedScenario,
    cur_valid: np.ndarray,
    conv: ScenarioConversion,
    source: str | None,
    index: int | None,
) -> list[int]:
    """GetModeledAgents: listed tracks valid at the current step, at most 8, by id."""
    n_tracks = d.tracks.shape[0]
    modeled: list[int] = []
    for r, track in enumerate(d.ttp[:, 0].tolist()):
        if not 0 <= track < n_tracks:
            raise FieldValueError(
                f"tracks_to_predict[{r}].track_index is {track}, not one of the {n_tracks} tracks",
                source,
                index,
                feature=f"tracks_to_predict[{r}].track_index",
            )
        if cur_valid[track] and track not in modeled and len(modeled) < conv.max_num_modeled_agents:
            modeled.append(track)
    ids = d.tracks[:, 0]
    return sorted(modeled, key=lambda t: ids[t])


def agents(
    d: DecodedScenario, conv: ScenarioConversion, source: str | None, index: int | None
) -> Agents:
    """AddSdcAndAgentsStateFeatures: the agent slots and their states."""
    w, loops = decoder(), track_loops()
    n_tracks = d.tracks.shape[0]
    ids = d.tracks[:, loops.T_ID]
    types = d.tracks[:, loops.T_TYPE]
    sdc = d.count(w.M_SDC)
    if not 0 <= sdc < n_tracks:
        raise FieldValueError(
            f"sdc_track_index is {sdc}, not one of the {n_tracks} tracks",
            source,
            index,
            feature="sdc_track_index",
        )

    # The slots: modeled agents, then context agents by distance to the SDC...
    cur_valid = d.tracks[:, loops.T_CURRENT_VALID] > 0
    modeled = _modeled(d, cur_valid, conv, source, index)
    n_slots = conv.max_num_agents
    slots = np.empty(n_slots, np.int64)
    bad = loops.choose_slots(d.tracks, d.tcur, np.array(modeled, np.int64), sdc, slots)
    if bad >= 0:
        cur = d.tcur[bad].view(np.float64)
        c = 0 if not np.isfinite(np.float32(cur[0])) else 1
        field = f"tracks[{bad}].states[{CURRENT}].{_STATE_FIELDS[c]}"
        raise FieldValueError(
            f"non-finite value {cur[c]} in {field} (a valid state)", source, index, feature=field
        )

    # ... and their states (padding slots and TYPE_UNSET tracks: all invalid, -1).
    shape = (n_slots, N_STEPS)
    xy, velocity = np.empty((*shape, 2), np.float32), np.empty((*shape, 2), np.float32)
    length, width, heading = (np.empty(shape, np.float32) for _ in range(3))
    valid = np.empty(shape, bool)
    bad_at = loops.fill_slots(
        d.buf, d.tracks, slots, xy, valid, length, width, heading, velocity, d.b64, d.b32
    )
    if bad_at >= 0:
        slot, step, c = bad_at // 1000, bad_at % 1000 // 10, bad_at % 10
        field = f"tracks[{int(slots[slot])}].states[{step}].{_STATE_FIELDS[c]}"
        value = (xy[slot, step, c] if c < 2 else velocity[slot, step, c - 5] if c > 4
                 else (length, width, heading)[c - 2][slot, step])  # fmt: skip
        raise FieldValueError(
            f"non-finite value {value} in {field} (a valid state)", source, index, feature=field
        )
    used = slots >= 0
    rows = np.where(used, slots, 0)
    slot_ids = _float32_ids(ids, rows, used, source, index)
    interest = np.zeros(n_tracks, bool)
    for object_id in d.ooi.tolist():
        match = np.flatnonzero(ids == object_id)
        if match.size:
            interest[match[0]] = True
    return Agents(
        xy=xy,
        valid=valid,
        length=length,
        width=width,
        heading=heading,
        velocity=velocity,
        id=np.where(used, slot_ids, np.float32(-1)).astype(np.int64),
        type=np.where(used, types[rows], -1).astype(np.int64),
        tracks_to_predict=used & (np.arange(n_slots) < len(modeled)),
        objects_of_interest=used & interest[rows],
        is_sdc=used & (rows == sdc),
    )


def _float32_ids(
    ids: np.ndarray, rows: np.ndarray, used: np.ndarray, source: str | None, index: int | None
) -> np.ndarray:
    """The track ids of the slots as float32 (the precision of ``state/id``, as in
    Waymo's converter); :class:`FieldValueError` for an id that float32 does not hold
    exactly (some beyond 2**24 in magnitude, e.g. 2**24 + 1), which the cast would change."""
    slot_ids = ids[rows].astype(np.float32)
    changed = used & (slot_ids.astype(np.int64) != ids[rows])
    if changed.any():
        track = int(rows[np.flatnonzero(changed)[0]])
        field = f"tracks[{track}].id"
        raise FieldValueError(
            f"track id {int(ids[track])} in {field} is not exactly a float32 (the precision "
            f"of the scene's state/id): the cast would make it {int(np.float32(ids[track]))}",
            source,
            index,
            feature=field,
        )
    return slot_ids


def traffic_lights(
    d: DecodedScenario, conv: ScenarioConversion, source: str | None, index: int | None
) -> TrafficLights:
    """AddTrafficLightStateFeatures: the first lane states of each step."""
    n_slots = conv.max_traffic_lights
    state = np.full((N_STEPS, n_slots), -1, np.int64)
    lane = np.full((N_STEPS, n_slots), -1, np.int64)
    valid = np.zeros((N_STEPS, n_slots), bool)
    xy = np.full((N_STEPS, n_slots, 2), -1.0, np.float32)
    if d.lints.shape[0]:
        stop = d.lbits.view(np.float64)
        bad = map_loops().fill_traffic_lights(d.dms, d.lints, stop, state, lane, valid, xy)
        if bad >= 0:
            step, slot, c = bad // 1000, bad % 1000 // 10, bad % 10
            field = f"dynamic_map_states[{step}].lane_states[{slot}].stop_point." + "xy"[c]
            raise FieldValueError(
                f"non-finite value {stop[d.dms[step, 0] + slot, c]} in {field}",
                source,
                index,
                feature=field,
            )
    return TrafficLights(state=state, lane_id=lane, valid=valid, xy=xy)


_STATE_FIELDS = ("center_x", "center_y", "length", "width", "heading", "velocity_x", "velocity_y")

_IS_POLYGON = np.isin(np.arange(11), (8, 9, 10))  # crosswalk, speed bump, driveway
# GetFeaturePriorityList: lanes, road lines, stop signs, crosswalks, speed bumps,
# road edges; then every other kind (driveways) in map order; features without
# data last (they give no sample).
_NO_DATA = 7
_PRIORITY_RANK = np.full(11, 6, np.int64)
_PRIORITY_RANK[[3, 4, 7, 8, 9, 5]] = np.arange(6)
_PRIORITY_RANK[0] = _NO_DATA
_KIND_NAMES = {
    3: ("lane", "polyline"),
    4: ("road_line", "polyline"),
    5: ("road_edge", "polyline"),
    7: ("stop_sign", "position"),
    8: ("crosswalk", "polygon"),
    9: ("speed_bump", "polygon"),
    10: ("driveway", "polygon"),
}


def roadgraph(
    d: DecodedScenario, conv: ScenarioConversion, source: str | None, index: int | None
) -> Roadgraph:
    """AddRoadGraphSamples: the samples of the map features in conversion order,
    within the budget, grouped by id."""
    feats = d.feats
    if conv.prioritize_types:  # GetFeaturePriorityList, then the rest in map order
        rank = _PRIORITY_RANK[feats[:, 1]]
        order = np.argsort(rank, kind="stable")[: int(np.count_nonzero(rank < _NO_DATA))]
    else:
        order = np.flatnonzero(feats[:, 1])
    if order.size == 0:
        return Roadgraph.empty()
    points = d.pbits.view(np.float64)
    kinds = feats[order, 1]
    first = feats[order, 3]
    polygon = _IS_POLYGON[kinds]
    if conv.polygon_sample_spacing > 0 and not np.isfinite(points).all():
        _check_polygon_vertices(d, order[polygon], source, index)
    if conv.polyline_sample_spacing is None:
        spacing = 0.0  # every source point
    elif conv.polyline_sample_spacing <= 0:
        spacing = conv.source_polyline_spacing
    else:
        spacing = conv.polyline_sample_spacing
    xy, n_samples, bad = map_loops().sample_roadgraph(
        points, first, feats[order, 4] - first, polygon, conv.source_polyline_spacing,
        spacing, conv.polygon_sample_spacing, conv.max_roadgraph_samples,
    )  # fmt: skip
    if bad >= 0:
        _raise_bad_point(d, int(order[bad]), source, index)
    if xy.shape[0] == 0:
        return Roadgraph.empty()
    xy, offsets, ids, types = map_loops().group_roadgraph(xy, n_samples, feats, order)
    return Roadgraph(xy=xy, offsets=offsets, ids=ids, types=types)


def _feature_field(d: DecodedScenario, f: int) -> tuple[str, str]:
    name, points = _KIND_NAMES[int(d.feats[f, 1])]
    return f"map_features[{f}].{name}", points


def _raise_bad_point(d: DecodedScenario, f: int, source: str | None, index: int | None) -> None:
    """The first non-finite x/y of map feature ``f`` (a sample of it is not finite)."""
    prefix, points = _feature_field(d, f)
    xyz = d.pbits[d.feats[f, 3] : d.feats[f, 4]].view(np.float64)
    bad = np.argwhere(~np.isfinite(xyz[:, :2].astype(np.float32)))
    if bad.size:
        k, c = (int(v) for v in bad[0])
        field = f"{prefix}.{points}" + ("" if points == "position" else f"[{k}]") + "." + "xy"[c]
        value = xyz[k, c]
    else:  # finite points whose interpolation overflows
        field, value = f"{prefix}.{points}", math.inf
    raise FieldValueError(
        f"non-finite value {value} in {field} (feature id {int(d.feats[f, 0])}): a roadgraph "
        "sample of it is not finite",
        source,
        index,
        feature=field,
    )


def _check_polygon_vertices(
    d: DecodedScenario, polygons: np.ndarray, source: str | None, index: int | None
) -> None:
    """Polygon sides are sampled by their 3D length: every vertex coordinate must be
    finite (the converter's behaviour is undefined otherwise)."""
    for f in polygons.tolist():
        xyz = d.pbits[d.feats[f, 3] : d.feats[f, 4]].view(np.float64)
        if not np.isfinite(xyz).all():
            k, c = (int(v) for v in np.argwhere(~np.isfinite(xyz))[0])
            prefix, points = _feature_field(d, f)
            field = f"{prefix}.{points}[{k}]." + "xyz"[c]
            raise FieldValueError(
                f"non-finite value {xyz[k, c]} in {field} (feature id {int(d.feats[f, 0])})",
                source,
                index,
                feature=field,
            )
