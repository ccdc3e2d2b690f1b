"""Tests of motioncnn_model.metrics: hand-computed cases for every metric of the WOMD spec.

Every expected number is worked out by hand in the test (see the comments), following
docs/metrics.md. Unless stated otherwise a GT track moves along +x at
10 m/s (1 m per 10 Hz step) with x = 0 at the current step 10, so at prediction step t
(track step 15 + 5t) the GT is at x = 5 (t + 1); boxes are 4 m x 2 m.
"""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys

import numpy as np
import pytest
import shapely

from motioncnn_model.metrics import (
    METRIC_NAMES,
    MetricsConfig,
    MotionMetricsAccumulator,
    StepConfig,
    TrajectoryType,
    breakdown_names,
    classify_trajectory_type,
    format_table,
    motion_metrics,
)
from motioncnn_model.metrics_overlap import box_corners, convex_intersection_area

VEHICLE, PEDESTRIAN, CYCLIST, OTHER = 1, 2, 3, 4
STEPS = np.arange(15, 91, 5)  # track step of each of the 16 prediction steps
TYPES = ("TYPE_VEHICLE", "TYPE_PEDESTRIAN", "TYPE_CYCLIST")


def line_track(
    speed: float = 10.0,
    heading: float = 0.0,
    x0: float = 0.0,
    y0: float = 0.0,
    length: float = 4.0,
    width: float = 2.0,
) -> np.ndarray:
    """``[91, 7]`` track moving straight at ``speed`` along ``heading``; (x0, y0) at step 10."""
    t = (np.arange(91) - 10) * 0.1
    c, s = math.cos(heading), math.sin(heading)
    out = np.zeros((91, 7))
    out[:, 0] = x0 + speed * c * t
    out[:, 1] = y0 + speed * s * t
    out[:, 2], out[:, 3], out[:, 4] = length, width, heading
    out[:, 5], out[:, 6] = speed * c, speed * s
    return out


def path_track(segments: list[tuple[int, float]], speed: float = 10.0) -> np.ndarray:
    """``[91, 7]``: straight along +x up to step 10 at (0, 0), then ``(steps, heading)`` legs."""
    out = line_track(speed)
    x, y = 0.0, 0.0
    i = 10
    for steps, heading in segments:
        for _ in range(steps):
            i += 1
            x += speed * 0.1 * math.cos(heading)
            y += speed * 0.1 * math.sin(heading)
            out[i, :2] = x, y
            out[i, 4] = heading
            out[i, 5:7] = speed * math.cos(heading), speed * math.sin(heading)
    assert i == 90
    return out


def at_pred_steps(track: np.ndarray) -> np.ndarray:
    """The perfect 2 Hz prediction ``[16, 2]`` of a track."""
    return track[STEPS, :2].copy()


@dataclasses.dataclass
class Group:
    """One prediction group: agent indices in the row, modes ``[K, N, 16, 2]``, scores [K]."""

    agents: list[int]
    modes: np.ndarray
    scores: list[float]


@dataclasses.dataclass
class Row:
    """One scenario row: tracks (``[91, 7]``), their validity and types, and the groups."""

    tracks: list[np.ndarray]
    groups: list[Group]
    types: list[int] | None = None
    valid: list[np.ndarray] | None = None


def make_inputs(rows: list[Row]) -> dict[str, np.ndarray]:
    """The op's tensors for ``rows``, padded to common A, M, K, N."""
    B = len(rows)
    A = max(len(r.tracks) for r in rows)
    M = max(len(r.groups) for r in rows)
    K = max(len(g.scores) for r in rows for g in r.groups)
    N = max(len(g.agents) for r in rows for g in r.groups)
    gt = np.full((B, A, 91, 7), -1.0)
    valid = np.zeros((B, A, 91), dtype=bool)
    otype = np.zeros((B, A), dtype=np.int64)
    pred = np.zeros((B, M, K, N, 16, 2))
    score = np.zeros((B, M, K))
    idx = np.zeros((B, M, N), dtype=np.int64)
    mask = np.zeros((B, M, N), dtype=bool)
    for b, row in enumerate(rows):
        for a, tr in enumerate(row.tracks):
            gt[b, a] = tr
            valid[b, a] = True if row.valid is None else row.valid[a]
            otype[b, a] = VEHICLE if row.types is None else row.types[a]
        for m, g in enumerate(row.groups):
            modes = np.asarray(g.modes, dtype=float)
            pred[b, m, : modes.shape[0], : modes.shape[1]] = modes
            score[b, m, : len(g.scores)] = g.scores
            idx[b, m, : len(g.agents)] = g.agents
            mask[b, m, : len(g.agents)] = True
    return dict(
        prediction_trajectory=pred,
        prediction_score=score,
        ground_truth_trajectory=gt,
        ground_truth_is_valid=valid,
        prediction_ground_truth_indices=idx,
        prediction_ground_truth_indices_mask=mask,
        object_type=otype,
    )


def run(rows: list[Row], **kwargs) -> dict[str, float]:
    return motion_metrics(**make_inputs(rows), **kwargs)


def single(track: np.ndarray, modes: list[np.ndarray], scores: list[float], **row_kw) -> Row:
    """A row with one predicted agent (index 0) and optional extra tracks."""
    extra = row_kw.pop("others", [])
    return Row([track, *extra], [Group([0], np.asarray(modes)[:, None], scores)], **row_kw)


def offset(track: np.ndarray, dx: float = 0.0, dy: float = 0.0) -> np.ndarray:
    return at_pred_steps(track) + np.array([dx, dy])


def approx(value: float):
    return pytest.approx(value, abs=2e-6)


# ---------------------------------------------------------------------------------------
# Perfect predictions, output keys, -1 for absent types, averages
# ---------------------------------------------------------------------------------------


