"""Predictions as files: the per-sample arrays any model's predictions are, read,
checked and written.

:class:`Predictions` (:meth:`Predictions.load`) reads and checks a predictions file,
:func:`save_predictions` writes one (:data:`PREDICTION_KEYS`); :func:`duplicate_pairs`
and :func:`refuse_duplicate_samples` guard the ``(scenario_id, object_id)`` matching.

Specification: docs/model.md, "The predictions file" (the keys written: "Predict").
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from motioncnn_model.files import atomic_write, file_kind

__all__ = [
    "FUTURE_STEPS",
    "OPTIONAL_KEYS",
    "PREDICTION_KEYS",
    "REQUIRED_KEYS",
    "PredictionMismatchError",
    "Predictions",
    "duplicate_pairs",
    "refuse_duplicate_samples",
    "save_predictions",
    "subsample_2hz",
]

#: What :func:`motioncnn_model.predict.predict` returns and ``motioncnn predict`` writes.
PREDICTION_KEYS = (
    "confidences",
    "trajectories",
    "trajectories_world",
    "object_id",
    "scenario_id",
    "agent_type",
    "current_xy",
    "yaw",
    "index",
)
#: Future steps of a 10 Hz prediction (t = 0.1 .. 8.0 s).
FUTURE_STEPS = 80
#: Keys every predictions dict must have.
REQUIRED_KEYS: tuple[str, ...] = ("confidences", "trajectories_world", "object_id", "scenario_id")
#: Keys that are checked when present.
OPTIONAL_KEYS: tuple[str, ...] = ("trajectories", "agent_type")
_SHOW = 5  # examples named in an error message


def _as_str_ids(value: Any, name: str) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != 1:
        raise ValueError(f"predictions[{name!r}] must be 1-D, got shape {arr.shape}")
    if arr.dtype.kind == "S":
        return np.array([v.decode() for v in arr.tolist()], dtype=str)
    if arr.dtype.kind == "U":
        return arr
    if arr.dtype.kind in "OT" and all(isinstance(v, str) for v in arr.tolist()):
        return np.array(arr.tolist(), dtype=str) if arr.size else np.zeros((0,), "U1")
    raise ValueError(f"predictions[{name!r}] must hold strings, got dtype {arr.dtype}")


def _as_int_ids(value: Any, name: str) -> np.ndarray:
    arr = np.asarray(value)
    if arr.ndim != 1:
        raise ValueError(f"predictions[{name!r}] must be 1-D, got shape {arr.shape}")
    if arr.size and arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            raise ValueError(f"predictions[{name!r}] must hold integers")
    elif arr.size and arr.dtype.kind not in "iu":
        raise ValueError(f"predictions[{name!r}] must hold integers, got dtype {arr.dtype}")
    return arr.astype(np.int64)


def _trajectory_array(value: Any, name: str, n: int, k: int | None) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float32)
    want = f"(N={n}, K, {FUTURE_STEPS}, 2)" if k is None else f"({n}, {k}, {FUTURE_STEPS}, 2)"
    if arr.ndim != 4 or arr.shape[0] != n or arr.shape[2:] != (FUTURE_STEPS, 2):
        raise ValueError(f"predictions[{name!r}] has shape {arr.shape}, expected {want}")
    if k is not None and arr.shape[1] != k:
        raise ValueError(f"predictions[{name!r}] has shape {arr.shape}, expected {want}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"predictions[{name!r}] contains NaN or infinite values")
    return arr


@dataclasses.dataclass(frozen=True, eq=False)
class Predictions:
    """A validated predictions dict (see the module docstring for the keys).

    Build one with :meth:`load`, from a dict of arrays, an ``.npz`` path or another
    :class:`Predictions`. Arrays are normalised: ``confidences`` and the trajectories
    float32, ``object_id`` int64, ``scenario_id`` a numpy ``str`` array.
    """

    confidences: np.ndarray
    trajectories_world: np.ndarray
    object_id: np.ndarray
    scenario_id: np.ndarray
    trajectories: np.ndarray | None = None
    agent_type: np.ndarray | None = None
    extras: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)

    @classmethod
    def load(cls, source: Predictions | Mapping[str, Any] | str | os.PathLike[str]) -> Predictions:
        """Check and normalise predictions from a dict of arrays, an ``.npz`` path or an
        existing :class:`Predictions` (returned as is).

        Raises:
            ValueError: on a missing key, a wrong shape or dtype, non-finite values or the
                same ``(scenario_id, object_id)`` twice.
            FileNotFoundError: when the path does not exist.
        """
        if isinstance(source, Predictions):
            return source
        if isinstance(source, (str, os.PathLike)):
            path = os.fspath(source)
            kind = file_kind(path)
            if kind != "a NumPy .npz archive" and os.path.exists(path):
                raise ValueError(
                    f"{path}: {kind}, not predictions (the .npz that motioncnn predict -o writes)"
                )
            with np.load(path, allow_pickle=False) as data:
                source = {k: data[k] for k in data.files}
        if not isinstance(source, Mapping):
            raise TypeError(f"expected a dict of arrays or an .npz path, got {type(source)}")
        missing = [k for k in REQUIRED_KEYS if k not in source]
        if missing:
            raise ValueError(
                f"predictions lack {', '.join(missing)} (required: {', '.join(REQUIRED_KEYS)})"
            )
        conf = np.asarray(source["confidences"], dtype=np.float32)
        if conf.ndim != 2 or conf.shape[1] < 1:
            raise ValueError(f"predictions['confidences'] has shape {conf.shape}, expected (N, K)")
        if not np.all(np.isfinite(conf)):
            raise ValueError("predictions['confidences'] contains NaN or infinite values")
        n, k = conf.shape
        world = _trajectory_array(source["trajectories_world"], "trajectories_world", n, k)
        object_id = _as_int_ids(source["object_id"], "object_id")
        scenario_id = _as_str_ids(source["scenario_id"], "scenario_id")
        for name, arr in (("object_id", object_id), ("scenario_id", scenario_id)):
            if arr.shape[0] != n:
                raise ValueError(f"predictions[{name!r}] has {arr.shape[0]} rows, expected {n}")
        local = None
        if source.get("trajectories") is not None:
            local = _trajectory_array(source["trajectories"], "trajectories", n, k)
        agent_type = None
        if source.get("agent_type") is not None:
            agent_type = _as_int_ids(source["agent_type"], "agent_type")
            if agent_type.shape[0] != n:
                raise ValueError(f"predictions['agent_type'] has {agent_type.shape[0]} rows")
        preds = cls(
            confidences=conf,
            trajectories_world=world,
            object_id=object_id,
            scenario_id=scenario_id,
            trajectories=local,
            agent_type=agent_type,
            extras={
                k: np.asarray(v)
                for k, v in source.items()
                if k not in REQUIRED_KEYS and k not in OPTIONAL_KEYS
            },
        )
        preds._check_unique()
        return preds

    def __len__(self) -> int:
        return int(self.confidences.shape[0])

    @property
    def num_modes(self) -> int:
        """K, the number of modes per prediction."""
        return int(self.confidences.shape[1])

    def ids(self) -> list[tuple[str, int]]:
        """``(scenario_id, object_id)`` of every row, in row order."""
        return list(zip(self.scenario_id.tolist(), self.object_id.tolist()))

    def row_index(self) -> dict[tuple[str, int], int]:
        """Row of each ``(scenario_id, object_id)``."""
        return {key: i for i, key in enumerate(self.ids())}

    def _check_unique(self) -> None:
        dups = duplicate_pairs(self.ids())
        if dups:
            raise ValueError(
                f"{len(dups)} (scenario_id, object_id) pairs appear more than once in the "
                f"predictions, e.g. {dups[:_SHOW]}"
            )


def duplicate_pairs(keys: Sequence[tuple[str, int]]) -> list[tuple[str, int]]:
    """The (scenario_id, object_id) pairs of ``keys`` that appear more than once, each
    once, in order of first repetition: the same agent twice, which metrics, predictions
    and submissions (keyed on the pair) cannot tell apart."""
    seen: set[tuple[str, int]] = set()
    dups: dict[tuple[str, int], None] = {}
    for key in keys:
        if key in seen:
            dups[key] = None
        seen.add(key)
    return list(dups)


def refuse_duplicate_samples(fields: Mapping[str, np.ndarray], what: str) -> None:
    """Raise :class:`PredictionMismatchError` if samples ``fields`` (``scenario_id``,
    ``object_id``) hold one agent twice (e.g. a shard converted twice); ``what`` says
    what cannot go on, for the message."""
    keys = list(zip(fields["scenario_id"].tolist(), fields["object_id"].tolist()))
    dups = duplicate_pairs(keys)
    if dups:
        raise PredictionMismatchError(
            f"the input holds {len(dups)} (scenario_id, object_id) pairs more than once, "
            f"e.g. {dups[:_SHOW]} (the same scenes converted twice?): {what}"
        )


def subsample_2hz(trajectories: np.ndarray) -> np.ndarray:
    """The 16 points at 2 Hz (t = 0.5, 1.0, ..., 8.0 s) of 10 Hz futures ``[..., 80, 2]``.

    These are future indices 4, 9, ..., 79, i.e. track steps 15, 20, ..., 90.
    """
    arr = np.asarray(trajectories)
    if arr.shape[-2] != FUTURE_STEPS:
        raise ValueError(f"expected {FUTURE_STEPS} future steps, got shape {arr.shape}")
    return arr[..., 4::5, :]


class PredictionMismatchError(ValueError):
    """Predictions and store samples do not correspond one to one."""


def save_predictions(preds: dict[str, Any], path: str | os.PathLike[str]) -> None:
    """Write ``preds`` to ``path`` (``.npz``) atomically and durably."""
    path = os.fspath(path)
    if not path.endswith(".npz"):
        raise ValueError("predictions are written as .npz (the path must end in .npz)")
    atomic_write(path, lambda f: np.savez(f, **{k: np.asarray(v) for k, v in preds.items()}))
