"""The compiled map loops of the Scenario reader: roadgraph samples as Waymo's
converter makes them, their grouping into tf.Example polylines, the signal slots.

Private to :mod:`rasterkit.womd.scenario`, beside the wire-format decoder
(:mod:`rasterkit.womd._scenario_wire`, whose compile options these share): the
decoder fills the rows of map features, points and lane states, and these loops
turn them into the scene's roadgraph and traffic lights. :func:`sample_roadgraph`
follows scenario_conversion.cc statement by statement; :func:`group_roadgraph`
groups the samples by id as tf.Example records hold them; :func:`fill_traffic_lights`
fills the signal slots step by step.
"""

from __future__ import annotations

import numpy as np

from rasterkit.jit import jit, leaf


@leaf
def _add_sample(xy, owner, last, num, x, y, z, feature):  # type: ignore[no-untyped-def]
    """Store sample ``num`` (x/y as float32, as the tf.Example holds them; the double
    point in ``last``, which the next one is compared with)."""
    xy[num, 0] = np.float32(x)
    xy[num, 1] = np.float32(y)
    owner[num] = feature
    last[0] = x
    last[1] = y
    last[2] = z
    return num + 1


@leaf
def _interpolate(points, b, c, alpha, cubic):  # type: ignore[no-untyped-def]
    """Coordinate ``c`` at ``alpha`` past point ``b``: InterpolatePoint (linear), or
    InterpolateCubicSpline (Catmull-Rom over points b-1..b+2), in Waymo's order of
    operations."""
    p1, p2 = points[b, c], points[b + 1, c]
    if not cubic:
        return p1 + alpha * (p2 - p1)
    p0, p3 = points[b - 1, c], points[b + 2, c]
    ca = 0.5 * (-p0 + 3.0 * p1 - 3.0 * p2 + p3)
    cb = 0.5 * (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3)
    cc = 0.5 * (-p0 + p2)
    return p1 + alpha * (cc + alpha * (cb + alpha * ca))


@jit
def sample_roadgraph(points, first, count, polygon, source, spacing, polygon_spacing, budget):  # type: ignore[no-untyped-def]
    """The roadgraph samples of map features in conversion order (feature k: points
    ``first[k]`` to ``first[k] + count[k]``, a polygon where ``polygon[k]``), as
    scenario_conversion.cc's AddInterpolatedRoadGraphSamples and AddPolygonSamples
    make them, statement by statement, under the global ``budget``. ``spacing`` <= 0:
    every source point as is (the v1.0/v1.1 converter); else polylines re-sampled
    every ``spacing`` metres from the ``source`` spacing. ``polygon_spacing`` <= 0:
    polygon vertices only. Returns (xy (n, 2) float32, the number of samples of each
    feature, the first feature with a sample whose x or y is not finite, or -1)."""
    xy = np.empty((budget, 2), np.float32)
    owner = np.empty(budget, np.int64)
    counts = np.zeros(first.shape[0], np.int64)
    last = np.empty(3, np.float64)
    num = 0
    for k in range(first.shape[0]):
        if num >= budget:
            break
        f0 = first[k]
        n = count[k]
        if n == 0:
            continue
        if polygon[k]:  # AddPolygonSamples
            for i in range(n):  # sides i -> i + 1, the last one back to the first vertex
                if num >= budget:
                    break
                a = f0 + i
                if polygon_spacing <= 0:
                    num = _add_sample(xy, owner, last, num, points[a, 0], points[a, 1], 0.0, k)
                    continue
                j = f0 + (i + 1 if i + 1 < n else 0)
                rx = points[j, 0] - points[a, 0]
                ry = points[j, 1] - points[a, 1]
                rz = points[j, 2] - points[a, 2]
                length = np.sqrt(rx * rx + ry * ry + rz * rz)
                n_samples = max(int(1 + length / polygon_spacing), 2)
                for s in range(n_samples - 1):
                    if num >= budget:
                        break
                    x = points[a, 0] + rx * s / (n_samples - 1)
                    y = points[a, 1] + ry * s / (n_samples - 1)
                    num = _add_sample(xy, owner, last, num, x, y, 0.0, k)
            if num < budget:
                num = _add_sample(xy, owner, last, num, points[f0, 0], points[f0, 1], 0.0, k)
            continue
        if spacing <= 0:  # every source point
            for i in range(min(n, budget - num)):
                a = f0 + i
                num = _add_sample(xy, owner, last, num, points[a, 0], points[a, 1], 0.0, k)
            continue
        # AddInterpolatedRoadGraphSamples
        start = num
        index = 0
        while num < budget:
            distance = index * spacing
            left = int(distance / source)
            if left >= n - 1:
                break
            alpha = (distance - left * source) / source
            b = f0 + left
            cubic = 1 <= left <= n - 3
            px = _interpolate(points, b, 0, alpha, cubic)
            py = _interpolate(points, b, 1, alpha, cubic)
            pz = _interpolate(points, b, 2, alpha, cubic)
            num = _add_sample(xy, owner, last, num, px, py, pz, k)
            index += 1
        if num < budget:  # the last point, unless within 1 cm of the last sample
            e = f0 + n - 1
            add = num == start
            if not add:
                dx = points[e, 0] - last[0]
                dy = points[e, 1] - last[1]
                dz = points[e, 2] - last[2]
                add = dx * dx + dy * dy + dz * dz > 0.01 * 0.01
            if add:
                num = _add_sample(xy, owner, last, num, points[e, 0], points[e, 1], points[e, 2], k)
    bad = -1
    for i in range(num):
        counts[owner[i]] += 1
        if bad < 0 and not (np.isfinite(xy[i, 0]) and np.isfinite(xy[i, 1])):
            bad = owner[i]
    return xy[:num].copy(), counts, bad