def test_perfect_prediction_scores_zero_errors_and_map_one():
    tr = line_track(15.0)
    far = [offset(tr, dy=50.0 + k) for k in range(5)]
    res = run([single(tr, [at_pred_steps(tr), *far], [0.5, 0.1, 0.1, 0.1, 0.1, 0.1])])
    for step in (5, 9, 15):
        p = f"TYPE_VEHICLE_{step}/"
        assert res[p + "minADE"] == 0.0
        assert res[p + "minFDE"] == 0.0
        assert res[p + "MissRate"] == 0.0
        assert res[p + "OverlapRate"] == 0.0
        # One bucket (STRAIGHT), samples (0.5, TP) then five FPs at 0.1: the envelope is
        # precision 1 up to recall 1, so AP = 1 * 1 = 1.
        assert res[p + "mAP"] == 1.0
        assert res[p + "softmAP"] == 1.0
    for name in ("TYPE_PEDESTRIAN", "TYPE_CYCLIST"):
        for step in (5, 9, 15):
            for metric in METRIC_NAMES:
                assert res[f"{name}_{step}/{metric}"] == -1.0
    assert res["AVG/minADE"] == 0.0 and res["AVG/mAP"] == 1.0


def test_result_keys_are_type_major_breakdowns_then_averages():
    tr = line_track()
    res = run([single(tr, [at_pred_steps(tr)], [1.0])])
    names = [f"{t}_{s}" for t in TYPES for s in (5, 9, 15)]
    assert breakdown_names() == names
    expected = [
        f"{n}/{m}" for n in [*names, "AVG_5", "AVG_9", "AVG_15", "AVG"] for m in METRIC_NAMES
    ]
    assert list(res) == expected
    assert all(type(v) is float for v in res.values())


def test_types_without_predictions_report_minus_one_and_are_left_out_of_averages():
    veh, cyc = line_track(15.0), line_track(15.0, y0=100.0)
    rows = [
        # Vehicle: constant lateral error 0.5 m: ADE = FDE = 0.5, hits at every step
        # (0.5 <= 1.0, 1.8, 3.0; speed 15 > 11 so scale 1).
        single(veh, [offset(veh, dy=0.5)], [1.0]),
        # Cyclist: lateral error 2.5 m: misses at 3 s (2.5 > 1.0) and 5 s (2.5 > 1.8), hits at
        # 8 s (2.5 <= 3.0).
        single(cyc, [offset(cyc, dy=2.5)], [1.0], types=[CYCLIST]),
    ]
    res = run(rows)
    for step in (5, 9, 15):
        for metric in METRIC_NAMES:
            assert res[f"TYPE_PEDESTRIAN_{step}/{metric}"] == -1.0
    assert res["TYPE_CYCLIST_5/MissRate"] == 1.0
    assert res["TYPE_CYCLIST_15/MissRate"] == 0.0
    # AVG over the 6 entries of the two present types: minADE (3 * 0.5 + 3 * 2.5) / 6 = 1.5,
    # MissRate (0 + 0 + 0 + 1 + 1 + 0) / 6 = 1/3; AVG_5 over the two types: (0 + 1) / 2.
    assert res["AVG/minADE"] == approx(1.5)
    assert res["AVG/MissRate"] == approx(1 / 3)
    assert res["AVG_5/MissRate"] == approx(0.5)
    assert res["AVG_15/minADE"] == approx(1.5)


# ---------------------------------------------------------------------------------------
# minADE / minFDE
# ---------------------------------------------------------------------------------------


def test_ade_averages_the_valid_2hz_steps_only():
    tr = line_track()  # x = 5 (t + 1) at prediction step t
    valid = np.ones(91, dtype=bool)
    valid[[20, 25]] = False  # prediction steps t = 1 and 2
    tr[[20, 25], :2] = 1000.0  # garbage that must not be read
    # Error along x of (t + 1) m at prediction step t.
    pred = at_pred_steps(line_track()) + np.stack([np.arange(1, 17), np.zeros(16)], axis=1)
    res = run([single(tr, [pred], [1.0], valid=[valid])])
    # 3 s: valid t in {0, 3, 4, 5}: errors 1, 4, 5, 6 -> 16 / 4 = 4.0; FDE = error at t=5 = 6.
    assert res["TYPE_VEHICLE_5/minADE"] == approx(4.0)
    assert res["TYPE_VEHICLE_5/minFDE"] == approx(6.0)
    # 5 s: t in {0, 3..9}: 1 + 4 + 5 + ... + 10 = 1 + 49 = 50 over 8 -> 6.25; FDE 10.
    assert res["TYPE_VEHICLE_9/minADE"] == approx(6.25)
    assert res["TYPE_VEHICLE_9/minFDE"] == approx(10.0)
    # 8 s: t in {0, 3..15}: 1 + (4 + 16) * 13 / 2 = 131 over 14; FDE 16.
    assert res["TYPE_VEHICLE_15/minADE"] == approx(131 / 14)
    assert res["TYPE_VEHICLE_15/minFDE"] == approx(16.0)


def test_min_is_taken_per_metric_over_modes():
    tr = line_track()
    # Mode 0: error 1 m at t <= 4, then 3 m. Mode 1: constant 2 m.
    mode0 = offset(tr, dy=1.0)
    mode0[5:, 1] = 3.0
    mode1 = offset(tr, dy=2.0)
    res = run([single(tr, [mode0, mode1], [0.5, 0.5])])
    # 3 s: ADE mode 0 = (5 * 1 + 3) / 6 = 8/6, mode 1 = 2 -> 4/3; FDE mode 0 = 3, mode 1 = 2 -> 2.
    assert res["TYPE_VEHICLE_5/minADE"] == approx(4 / 3)
    assert res["TYPE_VEHICLE_5/minFDE"] == approx(2.0)


