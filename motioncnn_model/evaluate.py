"""Evaluate saved predictions on a converted store with the WOMD motion metrics.

The predictions are any model's, as :class:`~motioncnn_model.predictions.Predictions`
reads them (the ``.npz`` that ``motioncnn predict`` writes); nothing here imports a model.
:func:`evaluation_inputs` turns a store and such predictions into exactly the inputs of the
official ``motion_metrics`` op (one batch row per scenario, one prediction group per agent,
N = 1, 2 Hz subsampling ``[..., 4::5, :]``); :func:`evaluate` runs
:class:`~motioncnn_model.metrics.MotionMetricsAccumulator` over scenario batches, which
pools exactly as one op call over the whole store would. Predictions are matched to the
store's samples by ``(scenario_id, object_id)``, never by position; a store sample without a
prediction, or a prediction without a store sample, is an error.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from motioncnn_model.metrics import MetricsConfig, MotionMetricsAccumulator, format_table
from motioncnn_model.predictions import (
    PredictionMismatchError,
    Predictions,
    refuse_duplicate_samples,
    subsample_2hz,
)
from rasterkit.sample_index import SampleSource

__all__ = [
    "EvaluationPlan",
    "evaluate",
    "evaluation",
    "evaluation_inputs",
    "iter_evaluation_inputs",
    "load_report",
    "plan_evaluation",
    "report_table",
    "save_report",
]

#: Scenarios per metrics batch in :func:`evaluate` (about 330 KB of ground truth each).
DEFAULT_BATCH_SCENARIOS = 256
_SHOW = 5  # examples named in an error message


@dataclasses.dataclass(frozen=True)
class EvaluationPlan:
    """Which prediction row goes where in the op inputs.

    ``scenes`` are the store's global scene indices (one op batch row each) and
    ``sample_index`` / ``prediction_row`` are ``[B, M]`` (-1 for padding): the store sample
    and the prediction row of prediction group ``m`` of scene ``b``.
    """

    scenes: np.ndarray
    scenario_id: np.ndarray
    sample_index: np.ndarray
    prediction_row: np.ndarray
    agent_slot: np.ndarray

    @property
    def num_scenarios(self) -> int:
        """B, the number of scenarios evaluated."""
        return int(self.scenes.shape[0])

    @property
    def num_agents(self) -> int:
        """The number of predicted agents (prediction groups with a mask)."""
        return int((self.sample_index >= 0).sum())


def _describe(keys: Iterable[tuple[str, int]]) -> str:
    keys = list(keys)
    shown = ", ".join(f"(scenario {s!r}, object {o})" for s, o in keys[:_SHOW])
    more = f" and {len(keys) - _SHOW} more" if len(keys) > _SHOW else ""
    return shown + more


def plan_evaluation(
    store: SampleSource, predictions: Predictions | Mapping[str, Any] | str | os.PathLike[str]
) -> EvaluationPlan:
    """Match predictions to the store's samples by ``(scenario_id, object_id)`` and group
    them by scenario (the layout :func:`evaluation_inputs` fills).

    Raises:
        PredictionMismatchError: when a store sample has no prediction or a prediction has
            no store sample, or when a prediction's ``agent_type`` (if given) differs from
            the store's.
    """
    preds = Predictions.load(predictions)
    fields = store.sample_fields
    refuse_duplicate_samples(fields, "its samples cannot be matched to predictions")
    sample_keys = list(zip(fields["scenario_id"].tolist(), fields["object_id"].tolist()))
    rows = preds.row_index()
    store_keys = set(sample_keys)
    missing = [key for key in sample_keys if key not in rows]
    extra = [key for key in preds.ids() if key not in store_keys]
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"{len(missing)} store samples have no prediction: {_describe(missing)}")
        if extra:
            parts.append(f"{len(extra)} predictions match no store sample: {_describe(extra)}")
        raise PredictionMismatchError(
            f"predictions do not match the store ({len(preds)} predictions, "
            f"{len(sample_keys)} samples): " + "; ".join(parts)
        )
    pred_row = np.array([rows[key] for key in sample_keys], dtype=np.int64)
    if preds.agent_type is not None and len(pred_row):
        wrong = np.nonzero(preds.agent_type[pred_row] != fields["agent_type"].astype(np.int64))[0]
        if wrong.size:
            raise PredictionMismatchError(
                f"{wrong.size} predictions give an agent_type other than the store's: "
                + _describe(sample_keys[i] for i in wrong.tolist())
            )
    scene = fields["global_scene_index"].astype(np.int64)
    order = np.lexsort((np.arange(len(scene)), scene))  # by scene, then store order
    scenes, first, counts = np.unique(scene[order], return_index=True, return_counts=True)
    b, m = len(scenes), int(counts.max()) if len(counts) else 0
    sample_index = np.full((b, m), -1, dtype=np.int64)
    group = np.arange(len(order)) - np.repeat(first, counts)
    row_of = np.repeat(np.arange(b), counts)
    sample_index[row_of, group] = order
    prediction_row = np.where(sample_index >= 0, pred_row[np.maximum(sample_index, 0)], -1)
    agent_slot = np.where(
        sample_index >= 0, fields["agent_slot"].astype(np.int64)[np.maximum(sample_index, 0)], 0
    )
    scenario_id = fields["scenario_id"][order[first]] if b else np.zeros((0,), "U1")
    return EvaluationPlan(scenes, scenario_id, sample_index, prediction_row, agent_slot)


def _inputs_for(
    store: SampleSource, preds: Predictions, plan: EvaluationPlan, rows: slice
) -> dict[str, np.ndarray]:
    scenes = plan.scenes[rows]
    pred_row = plan.prediction_row[rows]
    b, m = pred_row.shape
    k = preds.num_modes
    gt = [store.get_scene(int(g)) for g in scenes.tolist()]
    mask = pred_row >= 0
    safe = np.maximum(pred_row, 0)
    trajectory = subsample_2hz(preds.trajectories_world[safe])  # [B, M, K, 16, 2]
    trajectory = np.where(mask[:, :, None, None, None], trajectory, np.float32(0.0))
    score = np.where(mask[:, :, None], preds.confidences[safe], np.float32(0.0))
    if b:
        gt_trajectory = np.stack([s["gt_trajectory"] for s in gt])
        gt_valid = np.stack([s["gt_valid"] for s in gt])
        object_type = np.stack([s["gt_object_type"] for s in gt]).astype(np.int64)
        object_id = np.stack([s["gt_object_id"] for s in gt]).astype(np.int64)
    else:
        a = 0
        gt_trajectory = np.zeros((0, a, 91, 7), np.float32)
        gt_valid = np.zeros((0, a, 91), bool)
        object_type = object_id = np.zeros((0, a), np.int64)
    return {
        "prediction_trajectory": trajectory.reshape(b, m, k, 1, 16, 2).astype(np.float32),
        "prediction_score": score.astype(np.float32),
        "ground_truth_trajectory": gt_trajectory.astype(np.float32),
        "ground_truth_is_valid": gt_valid.astype(bool),
        "prediction_ground_truth_indices": plan.agent_slot[rows].reshape(b, m, 1),
        "prediction_ground_truth_indices_mask": mask.reshape(b, m, 1),
        "object_type": object_type,
        "object_id": object_id,
        "scenario_id": np.array([s["scenario_id"] for s in gt], dtype=str)
        if b
        else np.zeros((0,), "U1"),
    }


def evaluation_inputs(
    store: SampleSource,
    predictions: Predictions | Mapping[str, Any] | str | os.PathLike[str],
    *,
    plan: EvaluationPlan | None = None,
    scenarios: slice | None = None,
) -> dict[str, np.ndarray]:
    """The inputs of the official ``motion_metrics`` op for a store and its predictions.

    ``motion_metrics(**evaluation_inputs(store, preds))`` evaluates every sample of the store.
    One batch row per scenario (B, in store scene order) and one prediction group per
    predicted agent (M = the most agents of a scenario; shorter rows are padded with a
    False mask), N = 1:

    * ``prediction_trajectory`` [B, M, K, 1, 16, 2]: ``trajectories_world[..., 4::5, :]``,
    * ``prediction_score`` [B, M, K]: ``confidences`` as given,
    * ``ground_truth_trajectory`` [B, A, 91, 7] and ``ground_truth_is_valid`` [B, A, 91]:
      the store's scene arrays (A = 128 agent slots),
    * ``prediction_ground_truth_indices`` [B, M, 1]: each sample's ``agent_slot``, and
      ``prediction_ground_truth_indices_mask`` [B, M, 1],
    * ``object_type`` [B, A] and ``object_id`` [B, A] from the scene, ``scenario_id`` [B].

    ``scenarios`` selects a slice of the B rows (as :func:`evaluate` does to bound memory);
    ``plan`` reuses a :func:`plan_evaluation` result.

    Raises:
        PredictionMismatchError: see :func:`plan_evaluation`.
    """
    preds = Predictions.load(predictions)
    plan = plan if plan is not None else plan_evaluation(store, preds)
    return _inputs_for(store, preds, plan, scenarios if scenarios is not None else slice(None))


def iter_evaluation_inputs(
    store: SampleSource,
    predictions: Predictions | Mapping[str, Any] | str | os.PathLike[str],
    batch_scenarios: int = DEFAULT_BATCH_SCENARIOS,
) -> Iterator[dict[str, np.ndarray]]:
    """:func:`evaluation_inputs` in batches of ``batch_scenarios`` scenarios (all matching
    is checked before the first batch)."""
    if batch_scenarios < 1:
        raise ValueError(f"batch_scenarios must be >= 1, got {batch_scenarios}")
    preds = Predictions.load(predictions)
    plan = plan_evaluation(store, preds)
    for start in range(0, plan.num_scenarios, batch_scenarios):
        yield _inputs_for(store, preds, plan, slice(start, start + batch_scenarios))


def evaluate(
    store: SampleSource,
    predictions: Predictions | Mapping[str, Any] | str | os.PathLike[str],
    config: MetricsConfig | None = None,
    *,
    batch_scenarios: int = DEFAULT_BATCH_SCENARIOS,
) -> dict[str, float]:
    """The WOMD motion metrics of ``predictions`` on every sample of ``store``.

    The scenarios go through a :class:`MotionMetricsAccumulator` in batches of
    ``batch_scenarios``, so memory stays bounded and the result equals one op call over
    the whole store (pooled means, globally ranked mAP). Keys as
    :func:`~motioncnn_model.metrics.motion_metrics`: ``TYPE_VEHICLE_5/minADE`` ... and the
    leaderboard-style averages ``AVG_{5,9,15}/...`` and ``AVG/...``.

    Raises:
        PredictionMismatchError: when predictions and store samples do not match one to one.
    """
    return evaluation(store, predictions, config, batch_scenarios=batch_scenarios).result()


def evaluation(
    store: SampleSource,
    predictions: Predictions | Mapping[str, Any] | str | os.PathLike[str],
    config: MetricsConfig | None = None,
    *,
    batch_scenarios: int = DEFAULT_BATCH_SCENARIOS,
) -> MotionMetricsAccumulator:
    """What :func:`evaluate` computes, as the accumulator itself: its ``result()`` are
    the metrics, its ``counts()`` the objects behind each cell (for the table)."""
    acc = MotionMetricsAccumulator(config)
    for batch in iter_evaluation_inputs(store, predictions, batch_scenarios):
        acc.add(**batch)
    return acc


def _json_number(value: float) -> float | None:
    return None if isinstance(value, float) and not math.isfinite(value) else value


def save_report(
    results: Mapping[str, float],
    path_json: str | os.PathLike[str],
    info: Mapping[str, Any] | None = None,
) -> Path:
    """Write an evaluation report as JSON: ``{"metrics": {...}, "info": {...}}``.

    ``info`` is free-form context (store, predictions file, counts); the metrics keep the
    result's key order. Returns the path written.
    """
    path = Path(path_json)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    doc: dict[str, Any] = {"metrics": {k: _json_number(float(v)) for k, v in results.items()}}
    if info is not None:
        doc["info"] = dict(info)
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


def load_report(path_json: str | os.PathLike[str]) -> dict[str, float]:
    """The metrics dict of a report written by :func:`save_report`."""
    doc = json.loads(Path(path_json).read_text())
    return {k: float(v) if v is not None else float("nan") for k, v in doc["metrics"].items()}


def report_table(results: Mapping[str, float], counts: Mapping[str, int] | None = None) -> str:
    """The terminal table of a result dict (one row per breakdown and average); with
    ``counts``, cells with nothing to measure are n/a and the counts follow."""
    return format_table(results, counts)
