"""Overlap rate of the WOMD motion metrics: predicted boxes against other agents' GT boxes.

``docs/metrics.md`` §6. :func:`object_overlaps` tells, for each object and prediction step,
whether the box of its most likely mode overlaps the ground-truth box of another agent. The
boxes are first compared as axis-aligned bounding boxes (a conservative prefilter); the
candidate pairs are then intersected exactly (:func:`convex_intersection_area`). Part of
:mod:`motioncnn_model.metrics` (its per-batch statistics call :func:`object_overlaps`).
"""

from __future__ import annotations

import itertools

import numpy as np

from motioncnn_model.metrics_config import MetricsConfig

__all__ = ["box_corners", "convex_intersection_area", "object_overlaps"]

# |area| <= this is zeroed by the op's polygon intersection (P2D 155-177).
_AREA_EPSILON = 1e-10
# Upper bound on the (object, agent, step, other track) pairs tested at once for overlap.
_OVERLAP_PAIR_BUDGET = 1_000_000
# Polygon pairs clipped at once by convex_intersection_area.
_CLIP_CHUNK = 8192

# Box geometry of a predicted agent or a GT track: (x, y, heading, length, width) arrays.
_BoxGeometry = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def box_corners(
    x: np.ndarray, y: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray
) -> np.ndarray:
    """Counter-clockwise corners ``[..., 4, 2]`` of ``Box2d(center, heading, length, width)``."""
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = 0.5 * length, 0.5 * width
    ux, uy = c * hl, s * hl  # half-length along the heading
    vx, vy = -s * hw, c * hw  # half-width to the left
    xs = np.stack([x + ux - vx, x + ux + vx, x - ux + vx, x - ux - vx], axis=-1)
    ys = np.stack([y + uy - vy, y + uy + vy, y - uy + vy, y - uy - vy], axis=-1)
    return np.stack([xs, ys], axis=-1)


def _aabb(
    x: np.ndarray, y: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray
) -> np.ndarray:
    """float32 ``[..., 4]`` (xmin, ymin, xmax, ymax) of a box, padded to stay conservative.

    Only a prefilter: the padding (1e-6 m plus 1e-6 relative) covers the float32 rounding.
    """
    c, s = np.abs(np.cos(heading)), np.abs(np.sin(heading))
    ex = c * (0.5 * length) + s * (0.5 * width)
    ey = s * (0.5 * length) + c * (0.5 * width)
    pad_x = 1e-6 + 1e-6 * (np.abs(x) + ex)
    pad_y = 1e-6 + 1e-6 * (np.abs(y) + ey)
    box = np.stack([x - ex - pad_x, y - ey - pad_y, x + ex + pad_x, y + ey + pad_y], axis=-1)
    return box.astype(np.float32)