def test_fde_miss_and_map_leave_out_objects_invalid_at_the_measurement_step():
    a, b = line_track(15.0), line_track(15.0)
    valid_b = np.ones(91, dtype=bool)
    valid_b[40] = False  # track step of prediction step 5
    rows = [
        # A: lateral error 0.5 m, a hit everywhere (speed 15 -> scale 1), score 0.5.
        single(a, [offset(a, dy=0.5)], [0.5]),
        # B: lateral error 3 m, score 0.9; GT invalid at 3 s.
        single(b, [offset(b, dy=3.0)], [0.9], valid=[valid_b]),
    ]
    res = run(rows)
    # minADE keeps B (over its 5 valid steps): (0.5 + 3) / 2.
    assert res["TYPE_VEHICLE_5/minADE"] == approx(1.75)
    # minFDE and miss rate only have A (counting B as 0 would give 0.25 and 0).
    assert res["TYPE_VEHICLE_5/minFDE"] == approx(0.5)
    assert res["TYPE_VEHICLE_5/MissRate"] == 0.0
    # mAP: only A's TP (B's FP at 0.9 would give p = [0, 1/2], r = [0, 1/2] -> AP 0.25).
    assert res["TYPE_VEHICLE_5/mAP"] == 1.0
    # Overlap counts every object: 0 / 2.
    assert res["TYPE_VEHICLE_5/OverlapRate"] == 0.0
    # At 5 s B is valid: FDE (0.5 + 3) / 2, miss 1/2 (3 > 1.8), mAP: sorted (0.9 FP),
    # (0.5 TP) with 2 trajectories: p = [0, 0.5], r = [0, 0.5]; AP = 0.5 * 0.5 = 0.25.
    assert res["TYPE_VEHICLE_9/minFDE"] == approx(1.75)
    assert res["TYPE_VEHICLE_9/MissRate"] == approx(0.5)
    assert res["TYPE_VEHICLE_9/mAP"] == approx(0.25)


def test_empty_accumulators_give_zero():
    tr = line_track(15.0)
    valid = np.ones(91, dtype=bool)
    valid[90] = False  # invalid at 8 s
    res = run([single(tr, [offset(tr, dy=2.0)], [1.0], valid=[valid], types=[CYCLIST])])
    assert res["TYPE_CYCLIST_15/minADE"] == approx(2.0)  # 15 valid steps, all 2 m off
    assert res["TYPE_CYCLIST_15/minFDE"] == 0.0
    assert res["TYPE_CYCLIST_15/MissRate"] == 0.0
    assert res["TYPE_CYCLIST_15/mAP"] == 0.0
    assert res["TYPE_CYCLIST_15/softmAP"] == 0.0
    assert res["TYPE_CYCLIST_9/minFDE"] == approx(2.0)  # valid at 5 s
    assert res["TYPE_VEHICLE_15/minFDE"] == -1.0  # no vehicle at all


# ---------------------------------------------------------------------------------------
# First 6 modes by index
# ---------------------------------------------------------------------------------------


def test_k8_ignores_modes_beyond_six_even_with_higher_scores():
    tr = line_track(15.0)
    off = [offset(tr, dy=10.0)] * 6
    res = run([single(tr, [*off, at_pred_steps(tr), at_pred_steps(tr)], [0.05] * 6 + [0.35] * 2)])
    for step in (5, 9, 15):
        p = f"TYPE_VEHICLE_{step}/"
        # Only modes 0..5 count: all 10 m off laterally.
        assert res[p + "minADE"] == approx(10.0)
        assert res[p + "minFDE"] == approx(10.0)
        assert res[p + "MissRate"] == 1.0
        # Six FP samples in one bucket: AP 0 (modes 6, 7 would be a TP at 0.35 -> AP 1).
        assert res[p + "mAP"] == 0.0
        assert res[p + "softmAP"] == 0.0


def test_k4_uses_all_four_modes():
    tr = line_track(15.0)
    off = offset(tr, dy=10.0)
    res = run([single(tr, [off, off, at_pred_steps(tr), off], [0.3, 0.3, 0.1, 0.3])])
    assert res["TYPE_VEHICLE_5/minADE"] == 0.0
    assert res["TYPE_VEHICLE_5/MissRate"] == 0.0
    # Sorted: FP, FP, FP at 0.3, TP at 0.1; 1 trajectory: p = [0, 0, 0, 1/4], r = [0, 0, 0, 1].
    # The envelope is 1/4 up to recall 1: AP = 1 * 1/4.
    assert res["TYPE_VEHICLE_5/mAP"] == approx(0.25)
    assert res["TYPE_VEHICLE_5/softmAP"] == approx(0.25)


# ---------------------------------------------------------------------------------------
# Miss rate: speed scale and frame
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("speed", "lateral_error", "missed"),
    [
        # speed < 1.4: scale 0.5, lateral threshold at 3 s = 1.0 * 0.5 = 0.5 m.
        (1.0, 0.45, 0.0),
        (1.0, 0.55, 1.0),
        # 1.4 <= speed <= 11: scale = 0.5 + 0.5 * (6.2 - 1.4) / 9.6 = 0.75 -> 0.75 m.
        (6.2, 0.70, 0.0),
        (6.2, 0.80, 1.0),
        # speed > 11: scale 1 -> 1.0 m.
        (15.0, 0.95, 0.0),
        (15.0, 1.05, 1.0),
    ],
)
def test_miss_threshold_scales_with_current_speed(speed, lateral_error, missed):
    tr = line_track(speed)
    # Velocity at every other step says the opposite speed class, so a scale taken from any
    # step but the current one changes the outcome.
    other = 30.0 if speed < 5 else 0.1
    tr[:, 5] = other
    tr[10, 5] = speed
    res = run([single(tr, [offset(tr, dy=lateral_error)], [1.0])])
    assert res["TYPE_VEHICLE_5/MissRate"] == missed


def test_miss_frame_uses_gt_heading_at_the_measurement_step():
    turned = line_track(15.0)
    turned[11:, 4] = math.pi / 2  # heading +y after the current step (positions unchanged)
    plain = line_track(15.0, y0=50.0)
    # Both predictions are 1.5 m off along +y at every step.
    rows = [
        single(turned, [offset(turned, dy=1.5)], [1.0]),
        single(plain, [offset(plain, dy=1.5)], [1.0]),
    ]
    res = run(rows)
    # turned: in the frame of heading pi/2, d = (0, 1.5) is lon = 1.5 <= 2.0, lat = 0 -> hit.
    # plain: heading 0, lat = 1.5 > 1.0 -> miss. With the current heading both would miss.
    assert res["TYPE_VEHICLE_5/MissRate"] == approx(0.5)


# ---------------------------------------------------------------------------------------
# Overlap
# ---------------------------------------------------------------------------------------


def overlap_rates(rows: list[Row]) -> tuple[float, float, float]:
    res = run(rows)
    return tuple(res[f"TYPE_VEHICLE_{s}/OverlapRate"] for s in (5, 9, 15))


