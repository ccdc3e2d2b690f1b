"""Per-batch statistics of the WOMD motion metrics: what one op call accumulates.

:func:`batch_stats` turns one batch of op inputs into :class:`PooledStats`. Part of
:mod:`motioncnn_model.metrics`; use :class:`~motioncnn_model.metrics.
MotionMetricsAccumulator` or :func:`~motioncnn_model.metrics.motion_metrics`.

Specification: docs/metrics.md, "§2. Inputs, tracks and objects" to "§7. mAP and soft mAP"
(the steps of :func:`batch_stats`: its opening, below the code layout).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from motioncnn_model.metrics_average_precision import (
    NUM_BUCKETS,
    SampleArrays,
    classify_trajectory_type,
    mode_true_positives,
    object_buckets,
)
from motioncnn_model.metrics_config import REPORTED_OBJECT_TYPES, MetricsConfig, StepConfig
from motioncnn_model.metrics_overlap import object_overlaps

__all__ = ["PooledStats", "batch_stats"]

# Priority of each object type value (MM 41-51): UNSET < OTHER < VEHICLE < PEDESTRIAN < CYCLIST.
_OBJECT_TYPE_PRIORITY = np.array([0, 2, 3, 4, 1], dtype=np.int64)
_PRIORITY_TO_OBJECT_TYPE = np.array([0, 4, 1, 2, 3], dtype=np.int64)
# The pooled means: minADE, minFDE, miss rate, overlap rate.
_MEANS = ("ade", "fde", "miss", "overlap")


def _f32(value: float) -> float:
    """``value`` as the float32 a proto ``float`` field stores, widened back to a Python float."""
    return float(np.float32(value))


@dataclasses.dataclass
class PooledStats:
    """Pooled statistics of the reported (type, step) cells; merging two equals one op call.

    ``sums[name]`` / ``counts[name]`` ``[types, steps]`` for the means of ``_MEANS``,
    ``num_objects [types]`` (a type without objects reports -1), ``num_trajectories
    [types, steps, NUM_BUCKETS]`` (the recall denominators of mAP), and per cell the lists
    of mAP and soft-mAP samples.
    """

    num_types: int
    num_steps: int

    def __post_init__(self) -> None:
        shape = (self.num_types, self.num_steps)
        self.sums = {m: np.zeros(shape) for m in _MEANS}
        self.counts = {m: np.zeros(shape, dtype=np.int64) for m in _MEANS}
        self.num_objects = np.zeros(self.num_types, dtype=np.int64)
        self.num_trajectories = np.zeros((*shape, NUM_BUCKETS), dtype=np.int64)
        # Per cell: lists of (bucket, confidence, true_positive) sample arrays.
        self.samples: dict[tuple[int, int], list[SampleArrays]] = {}
        self.soft_samples: dict[tuple[int, int], list[SampleArrays]] = {}

    def merge(self, other: PooledStats) -> None:
        """Add ``other``'s statistics to these."""
        for name in self.sums:
            self.sums[name] += other.sums[name]
            self.counts[name] += other.counts[name]
        self.num_objects += other.num_objects
        self.num_trajectories += other.num_trajectories
        for mine, theirs in (
            (self.samples, other.samples),
            (self.soft_samples, other.soft_samples),
        ):
            for key, value in theirs.items():
                mine.setdefault(key, []).extend(value)

    def accumulate(
        self,
        name: str,
        step_index: int,
        type_index: np.ndarray,
        values: np.ndarray,
        selected: np.ndarray,
    ) -> None:
        """Add the ``values [G]`` of the ``selected [G]`` objects to mean ``name`` at
        ``step_index``, each in the cell of its type (``type_index [G]``)."""
        sums = np.bincount(type_index[selected], weights=values[selected], minlength=self.num_types)
        counts = np.bincount(type_index[selected], minlength=self.num_types)
        self.sums[name][:, step_index] += sums
        self.counts[name][:, step_index] += counts


@dataclasses.dataclass(frozen=True)
class _Batch:
    """The op inputs of one batch, checked: the names of :func:`batch_stats`' arguments,
    shortened, as numpy arrays of the op's dtypes."""

    pred: np.ndarray  # [B, M, K, N, T, 2] float32
    score: np.ndarray  # [B, M, K] float32
    gt: np.ndarray  # [B, A, 91, 7] float32
    valid: np.ndarray  # [B, A, 91] bool
    gt_idx: np.ndarray  # [B, M, N] int64
    gt_mask: np.ndarray  # [B, M, N] bool
    obj_type: np.ndarray  # [B, A] int64
    obj_id: np.ndarray  # [B, A] int64


