"""MotionCNN model package: the model, its training, prediction and the WOMD metrics.

MotionCNN (Konev, Brodt, Sanakoyeu 2021) on rasterkit stores or TFRecord shards.
Importing this package is cheap (no torch); the submodules need torch and timm (the
``model`` extra), except the evaluation modules (metrics, evaluate, predictions,
submission), which need neither. Where to start:

* the model and its loss: :mod:`~motioncnn_model.model` (the architecture only),
  :mod:`~motioncnn_model.loss`; weights and checkpoints: :mod:`~motioncnn_model.checkpoint`;
* the data: :func:`motioncnn_model.inputs.open_dataset` (a
  :class:`~motioncnn_model.dataset.StoreDataset` or a
  :class:`~motioncnn_model.shard_dataset.ShardDataset`), :mod:`~motioncnn_model.sampler`,
  :mod:`~motioncnn_model.loader`;
* training: :class:`~motioncnn_model.config.TrainConfig` (frozen option groups,
  :data:`~motioncnn_model.config.PAPER_RECIPE`) and :class:`~motioncnn_model.train.Trainer`;
* prediction and evaluation: :mod:`~motioncnn_model.predict`,
  :mod:`~motioncnn_model.predictions` (the predictions file),
  :mod:`~motioncnn_model.evaluate`, :mod:`~motioncnn_model.metrics`,
  :mod:`~motioncnn_model.submission`.

Specification: docs/model.md (training, the loss, the loader, predict, submit) and
docs/metrics.md (the metrics).
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = [
    "BatchLoader",
    "EpochBatchSampler",
    "MotionCNN",
    "ShardDataset",
    "StoreDataset",
    "TrainConfig",
    "Trainer",
    "load_model",
    "mixture_nll",
]

_LAZY = {
    "BatchLoader": "motioncnn_model.loader",
    "EpochBatchSampler": "motioncnn_model.sampler",
    "StoreDataset": "motioncnn_model.dataset",
    "MotionCNN": "motioncnn_model.model",
    "ShardDataset": "motioncnn_model.shard_dataset",
    "TrainConfig": "motioncnn_model.config",
    "Trainer": "motioncnn_model.train",
    "load_model": "motioncnn_model.checkpoint",
    "mixture_nll": "motioncnn_model.loss",
}


def __getattr__(name: str) -> Any:
    """Import the public names on first use (keeps ``import motioncnn_model`` light)."""
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'motioncnn_model' has no attribute {name!r}")