@pytest.mark.parametrize(
    ("center", "expected"),
    [
        # Predicted box at step t: x in [5t + 3, 5t + 7], y in [-1, 1]. Other box 4 x 2 at
        # (20, 1.5): x in [18, 22], y in [0.5, 2.5]; overlaps at t = 3 (area 4 * 0.5 = 2).
        ((20.0, 1.5), (1.0, 1.0, 1.0)),
        # At (40, 1.5): only t = 7 overlaps, beyond 3 s (t <= 5) but within 5 s and 8 s.
        ((40.0, 1.5), (0.0, 1.0, 1.0)),
        # y in [1, 3]: touches the edge y = 1 only.
        ((40.0, 2.0), (0.0, 0.0, 0.0)),
        # x in [42, 46], y in [1, 3]: touches a corner at t = 7, an edge at t = 8.
        ((44.0, 2.0), (0.0, 0.0, 0.0)),
        ((40.0, 5.0), (0.0, 0.0, 0.0)),
    ],
)
def test_overlap_with_other_agent(center, expected):
    tr = line_track()
    other = line_track(0.0, x0=center[0], y0=center[1])
    # The predicted agent's own GT box (same id) lies on its prediction and is ignored.
    assert overlap_rates([single(tr, [at_pred_steps(tr)], [1.0], others=[other])]) == expected


def test_overlap_ignores_agents_invalid_at_current_step_or_at_the_step():
    tr = line_track()
    other = line_track(0.0, x0=20.0, y0=1.5)  # overlaps at t = 3 only (track step 30)
    not_current = np.ones(91, dtype=bool)
    not_current[10] = False
    not_at_step = np.ones(91, dtype=bool)
    not_at_step[30] = False
    for other_valid in (not_current, not_at_step):
        row = single(tr, [at_pred_steps(tr)], [1.0], others=[other])
        row.valid = [np.ones(91, dtype=bool), other_valid]
        assert overlap_rates([row]) == (0.0, 0.0, 0.0)


def test_overlap_counts_every_object_even_with_invalid_gt():
    tr = line_track()
    valid = np.ones(91, dtype=bool)
    valid[40:] = False  # the predicted agent is invalid from 3 s on
    other = line_track(0.0, x0=20.0, y0=1.5)
    overlapping = single(tr, [at_pred_steps(tr)], [1.0], others=[other])
    overlapping.valid = [valid, np.ones(91, dtype=bool)]
    clear = single(line_track(y0=80.0), [at_pred_steps(line_track(y0=80.0))], [1.0])
    # 1 overlap out of 2 objects, at every horizon.
    assert overlap_rates([overlapping, clear]) == (0.5, 0.5, 0.5)


@pytest.mark.parametrize(
    ("scores", "expected"),
    [
        ([0.3, 0.7], 0.0),  # mode 1 (away) has the max normalized score
        ([0.7, 0.3], 1.0),  # mode 0 (through the other agent)
        ([0.5, 0.5], 1.0),  # tie: first index
        ([0.0, 0.0], 1.0),  # sum 0: all 1/K, first index
        ([-0.3, -0.7], 0.0),  # sum -1: normalized (0.3, 0.7) -> mode 1
    ],
)
def test_overlap_uses_the_max_normalized_score_mode(scores, expected):
    tr = line_track()
    other = line_track(0.0, x0=20.0, y0=1.5)
    modes = [at_pred_steps(tr), offset(tr, dy=10.0)]
    assert overlap_rates([single(tr, modes, scores, others=[other])])[0] == expected


def test_overlap_mode_is_chosen_among_the_first_six():
    tr = line_track()
    other = line_track(0.0, x0=20.0, y0=1.5)
    modes = [offset(tr, dy=10.0)] * 6 + [at_pred_steps(tr)] * 2
    # Modes 6, 7 (through the other agent) have the top scores but are cut; mode 0 is the
    # max of the first six (ties, first index) and stays clear.
    row = single(tr, modes, [0.02] * 6 + [0.44, 0.44], others=[other])
    assert overlap_rates([row]) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize(("other_x", "expected"), [(1.8, 0.0), (1.4, 1.0)])
def test_overlap_box_heading_comes_from_predicted_positions(other_x, expected):
    tr = line_track()  # GT heading 0 everywhere
    pred = np.stack([np.zeros(16), 5.0 * np.arange(1, 17)], axis=1)  # moving along +y
    other = line_track(0.0, x0=other_x, y0=20.0, length=1.0, width=1.0)
    # Heading pi/2 from the predicted positions: box x in [-1, 1], y in [5t + 3, 5t + 7].
    # Other 1 x 1 box: x in [1.3, 2.3] (no overlap) or [0.9, 1.9] (overlaps at t = 3).
    # With the GT heading 0 the box would be x in [-2, 2] and always overlap at t = 3.
    assert overlap_rates([single(tr, [pred], [1.0], others=[other])])[0] == expected


def test_overlap_box_heading_averages_the_neighbouring_displacements():
    tr = line_track()
    # Along +x to (20, 0) at t = 3, then along +y: at t = 3 the heading is
    # atan2(sin 0 + sin pi/2, cos 0 + cos pi/2) = pi/4.
    pred = np.array([(5.0 * (t + 1), 0.0) if t <= 3 else (20.0, 5.0 * (t - 3)) for t in range(16)])
    d = 1.9 / math.sqrt(2.0)
    # A 0.2 x 0.2 box 1.9 m ahead of (20, 0) along pi/4: inside the 4 m x 2 m box at pi/4,
    # outside it at heading 0 (|dy| = 1.34 > 1) or pi/2 (|dx| = 1.34 > 1). Other steps
    # (t = 2: x in [13, 17]; t = 4: y in [3, 7]) are clear.
    other = line_track(0.0, x0=20.0 + d, y0=d, length=0.2, width=0.2)
    assert overlap_rates([single(tr, [pred], [1.0], others=[other])])[0] == 1.0


@pytest.mark.parametrize("valid_at_step", [True, False])
def test_overlap_box_uses_gt_dims_at_each_step_with_abs(valid_at_step):
    tr = line_track()
    # At t = 3 (track step 30) the predicted agent's GT box is 4 x 6: y in [-3, 3], which
    # reaches the other box (y in [2.5, 4.5]); with the current 4 x 2 box it would not.
    # Invalid there, the dims are (-4, -6), used as abs() = (4, 6).
    tr[30, 2:4] = (4.0, 6.0) if valid_at_step else (-4.0, -6.0)
    valid = np.ones(91, dtype=bool)
    valid[30] = valid_at_step
    row = single(tr, [at_pred_steps(tr)], [1.0], others=[line_track(0.0, x0=20.0, y0=3.5)])
    row.valid = [valid, np.ones(91, dtype=bool)]
    assert overlap_rates([row]) == (1.0, 1.0, 1.0)


