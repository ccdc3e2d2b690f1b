"""Waymo Open Motion Dataset motion-prediction metrics, in numpy, as the official op computes them.

:func:`motion_metrics` takes the inputs of the TF op ``py_metrics_ops.motion_metrics`` and
returns the metrics per object type and measurement step, plus averages;
:class:`MotionMetricsAccumulator` pools several batches as one op call over their
concatenation would; :func:`format_table` prints them. This module is the public API (it
re-exports the config and the enumerations). ``§N`` in this package cites section N of
the specification, ``MM 41-51``-style references lines of the official C++ source.

Specification: docs/metrics.md (code layout: its opening; differences from the op: "§10").
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from motioncnn_model.metrics_average_precision import (
    classify_trajectory_type,
    mean_average_precision,
)
from motioncnn_model.metrics_config import (
    METRIC_NAMES,
    REPORTED_OBJECT_TYPES,
    MetricsConfig,
    ObjectType,
    StepConfig,
    TrajectoryType,
    breakdown_names,
)
from motioncnn_model.metrics_stats import PooledStats, batch_stats

__all__ = [
    "METRIC_NAMES",
    "REPORTED_OBJECT_TYPES",
    "MetricsConfig",
    "MotionMetricsAccumulator",
    "ObjectType",
    "StepConfig",
    "TrajectoryType",
    "breakdown_names",
    "classify_trajectory_type",
    "format_table",
    "motion_metrics",
]

# Result name of each pooled mean of PooledStats.
_MEAN_METRICS = (
    ("minADE", "ade"),
    ("minFDE", "fde"),
    ("MissRate", "miss"),
    ("OverlapRate", "overlap"),
)


class MotionMetricsAccumulator:
    """Accumulates batches and computes the metrics as one op call over all of them would.

    Means are pooled over every object added and the mAP samples are ranked globally, so
    ``add(batch1); add(batch2); result()`` equals ``motion_metrics(concat(batch1, batch2))``
    (up to the order of double-precision sums). Averaging per-batch results would not.
    """

    def __init__(self, config: MetricsConfig | None = None) -> None:
        """Start empty, with ``config`` (default: the challenge config)."""
        self.config = config or MetricsConfig()
        self.reset()

    def reset(self) -> None:
        """Forget everything added."""
        self._stats = PooledStats(len(REPORTED_OBJECT_TYPES), len(self.config.step_configurations))
        self._scenario_ids: set[Any] = set()

    def add(
        self,
        prediction_trajectory: np.ndarray,
        prediction_score: np.ndarray,
        ground_truth_trajectory: np.ndarray,
        ground_truth_is_valid: np.ndarray,
        prediction_ground_truth_indices: np.ndarray,
        prediction_ground_truth_indices_mask: np.ndarray,
        object_type: np.ndarray,
        object_id: np.ndarray | None = None,
        scenario_id: Sequence[Any] | np.ndarray | None = None,
    ) -> None:
        """Add one batch; the arguments are those of :func:`motion_metrics`.

        Raises:
            ValueError: on inputs the op rejects (or aborts on), a scenario id already seen in
                this or an earlier batch, or duplicate object ids among a row's tracks.
        """
        new_ids: list[Any] = []
        if scenario_id is not None:
            new_ids = np.asarray(scenario_id).reshape(-1).tolist()
            seen = set(self._scenario_ids)
            for sid in new_ids:
                if sid in seen:
                    raise ValueError(
                        f"scenario_id {sid!r} appears twice; the op would merge the rows "
                        "into one scenario, which is not supported"
                    )
                seen.add(sid)
        stats = batch_stats(
            self.config,
            prediction_trajectory,
            prediction_score,
            ground_truth_trajectory,
            ground_truth_is_valid,
            prediction_ground_truth_indices,
            prediction_ground_truth_indices_mask,
            object_type,
            object_id,
            len(new_ids) if scenario_id is not None else None,
        )
        self._stats.merge(stats)
        self._scenario_ids.update(new_ids)

    def result(self) -> dict[str, float]:
        """The metrics of everything added (see :func:`motion_metrics` for the keys)."""
        return _finalize(self._stats, self.config)

    def counts(self) -> dict[str, int]:
        """The objects behind each breakdown cell of :meth:`result` (same keys, no
        averages): for minADE, minFDE, miss rate and overlap rate the objects measured
        at that step (valid ground truth there), for mAP and soft mAP the objects
        counted in the trajectory buckets (the recall denominators). A cell of a type
        with objects whose count is 0 had nothing to measure: the op reports 0.0 there
        (:func:`format_table` marks it n/a)."""
        stats = self._stats
        steps = [sc.measurement_step for sc in self.config.step_configurations]
        out: dict[str, int] = {}
        for ti, object_type in enumerate(REPORTED_OBJECT_TYPES):
            for si, step in enumerate(steps):
                prefix = f"{object_type.name}_{step}/"
                for metric, key in _MEAN_METRICS:
                    out[prefix + metric] = int(stats.counts[key][ti, si])
                for metric in ("mAP", "softmAP"):  # the objects counted in any bucket
                    out[prefix + metric] = int(stats.num_trajectories[ti, si].sum())
        return out


def motion_metrics(
    prediction_trajectory: np.ndarray,
    prediction_score: np.ndarray,
    ground_truth_trajectory: np.ndarray,
    ground_truth_is_valid: np.ndarray,
    prediction_ground_truth_indices: np.ndarray,
    prediction_ground_truth_indices_mask: np.ndarray,
    object_type: np.ndarray,
    object_id: np.ndarray | None = None,
    scenario_id: Sequence[Any] | np.ndarray | None = None,
    config: MetricsConfig | None = None,
) -> dict[str, float]:
    """Waymo motion metrics of one batch, as ``py_metrics_ops.motion_metrics`` (plus soft mAP).

    Args:
        prediction_trajectory: ``[B, M, K, N, 16, 2]`` predicted x, y at 2 Hz (track steps
            15, 20, ..., 90; from a 10 Hz future prediction take ``[..., 4::5, :]``).
        prediction_score: ``[B, M, K]`` raw mode scores (not normalized; they rank mAP samples
            across the whole dataset).
        ground_truth_trajectory: ``[B, A, 91, 7]`` x, y, length, width, heading, vx, vy.
        ground_truth_is_valid: ``[B, A, 91]``.
        prediction_ground_truth_indices: ``[B, M, N]`` agent index of each predicted agent.
        prediction_ground_truth_indices_mask: ``[B, M, N]``; a group with no masked agent is
            skipped.
        object_type: ``[B, A]`` :class:`ObjectType` values.
        object_id: ``[B, A]`` ids, unique among a row's tracks; default ``arange(A)``.
        scenario_id: ``[B]`` ids, which must be unique; default: each row its own scenario.
        config: default :class:`MetricsConfig` (the challenge config).

    Returns:
        A flat dict of Python floats. For each breakdown ``TYPE_{VEHICLE,PEDESTRIAN,CYCLIST}_
        {5,9,15}`` and each metric of :data:`METRIC_NAMES`: ``"TYPE_VEHICLE_5/minADE"`` etc. A
        type with no predicted object gets -1 for all its metrics; an empty accumulator gives
        0.0. Then leaderboard-style averages: ``"AVG_{step}/{metric}"`` = mean over the types
        that have predictions at that step, and ``"AVG/{metric}"`` = mean over all (type, step)
        entries of those types (-1 entries are never averaged in; 0.0 entries from empty
        accumulators are). An average with nothing to average is -1.

    Raises:
        ValueError: on inputs the op rejects or aborts on (shapes, agent indices out of range,
            predicted agent types outside 0..4, a row without any valid track), duplicate
            scenario ids, or duplicate object ids among a row's tracks.
    """
    acc = MotionMetricsAccumulator(config)
    acc.add(
        prediction_trajectory,
        prediction_score,
        ground_truth_trajectory,
        ground_truth_is_valid,
        prediction_ground_truth_indices,
        prediction_ground_truth_indices_mask,
        object_type,
        object_id,
        scenario_id,
    )
    return acc.result()


def _breakdown_values(stats: PooledStats, ti: int, si: int) -> dict[str, float]:
    """The metrics of one (type, step) cell with objects, rounded to float32 (§8)."""
    values = {}
    for metric, key in _MEAN_METRICS:
        count = stats.counts[key][ti, si]
        values[metric] = stats.sums[key][ti, si] / count if count else 0.0
    num_traj = stats.num_trajectories[ti, si]
    values["mAP"] = mean_average_precision(stats.samples.get((ti, si), []), num_traj)
    values["softmAP"] = mean_average_precision(stats.soft_samples.get((ti, si), []), num_traj)
    return {metric: float(np.float32(values[metric])) for metric in METRIC_NAMES}


def _finalize(stats: PooledStats, config: MetricsConfig) -> dict[str, float]:
    """The result dict from pooled statistics: the breakdowns, then the averages (§8)."""
    steps = [sc.measurement_step for sc in config.step_configurations]
    out: dict[str, float] = {}
    for ti, object_type in enumerate(REPORTED_OBJECT_TYPES):
        present = stats.num_objects[ti] > 0
        for si, step in enumerate(steps):
            prefix = f"{object_type.name}_{step}/"
            if not present:
                for metric in METRIC_NAMES:
                    out[prefix + metric] = -1.0
                continue
            for metric, value in _breakdown_values(stats, ti, si).items():
                out[prefix + metric] = value
    present_types = [
        t.name for ti, t in enumerate(REPORTED_OBJECT_TYPES) if stats.num_objects[ti] > 0
    ]
    for step in steps:
        for metric in METRIC_NAMES:
            vals = [out[f"{t}_{step}/{metric}"] for t in present_types]
            out[f"AVG_{step}/{metric}"] = float(np.mean(vals)) if vals else -1.0
    for metric in METRIC_NAMES:
        vals = [out[f"{t}_{s}/{metric}"] for t in present_types for s in steps]
        out[f"AVG/{metric}"] = float(np.mean(vals)) if vals else -1.0
    return out


def format_table(results: Mapping[str, float], counts: Mapping[str, int] | None = None) -> str:
    """A plain-text table of a result dict: one row per breakdown, one column per metric.

    Rows appear in the dict's order; a -1 (type with no predictions) is shown as ``n/a``.
    With ``counts`` (:meth:`MotionMetricsAccumulator.counts`), a cell that had nothing
    to measure (count 0; the op's 0.0) is ``n/a`` too, an average that took such a 0.0
    in is marked ``*``, and a second table gives the count behind each cell.
    """
    rows: dict[str, dict[str, float]] = {}
    metrics: list[str] = []
    for key, value in results.items():
        name, _, metric = key.rpartition("/")
        rows.setdefault(name, {})[metric] = value
        if metric not in metrics:
            metrics.append(metric)
    empty = _empty_cells(results, counts or {})
    texts: dict[str, dict[str, str]] = {}
    for name, values in rows.items():
        texts[name] = {}
        for metric, value in values.items():
            key = f"{name}/{metric}"
            if value == -1.0 or key in empty:
                texts[name][metric] = "n/a"
            else:
                starred = name.startswith("AVG") and _averages_empty(key, results, empty)
                texts[name][metric] = f"{value:.4f}" + ("*" if starred else "")
    lines = _grid(texts, metrics)
    if counts:
        lines.append("")
        lines.append(
            "n/a: nothing to measure (no object of the type with a valid ground truth at "
            "that step; the op's 0.0). * an average that takes such a 0.0 in, as the "
            "leaderboard's averages do (docs/metrics.md)"
        )
        lines.append("")
        lines.append("objects behind each cell:")
        count_texts = {
            name: {m: str(counts[f"{name}/{m}"]) for m in values if f"{name}/{m}" in counts}
            for name, values in rows.items()
            if any(f"{name}/{m}" in counts for m in values)
        }
        lines.extend(_grid(count_texts, metrics))
    return "\n".join(lines)


def _empty_cells(results: Mapping[str, float], counts: Mapping[str, int]) -> set[str]:
    """Breakdown cells of a type with objects whose count is 0 (the op's 0.0)."""
    return {k for k, n in counts.items() if n == 0 and results.get(k, -1.0) != -1.0}


def _averages_empty(key: str, results: Mapping[str, float], empty: set[str]) -> bool:
    """Whether the average ``key`` (``AVG/m`` or ``AVG_{step}/m``) takes an empty cell in."""
    name, _, metric = key.rpartition("/")
    step = name.partition("_")[2]
    return any(
        k.endswith(f"/{metric}") and (not step or k.rpartition("/")[0].endswith(f"_{step}"))
        for k in empty
    )


def _grid(texts: Mapping[str, Mapping[str, str]], metrics: list[str]) -> list[str]:
    """The lines of a table of cell texts (rows in order, one column per metric)."""
    name_width = max([len("breakdown"), *(len(n) for n in texts)])
    widths = [max(len(m), 8, *(len(t.get(m, "")) for t in texts.values())) for m in metrics]
    lines = [
        "  ".join(
            ["breakdown".ljust(name_width)]
            + [m.rjust(w) for m, w in zip(metrics, widths, strict=True)]
        )
    ]
    lines.append("-" * len(lines[0]))
    for name, cells in texts.items():
        row = [cells.get(m, "").rjust(w) for m, w in zip(metrics, widths, strict=True)]
        lines.append("  ".join([name.ljust(name_width), *row]))
    return lines