@jit
def fill_traffic_lights(dms, lints, stop, state, lane, valid, xy):  # type: ignore[no-untyped-def]
    """Step t, slot k: lane state k of ``dynamic_map_states[t]`` (AddTrafficLightState
    Features), for the steps and slots of ``state`` (pre-filled with -1/False).
    ``stop`` holds the stop points' x/y as float64. Returns ``t * 1000 + k * 10 + c``
    of the first non-finite stop point coordinate c, or -1."""
    n_steps, n_slots = state.shape
    bad = -1
    for t in range(min(dms.shape[0], n_steps)):
        for k in range(min(dms[t, 1] - dms[t, 0], n_slots)):
            i = dms[t, 0] + k
            lane[t, k] = lints[i, 0]
            state[t, k] = lints[i, 1]
            valid[t, k] = True
            for c in range(2):
                xy[t, k, c] = np.float32(stop[i, c])
                if bad < 0 and not np.isfinite(xy[t, k, c]):
                    bad = t * 1000 + k * 10 + c
    return bad


#: Roadgraph type of each MapFeature kind (GetMapFeatureType), the lane, road line
#: and road edge types added: base code by oneof field number, and whether it adds.
_TYPE_BASE = np.array([-1, -1, -1, 0, 5, 14, -1, 17, 18, 19, 20], np.int64)
_ADDS_SUBTYPE = np.array([0, 0, 0, 1, 1, 1, 0, 0, 0, 0, 0], np.bool_)


@jit
def group_roadgraph(xy, counts, feats, order):  # type: ignore[no-untyped-def]
    """Group samples as for tf.Example records: a stable sort by id (the samples of
    one feature, ``counts[k]`` of feature ``order[k]``, are contiguous, so the
    features are sorted), one polyline per id, typed by its first sample. Returns
    (xy, offsets, ids, types)."""
    n = order.shape[0]
    present = np.empty(n, np.int64)
    start = np.empty(n, np.int64)
    m = 0
    row = 0
    for k in range(n):
        if counts[k] > 0:
            present[m] = k
            start[m] = row
            m += 1
        row += counts[k]
    ids = np.empty(m, np.int64)
    for i in range(m):
        ids[i] = feats[order[present[i]], 0]
    by_id = np.argsort(ids, kind="mergesort")
    out = np.empty_like(xy)
    n_lines = 0
    line_ids = np.empty(m, np.int64)
    line_types = np.empty(m, np.int64)
    offsets = np.zeros(m + 1, np.int64)
    row = 0
    for i in by_id:
        f = order[present[i]]
        if n_lines == 0 or ids[i] != line_ids[n_lines - 1]:
            kind = feats[f, 1]
            sub = feats[f, 2] if feats[f, 2] > 0 else 0
            line_ids[n_lines] = ids[i]
            line_types[n_lines] = _TYPE_BASE[kind] + (sub if _ADDS_SUBTYPE[kind] else 0)
            n_lines += 1
        for r in range(start[i], start[i] + counts[present[i]]):
            out[row, 0] = xy[r, 0]
            out[row, 1] = xy[r, 1]
            row += 1
        offsets[n_lines] = row
    return (
        out,
        offsets[: n_lines + 1].copy(),
        line_ids[:n_lines].copy(),
        line_types[:n_lines].copy(),
    )