def test_overlap_counts_the_joint_partner_as_other():
    a = line_track()
    b = line_track(0.0, x0=20.0, y0=1.5)  # the partner's GT box, on a's predicted path
    modes = np.stack([at_pred_steps(a), at_pred_steps(b)])[None]  # [K=1, N=2, 16, 2]
    res = run([Row([a, b], [Group([0, 1], modes, [1.0])])])
    assert res["TYPE_VEHICLE_5/OverlapRate"] == 1.0


def test_intersection_area_matches_shapely():
    rng = np.random.default_rng(0)
    n = 3000

    def boxes():
        return box_corners(
            rng.uniform(0, 3, n),
            rng.uniform(0, 3, n),
            rng.uniform(-4, 4, n),
            rng.uniform(0.0, 5, n),
            rng.uniform(0.0, 2, n),
        )

    p, q = boxes(), boxes()
    expected = shapely.area(shapely.intersection(shapely.polygons(p), shapely.polygons(q)))
    np.testing.assert_allclose(convex_intersection_area(p, q), expected, atol=1e-9)
    # Identical boxes, and boxes touching along an edge (shifted by exactly the width).
    h = rng.uniform(-4, 4, n)
    ones = np.ones(n)
    a = box_corners(0 * ones, 0 * ones, h, 4 * ones, 2 * ones)
    b = box_corners(-2 * np.sin(h), 2 * np.cos(h), h, 4 * ones, 2 * ones)
    np.testing.assert_allclose(convex_intersection_area(a, a), 8.0)
    assert np.abs(convex_intersection_area(a, b)).max() < 1e-10


# ---------------------------------------------------------------------------------------
# Trajectory types and mAP
# ---------------------------------------------------------------------------------------


def test_classify_trajectory_type():
    right_u = path_track([(30, 0.0), (10, -math.pi / 2), (40, math.pi)])
    fast_start = line_track(0.3)
    fast_start[10, 5] = 3.0
    cases = {
        # Max speed 0.3 < 2 and displacement 0.3 m/s * 8 s = 2.4 m < 3.
        "stationary": (line_track(0.3), TrajectoryType.STATIONARY),
        "straight": (line_track(10.0), TrajectoryType.STRAIGHT),
        # Slow (1.5 < 2 m/s) but 12 m >= 3 m displacement: not stationary.
        "slow but far": (line_track(1.5), TrajectoryType.STRAIGHT),
        # 2.4 m < 3 m, but the current speed says 3 m/s >= 2: not stationary.
        "near but fast": (fast_start, TrajectoryType.STRAIGHT),
        # Heading +y from the start: rotated displacement (80, 0): straight.
        "straight rotated": (line_track(10.0, heading=math.pi / 2), TrajectoryType.STRAIGHT),
        # Heading stays 0 and the end is 3 m to the left (dy = 3 >= 2.5).
        "straight left": (
            path_track([(40, 0.0), (3, math.pi / 2), (37, 0.0)]),
            TrajectoryType.STRAIGHT_LEFT,
        ),
        "straight right": (
            path_track([(40, 0.0), (3, -math.pi / 2), (37, 0.0)]),
            TrajectoryType.STRAIGHT_RIGHT,
        ),
        # End (40, 40), heading pi/2: heading diff pi/2 >= pi/6, dy > 0, dx >= 0.
        "left turn": (path_track([(40, 0.0), (40, math.pi / 2)]), TrajectoryType.LEFT_TURN),
        "right turn": (path_track([(40, 0.0), (40, -math.pi / 2)]), TrajectoryType.RIGHT_TURN),
        # End (-10, 10), heading pi: dy > 0, dx < 0.
        "left u-turn": (
            path_track([(30, 0.0), (10, math.pi / 2), (40, math.pi)]),
            TrajectoryType.LEFT_U_TURN,
        ),
        "right u-turn": (right_u, TrajectoryType.RIGHT_U_TURN),
    }
    tracks = np.stack([tr for tr, _ in cases.values()])
    got = classify_trajectory_type(tracks, np.ones(tracks.shape[:2], dtype=bool))
    assert got.tolist() == [int(t) for _, t in cases.values()]


def test_classify_trajectory_type_uses_last_valid_state_and_needs_current():
    turn = path_track([(40, 0.0), (40, math.pi / 2)])  # turns left after step 50
    valid = np.ones((4, 91), dtype=bool)
    valid[0, 51:] = False  # last valid state 50: (40, 0), heading 0 -> straight
    valid[1, 10] = False  # invalid at the current step -> no type
    valid[2, 11:] = False  # nothing valid after the current step -> no type
    got = classify_trajectory_type(np.stack([turn] * 4), valid)
    assert got.tolist() == [TrajectoryType.STRAIGHT, -1, -1, TrajectoryType.LEFT_TURN]


def two_object_map(track_x: np.ndarray, track_y: np.ndarray, step: int = 5) -> float:
    """mAP of X (score 0.9, a miss) and Y (score 0.1, a hit).

    Same bucket: sorted (0.9 FP), (0.1 TP), 2 trajectories: p = [0, 1/2], r = [0, 1/2] ->
    AP = 1/2 * 1/2 = 0.25. Different buckets: AP 0 and AP 1 -> mAP 0.5.
    """
    rows = [
        single(track_x, [offset(track_x, dy=20.0)], [0.9]),
        Row([track_y], [Group([0], at_pred_steps(track_y)[None, None], [0.1])]),
    ]
    return run(rows)[f"TYPE_VEHICLE_{step}/mAP"]


def test_map_ties_put_false_positives_first():
    # Both straight; equal scores 0.5: the miss (FP) sorts before the hit (TP):
    # p = [0, 1/2], r = [0, 1/2] -> AP = 0.25 (TP first would give p = [1, 1/2], AP 0.5).
    a, b = line_track(), line_track(y0=50.0)
    rows = [single(a, [offset(a, dy=20.0)], [0.5]), single(b, [at_pred_steps(b)], [0.5])]
    assert run(rows)["TYPE_VEHICLE_5/mAP"] == approx(0.25)


