"""mAP of the WOMD motion metrics: trajectory-type buckets, true/false positives and AP.

``docs/metrics.md`` §7. Part of :mod:`motioncnn_model.metrics`, which re-exports
:func:`classify_trajectory_type`; the other functions are used by its per-batch statistics
(:mod:`motioncnn_model.metrics_stats`) and its result.
"""

from __future__ import annotations

import math

import numpy as np

from motioncnn_model.metrics_config import MetricsConfig, TrajectoryType

__all__ = [
    "NUM_BUCKETS",
    "SampleArrays",
    "average_precision",
    "classify_trajectory_type",
    "mean_average_precision",
    "mode_true_positives",
    "object_buckets",
]

#: Bucket slots of mAP, one per :class:`TrajectoryType` value (RIGHT_U_TURN stays empty).
NUM_BUCKETS = len(TrajectoryType)
# Priority of each trajectory type value (MM 53-64), and its inverse.
_TRAJ_PRIORITY = np.array([0, 1, 3, 2, 6, 5, 7, 4], dtype=np.int64)
_PRIORITY_TO_TRAJ = np.argsort(_TRAJ_PRIORITY)

#: ``(bucket, confidence, true_positive)`` arrays of some mAP samples.
SampleArrays = tuple[np.ndarray, np.ndarray, np.ndarray]


def _normalize_angle(angle: np.ndarray) -> np.ndarray:
    """Wrap radians to [-pi, pi)."""
    return np.mod(angle + np.pi, 2.0 * np.pi) - np.pi


def classify_trajectory_type(
    ground_truth_trajectory: np.ndarray,
    ground_truth_is_valid: np.ndarray,
    config: MetricsConfig | None = None,
) -> np.ndarray:
    """Trajectory type of whole GT tracks, as ``ClassifyTrack`` (§7.1, MU 30-96).

    Args:
        ground_truth_trajectory: ``[..., 91, 7]`` (x, y, length, width, heading, vx, vy).
        ground_truth_is_valid: ``[..., 91]``.
        config: the metrics config (current step and track length).

    Returns:
        ``int64 [...]``: a :class:`TrajectoryType` value, or -1 where the track has no type
        (invalid at the current step, or no valid state after it). RIGHT_U_TURN is *not*
        merged here; mAP merges it into RIGHT_TURN.
    """
    config = config or MetricsConfig()
    gt = np.asarray(ground_truth_trajectory, dtype=np.float32)
    valid = np.asarray(ground_truth_is_valid, dtype=bool)
    cur = config.current_step
    start = gt[..., cur, :]
    future_valid = valid[..., cur + 1 :]
    num_future = future_valid.shape[-1]
    has_end = future_valid.any(-1)
    last = cur + num_future - np.argmax(future_valid[..., ::-1], axis=-1)
    end = np.take_along_axis(gt, last[..., None, None], axis=-2)[..., 0, :]
    x_delta = end[..., 0].astype(np.float64) - start[..., 0]
    y_delta = end[..., 1].astype(np.float64) - start[..., 1]
    final_displacement = np.hypot(x_delta, y_delta)
    heading_diff = _normalize_angle((end[..., 4] - start[..., 4]).astype(np.float64))
    heading_diff = heading_diff.astype(np.float32)
    start_heading = start[..., 4].astype(np.float64)
    cos_h, sin_h = np.cos(start_heading), np.sin(start_heading)
    # Vec2d(x_delta, y_delta).Rotated(-start_heading), in double.
    norm_x = x_delta * cos_h + y_delta * sin_h
    norm_y = -x_delta * sin_h + y_delta * cos_h
    start_speed = np.hypot(start[..., 5], start[..., 6])  # float32, like std::hypot(float, float)
    end_speed = np.hypot(end[..., 5], end[..., 6])
    max_speed = np.maximum(start_speed, end_speed)
    dx = norm_x.astype(np.float32)
    dy = norm_y.astype(np.float32)

    stationary = (max_speed < np.float32(2.0)) & (final_displacement < 3.0)
    straightish = np.abs(heading_diff) < np.float32(math.pi / 6.0)
    result = np.where(
        dy < 0,
        np.where(dx < 0, TrajectoryType.RIGHT_U_TURN, TrajectoryType.RIGHT_TURN),
        np.where(dx < 0, TrajectoryType.LEFT_U_TURN, TrajectoryType.LEFT_TURN),
    )
    straight_kind = np.where(
        np.abs(norm_y) < 2.5,
        TrajectoryType.STRAIGHT,
        np.where(dy < 0, TrajectoryType.STRAIGHT_RIGHT, TrajectoryType.STRAIGHT_LEFT),
    )
    result = np.where(straightish, straight_kind, result)
    result = np.where(stationary, TrajectoryType.STATIONARY, result)
    result = np.where(has_end & valid[..., cur], result, -1)
    return result.astype(np.int64)