@dataclasses.dataclass(frozen=True)
class _Objects:
    """The reported objects of a batch (§2, §3): ``G`` prediction groups, in row-major order.

    ``rows`` / ``groups`` ``[G]`` locate each in the batch; ``agent_mask`` ``[G, N]`` marks
    its agents and ``agent_index`` ``[G, N]`` gives their track in the row (unmasked slots
    repeat a real agent); ``type_index`` ``[G]`` indexes :data:`REPORTED_OBJECT_TYPES`.
    """

    rows: np.ndarray
    groups: np.ndarray
    agent_mask: np.ndarray
    agent_index: np.ndarray
    type_index: np.ndarray


@dataclasses.dataclass(frozen=True)
class _Errors:
    """Displacement errors of each object's first ``k`` modes (``k = min(K, 6)``, §3-§4).

    ``gt`` ``[G, N, T, 7]`` float64 and ``valid`` ``[G, N, T]``: the agents' GT at the
    prediction steps; ``diff`` ``[G, k, N, T, 2]`` prediction minus GT, ``dist`` its norm;
    ``cum_dist`` (over valid steps only) and ``cum_count`` (valid steps) are cumulative over
    the steps; ``scores`` / ``score_order`` ``[G, k]``: the modes' raw scores and their
    descending order.
    """

    gt: np.ndarray
    valid: np.ndarray
    diff: np.ndarray
    dist: np.ndarray
    cum_dist: np.ndarray
    cum_count: np.ndarray
    scores: np.ndarray
    score_order: np.ndarray


def _as_array(value: Any, name: str, ndim: int, dtype: Any) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {arr.shape}")
    return arr.astype(dtype, copy=False)


def _checked_inputs(
    config: MetricsConfig,
    prediction_trajectory: np.ndarray,
    prediction_score: np.ndarray,
    ground_truth_trajectory: np.ndarray,
    ground_truth_is_valid: np.ndarray,
    prediction_ground_truth_indices: np.ndarray,
    prediction_ground_truth_indices_mask: np.ndarray,
    object_type: np.ndarray,
    object_id: np.ndarray | None,
    num_scenario_ids: int | None,
) -> _Batch:
    """The inputs as arrays, with the op's ranks, dtypes and shapes checked (§2)."""
    pred = _as_array(prediction_trajectory, "prediction_trajectory", 6, np.float32)
    score = _as_array(prediction_score, "prediction_score", 3, np.float32)
    gt = _as_array(ground_truth_trajectory, "ground_truth_trajectory", 4, np.float32)
    valid = _as_array(ground_truth_is_valid, "ground_truth_is_valid", 3, bool)
    gt_idx = _as_array(
        prediction_ground_truth_indices, "prediction_ground_truth_indices", 3, np.int64
    )
    gt_mask = _as_array(
        prediction_ground_truth_indices_mask, "prediction_ground_truth_indices_mask", 3, bool
    )
    obj_type = _as_array(object_type, "object_type", 2, np.int64)
    B, M, K, N, _, _ = pred.shape
    A = gt.shape[1]
    if object_id is None:
        obj_id = np.broadcast_to(np.arange(A, dtype=np.int64), (B, A))
    else:
        obj_id = _as_array(object_id, "object_id", 2, np.int64)
    expected = {
        "prediction_trajectory": (pred.shape, (B, M, K, N, config.num_prediction_steps, 2)),
        "prediction_score": (score.shape, (B, M, K)),
        "ground_truth_trajectory": (gt.shape, (B, A, config.num_track_steps, 7)),
        "ground_truth_is_valid": (valid.shape, (B, A, config.num_track_steps)),
        "prediction_ground_truth_indices": (gt_idx.shape, (B, M, N)),
        "prediction_ground_truth_indices_mask": (gt_mask.shape, (B, M, N)),
        "object_type": (obj_type.shape, (B, A)),
        "object_id": (obj_id.shape, (B, A)),
    }
    for name, (got, want) in expected.items():
        if tuple(got) != want:
            raise ValueError(f"{name} has shape {tuple(got)}, expected {want}")
    if num_scenario_ids is not None and num_scenario_ids != B:
        raise ValueError(f"scenario_id has {num_scenario_ids} entries, expected {B}")
    return _Batch(pred, score, gt, valid, gt_idx, gt_mask, obj_type, obj_id)