def test_map_is_the_mean_over_non_empty_buckets():
    straight = line_track()
    turn = path_track([(40, 0.0), (40, math.pi / 2)])
    still = line_track(0.3)
    rows = [
        single(straight, [at_pred_steps(straight)], [0.5]),  # STRAIGHT: TP -> AP 1
        single(turn, [offset(turn, dy=20.0)], [0.5]),  # LEFT_TURN: FP -> AP 0
        single(still, [at_pred_steps(still)], [0.5]),  # STATIONARY: TP -> AP 1
    ]
    # (1 + 0 + 1) / 3 non-empty buckets (over all 8 buckets it would be 2/8).
    assert run(rows)["TYPE_VEHICLE_5/mAP"] == approx(2 / 3)


def test_map_merges_right_u_turn_into_right_turn_only():
    right = path_track([(40, 0.0), (40, -math.pi / 2)])
    right_u = path_track([(30, 0.0), (10, -math.pi / 2), (40, math.pi)])
    left = path_track([(40, 0.0), (40, math.pi / 2)])
    left_u = path_track([(30, 0.0), (10, math.pi / 2), (40, math.pi)])
    assert two_object_map(right, right_u) == approx(0.25)  # one bucket
    assert two_object_map(left, left_u) == approx(0.5)  # two buckets
    assert two_object_map(line_track(), line_track(y0=50.0)) == approx(0.25)
    assert two_object_map(line_track(), line_track(0.3)) == approx(0.5)


def test_map_bucket_comes_from_the_whole_track():
    # Y is straight up to step 50 and turns left after: at 3 s (step 40) its bucket is still
    # LEFT_TURN, apart from the straight X -> 0.5 (from the state at 3 s it would be 0.25).
    turn_late = path_track([(40, 0.0), (40, math.pi / 2)])
    assert two_object_map(line_track(y0=-50.0), turn_late, step=5) == approx(0.5)


def test_soft_map_drops_later_matching_modes():
    a, b = line_track(), line_track(y0=50.0)
    rows = [
        # A: mode 0 exact (0.9), mode 1 0.5 m off, also a hit (0.8).
        single(a, [at_pred_steps(a), offset(a, dy=0.5)], [0.9, 0.8]),
        # B: mode 0 exact (0.7), mode 1 a miss (0.05).
        single(b, [at_pred_steps(b), offset(b, dy=20.0)], [0.7, 0.05]),
    ]
    res = run(rows)
    # mAP samples: 0.9 TP, 0.8 FP, 0.7 TP, 0.05 FP; 2 trajectories:
    # p = [1, 1/2, 2/3, 1/2], r = [1/2, 1/2, 1, 1]. Backwards: highest (1/2, 1);
    # 2/3 > 1/2: += 1/2 * (1 - 1) = 0; 1 > 2/3: += 2/3 * (1 - 1/2) = 1/3; end += 1/2 * 1.
    assert res["TYPE_VEHICLE_5/mAP"] == approx(5 / 6)
    # soft: 0.8 dropped: 0.9 TP, 0.7 TP, 0.05 FP: p = [1, 1, 2/3], r = [1/2, 1, 1] -> AP 1.
    assert res["TYPE_VEHICLE_5/softmAP"] == approx(1.0)


# ---------------------------------------------------------------------------------------
# Joint predictions, quirks, errors
# ---------------------------------------------------------------------------------------


def test_joint_prediction_means_agents_and_needs_every_agent_to_hit():
    veh, ped = line_track(15.0), line_track(15.0, y0=30.0)
    # Lateral errors 1 m (vehicle) and 3 m (pedestrian), constant.
    modes = np.stack([offset(veh, dy=1.0), offset(ped, dy=3.0)])[None]
    res = run([Row([veh, ped], [Group([0, 1], modes, [1.0])], types=[VEHICLE, PEDESTRIAN])])
    # The object is a PEDESTRIAN (higher priority); no vehicle object at all.
    assert res["TYPE_VEHICLE_5/minADE"] == -1.0
    assert res["TYPE_PEDESTRIAN_5/minADE"] == approx(2.0)  # (1 + 3) / 2
    assert res["TYPE_PEDESTRIAN_5/minFDE"] == approx(2.0)
    assert res["TYPE_PEDESTRIAN_5/MissRate"] == 1.0  # pedestrian 3 > 1.0
    assert res["TYPE_PEDESTRIAN_9/MissRate"] == 1.0  # 3 > 1.8
    assert res["TYPE_PEDESTRIAN_15/MissRate"] == 0.0  # 1 <= 3 and 3 <= 3 (inclusive)


@pytest.mark.parametrize(
    ("types", "expected"),
    [
        # Priority UNSET < OTHER < VEHICLE < PEDESTRIAN < CYCLIST, not the enum value
        # (OTHER = 4 > VEHICLE = 1).
        ((VEHICLE, OTHER), "TYPE_VEHICLE"),
        ((CYCLIST, PEDESTRIAN), "TYPE_CYCLIST"),
    ],
)
def test_joint_object_type_is_the_highest_priority(types, expected):
    a, b = line_track(), line_track(y0=30.0)
    modes = np.stack([at_pred_steps(a), at_pred_steps(b)])[None]
    res = run([Row([a, b], [Group([0, 1], modes, [1.0])], types=list(types))])
    assert res[f"{expected}_5/minADE"] == 0.0
    assert sum(res[f"{t}_5/minADE"] == -1.0 for t in TYPES) == 2


def test_joint_trajectory_type_is_the_highest_priority():
    left = path_track([(40, 0.0), (3, math.pi / 2), (37, 0.0)])  # STRAIGHT_LEFT
    right = path_track([(40, 0.0), (3, -math.pi / 2), (37, 0.0)])  # STRAIGHT_RIGHT
    # Priority STRAIGHT_RIGHT (2) < STRAIGHT_LEFT (3), although the enum values are 3 and 2:
    # the joint object J (a hit at 0.1) is STRAIGHT_LEFT, the bucket of X (a miss at 0.9),
    # so one bucket: (0.9 FP), (0.1 TP) -> AP 0.25 (separate buckets would give 0.5).
    joint = np.stack([at_pred_steps(left), at_pred_steps(right)])[None]
    rows = [
        Row([left, right], [Group([0, 1], joint, [0.1])]),
        Row([left], [Group([0], offset(left, dy=20.0)[None, None], [0.9])]),
    ]
    assert run(rows)["TYPE_VEHICLE_5/mAP"] == approx(0.25)