def convex_intersection_area(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Intersection area of convex CCW polygons ``p [n, V, 2]`` and ``q [n, W, 2]``, exactly.

    Sutherland-Hodgman clipping of ``p`` by the inner half-plane of each edge of ``q``,
    vectorised over the ``n`` pairs, then the shoelace area. A vertex on the clip line counts
    as inside and an intersection point is only made where the boundary strictly crosses the
    line, so touching polygons give a zero (or rounding-level) area.
    """
    if p.shape[0] > _CLIP_CHUNK:  # chunks that stay in the CPU cache are faster
        return np.concatenate(
            [
                convex_intersection_area(p[i : i + _CLIP_CHUNK], q[i : i + _CLIP_CHUNK])
                for i in range(0, p.shape[0], _CLIP_CHUNK)
            ]
        )
    n = p.shape[0]
    px = p[..., 0].astype(np.float64)
    py = p[..., 1].astype(np.float64)
    count = np.full(n, p.shape[1], dtype=np.int64)
    w_q = q.shape[1]
    for e in range(w_q):
        ax, ay = q[:, e, 0][:, None], q[:, e, 1][:, None]
        ex = q[:, (e + 1) % w_q, 0][:, None] - ax
        ey = q[:, (e + 1) % w_q, 1][:, None] - ay
        slots = px.shape[1]
        slot = np.arange(slots)[None, :]
        live = slot < count[:, None]
        nxt_idx = np.where(slot + 1 < count[:, None], slot + 1, 0)
        nx = np.take_along_axis(px, nxt_idx, axis=1)
        ny = np.take_along_axis(py, nxt_idx, axis=1)
        side = ex * (py - ay) - ey * (px - ax)
        side_nxt = np.take_along_axis(side, nxt_idx, axis=1)
        keep = live & (side >= 0)
        cross = live & (((side > 0) & (side_nxt < 0)) | ((side < 0) & (side_nxt > 0)))
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(cross, side / (side - side_nxt), 0.0)
        cx = px + (nx - px) * frac
        cy = py + (ny - py) * frac
        flags = np.stack([keep, cross], axis=2).reshape(n, 2 * slots)
        count = flags.sum(axis=1)
        width = max(int(count.max()), 1)
        pos = np.cumsum(flags, axis=1) - 1
        flat_rows = np.arange(n)[:, None] * (width + 1)
        target = np.where(flags, flat_rows + pos, flat_rows + width).ravel()
        new_x = np.zeros(n * (width + 1))
        new_y = np.zeros(n * (width + 1))
        new_x[target] = np.stack([px, cx], axis=2).ravel()
        new_y[target] = np.stack([py, cy], axis=2).ravel()
        px = new_x.reshape(n, width + 1)[:, :width]
        py = new_y.reshape(n, width + 1)[:, :width]
    slot = np.arange(px.shape[1])[None, :]
    nxt_idx = np.where(slot + 1 < count[:, None], slot + 1, 0)
    nx = np.take_along_axis(px, nxt_idx, axis=1)
    ny = np.take_along_axis(py, nxt_idx, axis=1)
    return 0.5 * np.where(slot < count[:, None], px * ny - py * nx, 0.0).sum(axis=1)


def _predicted_headings(points: np.ndarray) -> np.ndarray:
    """Box heading at each predicted point ``[..., T, 2]`` from finite differences (MU 246-279).

    First point: angle(p1 - p0); last: angle(p[T-1] - p[T-2]); otherwise the average angle
    ``atan2(sin a1 + sin a2, cos a1 + cos a2)`` of the next and previous displacements.
    """
    d = points[..., 1:, :] - points[..., :-1, :]
    ang = np.arctan2(d[..., 1], d[..., 0])  # angle(p[t+1] - p[t]), t = 0..T-2
    nxt, prv = ang[..., 1:], ang[..., :-1]
    mid = np.arctan2(np.sin(nxt) + np.sin(prv), np.cos(nxt) + np.cos(prv))
    return np.concatenate([ang[..., :1], mid, ang[..., -1:]], axis=-1)


def _overlap_modes(config: MetricsConfig, scores: np.ndarray) -> np.ndarray:
    """``int [G]``: the mode whose box is checked, the max of the normalized scores (float32),
    truncated or zero-padded to ``max_predictions``, first index on ties (MU 287-307)."""
    G, K = scores.shape
    total = np.zeros(G, dtype=np.float32)
    for k in range(K):
        total += scores[:, k]
    with np.errstate(divide="ignore", invalid="ignore"):
        normalized = np.where(
            total[:, None] == 0, np.float32(1.0) / np.float32(K), scores / total[:, None]
        ).astype(np.float32)
    width = config.max_predictions
    if width <= K:
        normalized = normalized[:, :width]
    else:
        normalized = np.concatenate([normalized, np.zeros((G, width - K), np.float32)], axis=1)
    mode = np.argmax(normalized, axis=-1)
    if (mode >= K).any():
        raise ValueError("the op would pick a padded (nonexistent) mode for overlap")
    return mode


def _row_chunks(objects_per_row: np.ndarray, cost_per_object: int) -> list[tuple[int, int]]:
    """Consecutive batch-row ranges ``[r0, r1)`` whose objects test at most
    ``_OVERLAP_PAIR_BUDGET`` (object, agent, step, track) pairs together, unless one row alone
    exceeds it (a row without objects costs as much as one object)."""
    num_rows = len(objects_per_row)
    row_cost = np.maximum(objects_per_row, 1) * cost_per_object
    bounds = [0]
    acc = 0
    for row, cost in enumerate(row_cost.tolist()):
        if acc and acc + cost > _OVERLAP_PAIR_BUDGET:
            bounds.append(row)
            acc = 0
        acc += cost
    bounds.append(num_rows)
    return list(itertools.pairwise(bounds))


def _other_track_boxes(
    ground_truth: np.ndarray, eligible: np.ndarray, track_steps: np.ndarray
) -> tuple[_BoxGeometry, np.ndarray]:
    """GT box geometry ``[R, A, T]`` of some rows' tracks at the prediction steps, and their
    bounding boxes ``[4, R, T, A]`` (NaN where the track is no eligible other agent)."""
    gt_rows = ground_truth[:, :, track_steps].astype(np.float64)  # [R, A, T, 7]
    gt_geom = (
        gt_rows[..., 0],
        gt_rows[..., 1],
        gt_rows[..., 4],
        np.abs(gt_rows[..., 2]),
        np.abs(gt_rows[..., 3]),
    )
    gt_box = _aabb(*gt_geom)  # [R, A, T, 4]
    gt_box[~eligible] = np.nan  # ineligible others never overlap
    gt_box = np.ascontiguousarray(np.moveaxis(gt_box, 3, 0).swapaxes(2, 3))  # [4, R, T, A]
    return gt_geom, gt_box


def _candidate_pairs(pred_box: np.ndarray, gt_box: np.ndarray) -> tuple[np.ndarray, ...]:
    """``(object, agent, step, other track)`` indices whose bounding boxes intersect;
    ``pred_box`` is ``[g, N, T, 4]``, ``gt_box`` the others' boxes per object ``[4, g, T, A]``."""
    q = gt_box[:, :, None]  # [4, g, 1, T, A]
    p = np.moveaxis(pred_box, 3, 0)[..., None]  # [4, g, N, T, 1]
    cand = p[0] <= q[2]  # [g, N, T, A]
    cand &= q[0] <= p[2]
    cand &= p[1] <= q[3]
    cand &= q[1] <= p[3]
    return np.nonzero(cand)


def object_overlaps(
    config: MetricsConfig,
    *,
    predictions: np.ndarray,
    scores: np.ndarray,
    agent_ground_truth: np.ndarray,
    rows: np.ndarray,
    agent_index: np.ndarray,
    agent_mask: np.ndarray,
    ground_truth: np.ndarray,
    ground_truth_valid: np.ndarray,
    is_track: np.ndarray,
    object_id: np.ndarray,
) -> np.ndarray:
    """``bool [G, T]``: whether the max-score mode of each object overlaps at each step (§6).

    Args:
        config: the metrics config.
        predictions: ``[G, K, N, T, 2]`` the objects' predicted positions (all modes).
        scores: ``[G, K]`` their raw mode scores.
        agent_ground_truth: ``[G, N, T, 7]`` the predicted agents' GT states at the
            prediction steps (their length and width size the predicted boxes).
        rows: ``[G]`` the batch row of each object (sorted).
        agent_index: ``[G, N]`` the track index of each predicted agent in its row.
        agent_mask: ``[G, N]`` which agent slots are real.
        ground_truth: ``[B, A, 91, 7]``, ground_truth_valid: ``[B, A, 91]`` all tracks.
        is_track: ``[B, A]`` agents with at least one valid state.
        object_id: ``[B, A]`` the ids that tell an agent from the others.
    """
    G, _, N, T, _ = predictions.shape
    A = ground_truth.shape[1]
    mode = _overlap_modes(config, scores)
    if T < 2:
        return np.zeros((G, T), dtype=bool)  # PredictionToPolygon returns an empty polygon
    points = predictions[np.arange(G), mode].astype(np.float64)  # [G, N, T, 2]
    heading = _predicted_headings(points)
    pred_geom = (
        points[..., 0],
        points[..., 1],
        heading,
        np.abs(agent_ground_truth[..., 2]),
        np.abs(agent_ground_truth[..., 3]),
    )
    pred_box = _aabb(*pred_geom)  # [G, N, T, 4]
    pred_box[~agent_mask] = np.nan  # unmasked agent slots never overlap
    self_id = object_id[rows[:, None], agent_index]  # [G, N]

    track_steps = config.prediction_track_steps
    # Others: tracks valid at the current step and at the step (MM 553-559).
    valid_now = is_track & ground_truth_valid[:, :, config.current_step]  # [B, A]
    other_ok = valid_now[:, :, None] & ground_truth_valid[:, :, track_steps]  # [B, A, T]
    result = np.zeros((G, T), dtype=bool)
    # Chunks of whole rows so that the candidate pair arrays stay small.
    objects_per_row = np.bincount(rows, minlength=ground_truth.shape[0])
    group_start = np.concatenate([[0], np.cumsum(objects_per_row)])
    for r0, r1 in _row_chunks(objects_per_row, N * T * A):
        g0, g1 = int(group_start[r0]), int(group_start[r1])
        if g0 == g1 or not other_ok[r0:r1].any():
            continue
        gt_geom, gt_box = _other_track_boxes(ground_truth[r0:r1], other_ok[r0:r1], track_steps)
        local = rows[g0:g1] - r0
        gi, ni, ti, ai = _candidate_pairs(pred_box[g0:g1], gt_box[:, local])
        not_self = object_id[r0 + local[gi], ai] != self_id[g0 + gi, ni]
        gi, ni, ti, ai = gi[not_self], ni[not_self], ti[not_self], ai[not_self]
        if gi.size == 0:
            continue
        area = convex_intersection_area(
            box_corners(*(v[g0 + gi, ni, ti] for v in pred_geom)),
            box_corners(*(v[local[gi], ai, ti] for v in gt_geom)),
        )
        hit = area > _AREA_EPSILON
        result[g0 + gi[hit], ti[hit]] = True
    return result