def object_buckets(agent_trajectory_type: np.ndarray, agent_mask: np.ndarray) -> np.ndarray:
    """``int64 [G]``: the mAP bucket of each object, -1 for none (§7.1, MM 684-737).

    The highest-priority :func:`classify_trajectory_type` among the masked agents
    ``[G, N]`` that have a type; RIGHT_U_TURN is merged into RIGHT_TURN.
    """
    agent_traj, amask = agent_trajectory_type, agent_mask
    traj_priority = np.where(amask & (agent_traj >= 0), _TRAJ_PRIORITY[agent_traj], -1)
    best = traj_priority.max(-1)
    bucket = np.where(best >= 0, _PRIORITY_TO_TRAJ[np.maximum(best, 0)], -1)
    return np.where(bucket == TrajectoryType.RIGHT_U_TURN, TrajectoryType.RIGHT_TURN, bucket)


def mode_true_positives(hit: np.ndarray, score_order: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which modes are true positives, and which are soft-mAP samples (§7.2, MM 689-737).

    Args:
        hit: ``bool [n, k]`` whether each mode matches (the miss-rate test).
        score_order: ``[n, k]`` the modes by descending score.

    Returns:
        ``(is_tp, soft_keep)``, both ``bool [n, k]``: the first matching mode in score order
        is the only TP (mAP takes every other mode as an FP); soft mAP keeps the TP and the
        non-matching modes and drops the later matching ones.
    """
    hit_sorted = np.take_along_axis(hit, score_order, axis=-1)
    first = np.take_along_axis(score_order, np.argmax(hit_sorted, -1)[:, None], -1)[:, 0]
    has_tp = hit.any(-1)
    is_tp = has_tp[:, None] & (np.arange(hit.shape[1])[None, :] == first[:, None])
    return is_tp, ~hit | is_tp


def average_precision(confidence: np.ndarray, true_positive: np.ndarray, num_gt: int) -> float:
    """AP of one bucket (MM 930-993): FP-first ties, float32 P/R, max-to-the-right envelope."""
    if confidence.size == 0:
        return 0.0
    order = np.lexsort((true_positive, -confidence))  # confidence desc, then FP before TP
    tp = true_positive[order]
    positives = np.cumsum(tp, dtype=np.int64).astype(np.float32)
    precision = positives / np.arange(1, tp.size + 1, dtype=np.float32)
    recall = positives / np.float32(num_gt)
    # "highest" points: strictly above every precision to their right (the last point starts).
    suffix_max = np.maximum.accumulate(precision[::-1])[::-1]
    right_max = np.concatenate([suffix_max[1:], [-np.inf]]).astype(np.float32)
    idx = np.flatnonzero(precision > right_max)
    p, r = precision[idx], recall[idx]
    # Walking backwards: highest.precision * (highest.recall - recall_i), in float, summed in
    # double; then the remaining highest.recall * highest.precision.
    terms = (p[1:] * (r[1:] - r[:-1]))[::-1].astype(np.float64)
    total = 0.0
    for term in terms.tolist():
        total += term
    total += float(r[0] * p[0])
    return total


def mean_average_precision(cells: list[SampleArrays], num_trajectories: np.ndarray) -> float:
    """Mean AP over the buckets with samples (MM 995-1008); 0.0 when none has samples.

    ``cells`` are the samples of one (object type, step) pooled over the dataset and
    ``num_trajectories`` ``[NUM_BUCKETS]`` the objects counted in each bucket (the recall
    denominators).
    """
    if not cells:
        return 0.0
    bucket = np.concatenate([c[0] for c in cells])
    conf = np.concatenate([c[1] for c in cells])
    tp = np.concatenate([c[2] for c in cells])
    total, count = 0.0, 0
    for b in range(NUM_BUCKETS):
        sel = bucket == b
        if sel.any():
            total += average_precision(conf[sel], tp[sel], int(num_trajectories[b]))
            count += 1
    return total / count if count else 0.0