def test_index_to_an_agent_without_valid_steps_is_scored_against_track_zero():
    tr = line_track()
    pred = offset(tr, dy=2.0)[None, None]  # 2 m off track 0
    row = Row([tr, line_track(y0=9.0)], [Group([1], pred, [1.0])], types=[VEHICLE, CYCLIST])
    row.valid = [np.ones(91, dtype=bool), np.zeros(91, dtype=bool)]
    # Agent 1 has no valid step, so it is no track: the op scores the prediction against
    # track 0 (a vehicle), 2 m off, instead of leaving it out.
    res = run([row])
    assert res["TYPE_VEHICLE_15/minADE"] == approx(2.0)
    assert res["TYPE_CYCLIST_15/minADE"] == -1.0


def test_invalid_inputs_raise():
    tr = line_track()
    inputs = make_inputs([single(tr, [at_pred_steps(tr)], [1.0])])
    bad = dict(inputs, prediction_trajectory=inputs["prediction_trajectory"][..., :15, :])
    with pytest.raises(ValueError, match="prediction_trajectory"):
        motion_metrics(**bad)
    bad = dict(
        inputs, prediction_ground_truth_indices=inputs["prediction_ground_truth_indices"] + 5
    )
    with pytest.raises(ValueError, match="outside"):
        motion_metrics(**bad)
    with pytest.raises(ValueError, match="object_type"):
        motion_metrics(**dict(inputs, object_type=inputs["object_type"] + 6))
    two = make_inputs([single(tr, [at_pred_steps(tr)], [1.0])] * 2)
    with pytest.raises(ValueError, match="scenario_id"):
        motion_metrics(**two, scenario_id=["a", "a"])
    row = single(tr, [at_pred_steps(tr)], [1.0], others=[line_track(y0=9.0)])
    with pytest.raises(ValueError, match="object ids"):
        motion_metrics(**make_inputs([row]), object_id=np.array([[7, 7]]))


# ---------------------------------------------------------------------------------------
# Pooled accumulation
# ---------------------------------------------------------------------------------------


def test_accumulator_pools_means_and_ranks_map_globally():
    p, q, r = line_track(15.0), line_track(15.0, y0=50.0), line_track(15.0, y0=-50.0)
    batch1 = make_inputs([single(p, [offset(p, dy=5.0)], [0.9])])  # ADE 5, miss
    batch2 = make_inputs(
        [single(q, [at_pred_steps(q)], [0.1]), single(r, [at_pred_steps(r)], [0.1])]
    )
    acc = MotionMetricsAccumulator()
    acc.add(**batch1, scenario_id=["p"])
    acc.add(**batch2, scenario_id=["q", "r"])
    res = acc.result()
    # Pooled over 3 objects: minADE (5 + 0 + 0) / 3 (per-batch mean would be 2.5).
    assert res["TYPE_VEHICLE_5/minADE"] == approx(5 / 3)
    assert res["TYPE_VEHICLE_5/MissRate"] == approx(1 / 3)
    # mAP, one bucket: 0.9 FP, 0.1 TP, 0.1 TP; 3 trajectories: p = [0, 1/2, 2/3],
    # r = [0, 1/3, 2/3]; the envelope is 2/3 up to recall 2/3: AP = 4/9 (per batch: 0 and 1).
    assert res["TYPE_VEHICLE_5/mAP"] == approx(4 / 9)
    with pytest.raises(ValueError, match="scenario_id"):
        acc.add(**batch1, scenario_id=["q"])


def random_batch(rng: np.random.Generator, B: int, K: int = 6, N: int = 2, A: int = 6):
    """Random scenes: straight and turning tracks, invalid steps, tied scores, all types."""
    gt = np.zeros((B, A, 91, 7))
    t = np.arange(91) * 0.1
    for b in range(B):
        for a in range(A):
            speed = rng.choice([0.2, 1.0, 5.0, 12.0])
            h = rng.uniform(-np.pi, np.pi) + rng.choice([0.0, 0.05, -0.05, 0.3]) * (t - 1.0)
            gt[b, a, :, 0] = rng.uniform(-15, 15) + np.cumsum(speed * np.cos(h)) * 0.1
            gt[b, a, :, 1] = rng.uniform(-15, 15) + np.cumsum(speed * np.sin(h)) * 0.1
            gt[b, a, :, 2:4] = rng.uniform(1, 5), rng.uniform(0.5, 2.2)
            gt[b, a, :, 4] = h
            gt[b, a, :, 5], gt[b, a, :, 6] = speed * np.cos(h), speed * np.sin(h)
    valid = rng.random((B, A, 91)) > 0.15
    gt[~valid] = -1.0
    idx = np.stack([rng.permutation(A)[: 3 * N].reshape(3, N) for _ in range(B)])
    mask = rng.random((B, 3, N)) > 0.2
    truth = gt[np.arange(B)[:, None, None], idx][:, :, None, :, 15::5, :2]
    pred = truth + rng.normal(0, 1.5, (B, 3, K, N, 16, 2))
    score = rng.choice([0.1, 0.2, 0.3, 0.5], (B, 3, K))
    otype = rng.choice([1, 1, 2, 3, 4], (B, A))
    return dict(
        prediction_trajectory=pred,
        prediction_score=score,
        ground_truth_trajectory=gt,
        ground_truth_is_valid=valid,
        prediction_ground_truth_indices=idx,
        prediction_ground_truth_indices_mask=mask,
        object_type=otype,
    )