def _check_unique_track_ids(is_track: np.ndarray, obj_id: np.ndarray) -> None:
    """Raise when two tracks (agents with a valid step, OPU 331-356) of a row share an id."""
    order = np.lexsort((obj_id, ~is_track), axis=-1)
    sorted_id = np.take_along_axis(obj_id, order, axis=-1)
    sorted_track = np.take_along_axis(is_track, order, axis=-1)
    dup = (sorted_id[:, 1:] == sorted_id[:, :-1]) & sorted_track[:, 1:] & sorted_track[:, :-1]
    if dup.any():
        row = int(np.nonzero(dup.any(-1))[0][0])
        raise ValueError(f"batch row {row}: object ids are not unique among its tracks")


def _predicted_agents(
    batch: _Batch, is_track: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(rows, groups, agent_mask, agent_index)`` of every prediction group with a masked
    agent (OPU 359-419), its agent indices checked and resolved to tracks."""
    A, K = batch.gt.shape[1], batch.score.shape[2]
    gb, gm = np.nonzero(batch.gt_mask.any(-1))  # row-major, so gb is sorted
    if gb.size == 0:
        return gb, gm, np.zeros((0, batch.gt_mask.shape[2]), bool), np.zeros((0, 0), np.int64)
    if K < 1:
        raise ValueError("prediction_score needs at least one mode (K >= 1)")
    amask = batch.gt_mask[gb, gm]  # [G, N]
    aidx = batch.gt_idx[gb, gm]
    if (amask & ((aidx < 0) | (aidx >= A))).any():
        raise ValueError(f"a masked prediction_ground_truth_indices entry is outside 0..{A - 1}")
    aidx = np.where(amask, aidx, 0)
    # Quirk (OPU 371, 406): an index to an agent without valid steps maps to track 0 of the row.
    no_track = amask & ~is_track[gb[:, None], aidx]
    if no_track.any():
        rows = gb[no_track.any(-1)]
        if not is_track[rows].any(-1).all():
            raise ValueError("a prediction group is in a batch row that has no valid track")
        first_track = np.argmax(is_track, axis=-1)
        aidx = np.where(no_track, first_track[gb][:, None], aidx)
    first_masked = aidx[np.arange(gb.size), np.argmax(amask, axis=-1)]
    aidx = np.where(amask, aidx, first_masked[:, None])  # unmasked slots: any real agent
    return gb, gm, amask, aidx


def _reported_objects(batch: _Batch, is_track: np.ndarray) -> _Objects | None:
    """The objects of the reported types (§3), or None when the batch has none."""
    gb, gm, amask, aidx = _predicted_agents(batch, is_track)
    if gb.size == 0:
        return None
    agent_type = batch.obj_type[gb[:, None], aidx]
    if (amask & ((agent_type < 0) | (agent_type > 4))).any():
        raise ValueError("a predicted agent's object_type is outside 0..4")
    # An object's type: the highest-priority type among its agents (MM 757-784).
    priority = np.where(amask, _OBJECT_TYPE_PRIORITY[np.clip(agent_type, 0, 4)], -1)
    group_type = _PRIORITY_TO_OBJECT_TYPE[priority.max(-1)]
    type_index = np.full(gb.size, -1, dtype=np.int64)
    for i, t in enumerate(REPORTED_OBJECT_TYPES):
        type_index[group_type == t] = i
    keep = type_index >= 0  # UNSET / OTHER objects are computed by the op but not reported
    if not keep.any():
        return None
    return _Objects(gb[keep], gm[keep], amask[keep], aidx[keep], type_index[keep])


def _displacement_errors(config: MetricsConfig, batch: _Batch, objects: _Objects) -> _Errors:
    """Each object's GT at the prediction steps and the errors of its first 6 modes (§4)."""
    track_steps = config.prediction_track_steps
    rows, aidx = objects.rows[:, None], objects.agent_index
    g_gt = batch.gt[rows[:, :, None], aidx[:, :, None], track_steps].astype(np.float64)
    g_valid = batch.valid[rows[:, :, None], aidx[:, :, None], track_steps]  # [G, N, T]
    K = batch.score.shape[2]
    k_eval = min(K, config.max_predictions)  # the first 6 modes by index (MM 388-391)
    p_eval = batch.pred[objects.rows, objects.groups, :k_eval].astype(np.float64)
    diff = p_eval - g_gt[:, None, :, :, :2]  # [G, k, N, T, 2]
    dist = np.hypot(diff[..., 0], diff[..., 1])  # [G, k, N, T]
    vmask = g_valid[:, None]  # [G, 1, N, T]
    cum_dist = np.cumsum(np.where(vmask, dist, 0.0), axis=-1)
    cum_count = np.cumsum(g_valid, axis=-1)  # [G, N, T]
    eval_score = batch.score[objects.rows, objects.groups][:, :k_eval]
    score_order = np.argsort(-eval_score, axis=-1, kind="stable")
    return _Errors(g_gt, g_valid, diff, dist, cum_dist, cum_count, eval_score, score_order)


def _speed_scale(config: MetricsConfig, batch: _Batch, objects: _Objects) -> np.ndarray:
    """``[G, N]`` miss-threshold scale from each agent's current speed (§5, MM 405-435).

    The validity of the current state is not checked, as in the op.
    """
    g_cur = batch.gt[objects.rows[:, None], objects.agent_index, config.current_step]
    speed = np.hypot(g_cur[..., 5], g_cur[..., 6]).astype(np.float64)  # [G, N]
    lo, hi = _f32(config.speed_lower_bound), _f32(config.speed_upper_bound)
    s_lo, s_hi = _f32(config.speed_scale_lower), _f32(config.speed_scale_upper)
    return np.where(
        speed < lo,
        s_lo,
        np.where(speed > hi, s_hi, s_lo + (s_hi - s_lo) * (speed - lo) / (hi - lo)),
    )


def _add_min_ade_fde(
    stats: PooledStats,
    si: int,
    s: int,
    objects: _Objects,
    errors: _Errors,
    measurable: np.ndarray,
) -> None:
    """minADE and minFDE at measurement step ``s`` (§4, MM 289-401).

    ADE: mean error over the valid steps ``0..s``, joint over the agents, min over modes;
    objects with an agent without valid steps are left out. FDE: the error at step ``s``;
    objects not ``measurable`` (an agent invalid at ``s``) are left out.
    """
    amask = objects.agent_mask
    n_agents = amask.sum(-1)  # [G]
    ade_ok = np.all((errors.cum_count[..., s] > 0) | ~amask, axis=-1)  # [G]
    ade = errors.cum_dist[..., s] / np.maximum(errors.cum_count[..., s], 1)[:, None]
    joint_ade = np.where(amask[:, None], ade, 0.0).sum(-1) / n_agents[:, None]  # [G, k]
    stats.accumulate("ade", si, objects.type_index, joint_ade.min(-1), ade_ok)
    fde = np.where(amask[:, None], errors.dist[..., s], 0.0).sum(-1) / n_agents[:, None]
    stats.accumulate("fde", si, objects.type_index, fde.min(-1), measurable)


def _mode_hits(
    step_config: StepConfig, objects: _Objects, errors: _Errors, scale: np.ndarray
) -> np.ndarray:
    """``bool [G, k]``: whether each mode matches at the measurement step (§5, MM 437-498):
    every agent's error, in the frame of its GT heading at that step and divided by its speed
    scale, within the lateral and longitudinal thresholds."""
    s = step_config.measurement_step
    heading = errors.gt[:, :, s, 4]  # [G, N]
    cos_h, sin_h = np.cos(heading)[:, None], np.sin(heading)[:, None]
    dx, dy = errors.diff[..., s, 0], errors.diff[..., s, 1]  # [G, k, N]
    lon = (dx * cos_h + dy * sin_h) / scale[:, None]
    lat = (-dx * sin_h + dy * cos_h) / scale[:, None]
    lat_thr = _f32(step_config.lateral_miss_threshold)
    lon_thr = _f32(step_config.longitudinal_miss_threshold)
    agent_hit = ~((np.abs(lat) > lat_thr) | (np.abs(lon) > lon_thr))
    return np.all(agent_hit | ~objects.agent_mask[:, None], axis=-1)


def _overlaps_up_to_each_step(
    config: MetricsConfig, batch: _Batch, objects: _Objects, errors: _Errors, is_track: np.ndarray
) -> np.ndarray:
    """``bool [G, T]``: whether each object's most likely mode overlaps another agent at any
    prediction step up to each step (§6)."""
    overlap = object_overlaps(
        config,
        predictions=batch.pred[objects.rows, objects.groups],
        scores=batch.score[objects.rows, objects.groups],
        agent_ground_truth=errors.gt,
        rows=objects.rows,
        agent_index=objects.agent_index,
        agent_mask=objects.agent_mask,
        ground_truth=batch.gt,
        ground_truth_valid=batch.valid,
        is_track=is_track,
        object_id=batch.obj_id,
    )
    return np.logical_or.accumulate(overlap, axis=-1)


def _add_map_samples(
    stats: PooledStats,
    si: int,
    objects: _Objects,
    errors: _Errors,
    hit: np.ndarray,
    selected: np.ndarray,
    bucket: np.ndarray,
) -> None:
    """The mAP and soft-mAP samples of the ``selected`` objects (measurable and with a
    bucket) at one step, and their count per bucket (§7.2, MM 611-738)."""
    hit_s, order_s, score_s = hit[selected], errors.score_order[selected], errors.scores[selected]
    is_tp, soft_keep = mode_true_positives(hit_s, order_s)
    b_s = np.broadcast_to(bucket[selected][:, None], is_tp.shape)
    t_s = objects.type_index[selected]
    np.add.at(stats.num_trajectories[:, si], (t_s, bucket[selected]), 1)
    for ti in range(stats.num_types):
        of_type = t_s == ti
        if not of_type.any():
            continue
        stats.samples.setdefault((ti, si), []).append(
            (b_s[of_type].ravel(), score_s[of_type].ravel(), is_tp[of_type].ravel())
        )
        keep_t = soft_keep[of_type]
        stats.soft_samples.setdefault((ti, si), []).append(
            (b_s[of_type][keep_t], score_s[of_type][keep_t], is_tp[of_type][keep_t])
        )


def batch_stats(
    config: MetricsConfig,
    prediction_trajectory: np.ndarray,
    prediction_score: np.ndarray,
    ground_truth_trajectory: np.ndarray,
    ground_truth_is_valid: np.ndarray,
    prediction_ground_truth_indices: np.ndarray,
    prediction_ground_truth_indices_mask: np.ndarray,
    object_type: np.ndarray,
    object_id: np.ndarray | None,
    num_scenario_ids: int | None,
) -> PooledStats:
    """Statistics of one batch (the tensor-to-proto conversion of §2 and the metrics §3-§7).

    The arguments are those of :func:`~motioncnn_model.metrics.motion_metrics`, with
    ``num_scenario_ids`` the length of its ``scenario_id`` (None when not given).

    Raises:
        ValueError: on inputs the op rejects or aborts on, or duplicate object ids among a
            row's tracks.
    """
    batch = _checked_inputs(
        config,
        prediction_trajectory,
        prediction_score,
        ground_truth_trajectory,
        ground_truth_is_valid,
        prediction_ground_truth_indices,
        prediction_ground_truth_indices_mask,
        object_type,
        object_id,
        num_scenario_ids,
    )
    stats = PooledStats(len(REPORTED_OBJECT_TYPES), len(config.step_configurations))
    is_track = batch.valid.any(-1)  # [B, A]
    _check_unique_track_ids(is_track, batch.obj_id)
    objects = _reported_objects(batch, is_track)
    if objects is None:
        return stats
    stats.num_objects += np.bincount(objects.type_index, minlength=stats.num_types)
    errors = _displacement_errors(config, batch, objects)
    scale = _speed_scale(config, batch, objects)
    rows, amask = objects.rows[:, None], objects.agent_mask
    # Trajectory-type bucket of each object, from the whole track (MM 689-737).
    agent_traj = classify_trajectory_type(batch.gt, batch.valid, config)[rows, objects.agent_index]
    bucket = object_buckets(agent_traj, amask)
    cum_overlap = _overlaps_up_to_each_step(config, batch, objects, errors, is_track)
    every_object = np.ones(objects.rows.size, dtype=bool)
    for si, step_config in enumerate(config.step_configurations):
        s = step_config.measurement_step
        # FDE, miss rate and mAP need the GT of every agent at step s.
        measurable = np.all(errors.valid[..., s] | ~amask, axis=-1)  # [G]
        _add_min_ade_fde(stats, si, s, objects, errors, measurable)
        hit = _mode_hits(step_config, objects, errors, scale)  # [G, k]
        miss = (~hit.any(-1)).astype(np.float64)
        stats.accumulate("miss", si, objects.type_index, miss, measurable)
        # Overlap: every object counts (§6).
        overlapped = cum_overlap[:, s].astype(np.float64)
        stats.accumulate("overlap", si, objects.type_index, overlapped, every_object)
        selected = measurable & (bucket >= 0)
        if selected.any():
            _add_map_samples(stats, si, objects, errors, hit, selected, bucket)
    return stats