@pytest.mark.parametrize(("K", "N"), [(6, 1), (8, 2)])
def test_accumulator_over_batches_equals_one_call_over_the_concatenation(K, N):
    rng = np.random.default_rng(K + N)
    b1, b2 = random_batch(rng, 4, K, N), random_batch(rng, 5, K, N)
    acc = MotionMetricsAccumulator()
    acc.add(**b1)
    acc.add(**b2)
    pooled = acc.result()
    whole = motion_metrics(**{k: np.concatenate([b1[k], b2[k]]) for k in b1})
    assert pooled.keys() == whole.keys()
    for key in whole:
        assert pooled[key] == pytest.approx(whole[key], abs=1e-6), key
    # Non-trivial data: some overlaps, misses and mAP values strictly between 0 and 1.
    assert whole["AVG/OverlapRate"] > 0.0 and 0.0 < whole["AVG/MissRate"] < 1.0
    assert 0.0 < whole["AVG/mAP"] < 1.0


# ---------------------------------------------------------------------------------------
# Config and table
# ---------------------------------------------------------------------------------------


def test_metrics_config_defaults_are_the_challenge_config():
    cfg = MetricsConfig()
    assert (cfg.track_steps_per_second, cfg.prediction_steps_per_second) == (10, 2)
    assert (cfg.track_history_samples, cfg.track_future_samples) == (10, 80)
    assert (cfg.speed_lower_bound, cfg.speed_upper_bound) == (1.4, 11.0)
    assert (cfg.speed_scale_lower, cfg.speed_scale_upper) == (0.5, 1.0)
    assert cfg.step_configurations == (
        StepConfig(5, 1.0, 2.0),
        StepConfig(9, 1.8, 3.6),
        StepConfig(15, 3.0, 6.0),
    )
    assert cfg.max_predictions == 6
    assert cfg.num_prediction_steps == 16 and cfg.current_step == 10
    assert cfg.prediction_track_steps.tolist() == list(range(15, 91, 5))
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.max_predictions = 8  # type: ignore[misc]
    with pytest.raises(ValueError):
        MetricsConfig(step_configurations=(StepConfig(16, 1.0, 2.0),))


def test_custom_config_steps_and_max_predictions():
    tr = line_track(15.0)
    cfg = MetricsConfig(step_configurations=(StepConfig(3, 0.5, 1.0),), max_predictions=1)
    # Only mode 0 (0.7 m off laterally, > 0.5) counts: a miss at step 3, ADE 0.7.
    res = run([single(tr, [offset(tr, dy=0.7), at_pred_steps(tr)], [0.5, 0.5])], config=cfg)
    assert res["TYPE_VEHICLE_3/MissRate"] == 1.0
    assert res["TYPE_VEHICLE_3/minADE"] == approx(0.7)
    assert "TYPE_VEHICLE_5/minADE" not in res


def test_format_table_lists_breakdowns_and_marks_missing_types():
    tr = line_track()
    text = format_table(run([single(tr, [at_pred_steps(tr)], [1.0])]))
    lines = text.splitlines()
    assert lines[0].split() == ["breakdown", *METRIC_NAMES]
    vehicle = next(line for line in lines if line.startswith("TYPE_VEHICLE_5 "))
    assert vehicle.split()[1:] == ["0.0000", "0.0000", "0.0000", "0.0000", "1.0000", "1.0000"]
    assert next(line for line in lines if line.startswith("TYPE_CYCLIST_15")).split()[1] == "n/a"
    assert lines[-1].startswith("AVG ")


# ---------------------------------------------------------------------------------------
# Import rules
# ---------------------------------------------------------------------------------------

EVALUATION_MODULES = (
    "motioncnn_model",
    "motioncnn_model.metrics",
    "motioncnn_model.metrics_config",
    "motioncnn_model.metrics_stats",
    "motioncnn_model.metrics_overlap",
    "motioncnn_model.metrics_average_precision",
    "motioncnn_model.evaluate",
    "motioncnn_model.submission",
)


def test_evaluation_modules_do_not_import_torch():
    # A fresh interpreter: this test process may have imported torch already.
    code = (
        "import importlib, sys\n"
        f"for name in {EVALUATION_MODULES!r}:\n"
        "    importlib.import_module(name)\n"
        "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.')))\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=False, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]", f"torch imported: {result.stdout.strip()}"


def test_cells_with_nothing_to_measure_are_marked_with_their_counts():
    """A cyclist whose 8 s ground truth is invalid: the op reports minFDE 0.0 at step 15
    (nothing measured) and averages it in; the table shows n/a, marks the averages that
    take it in, and gives the objects behind each cell. The numbers stay the op's."""
    from motioncnn_model.metrics import MotionMetricsAccumulator

    car, bike = line_track(), line_track(speed=4.0, y0=5.0)
    short = np.ones(91, bool)
    short[60:] = False  # the cyclist's last 3 s are invalid: nothing at 8 s
    rows = [
        single(car, [at_pred_steps(car)], [1.0]),
        Row(
            [bike],
            [Group([0], at_pred_steps(bike)[None, None], [1.0])],
            types=[CYCLIST],
            valid=[short],
        ),
    ]
    acc = MotionMetricsAccumulator()
    inputs = make_inputs(rows)
    inputs["object_id"] = np.arange(inputs["object_type"].size).reshape(inputs["object_type"].shape)
    acc.add(**inputs)
    results, counts = acc.result(), acc.counts()
    assert results == run(rows)  # the op's numbers, unchanged
    assert results["TYPE_CYCLIST_15/minFDE"] == 0.0 and counts["TYPE_CYCLIST_15/minFDE"] == 0
    assert counts["TYPE_CYCLIST_5/minFDE"] == 1 and counts["TYPE_VEHICLE_15/minFDE"] == 1
    text = format_table(results, counts)
    lines = text.splitlines()
    header = lines[0].split()
    cyclist = next(line for line in lines if line.startswith("TYPE_CYCLIST_15 ")).split()
    assert cyclist[header.index("minFDE")] == "n/a"
    avg15 = next(line for line in lines if line.startswith("AVG_15 ")).split()
    assert avg15[header.index("minFDE")].endswith("*")  # takes the cyclist's 0.0 in
    avg5 = next(line for line in lines if line.startswith("AVG_5 ")).split()
    assert not avg5[header.index("minFDE")].endswith("*")
    assert "objects behind each cell" in text
    block = lines[lines.index("objects behind each cell:") :]
    counted = next(line for line in block if line.startswith("TYPE_CYCLIST_15 ")).split()
    assert counted[header.index("minFDE")] == "0"
