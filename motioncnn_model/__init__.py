"""MotionCNN model package: the model, its training and the WOMD motion metrics.

MotionCNN (Konev, Brodt, Sanakoyeu 2021) on rasterkit stores. Importing this package is
cheap (no torch); the submodules need torch and timm (the ``model`` extra):

* :mod:`motioncnn_model.model` -- :class:`~motioncnn_model.model.MotionCNN`: a timm
  backbone (``num_classes=0``, pooled features) and one linear layer to K confidence
  logits and K x 80 x 2 coordinates (the architecture only: weights are loaded by
  :mod:`motioncnn_model.checkpoint`).
* :mod:`motioncnn_model.loss` -- :func:`~motioncnn_model.loss.mixture_nll`, the NLL of a
  mixture of unit-covariance Gaussians. Default ``normalize="none"``: the authors'
  unnormalised sum over valid steps (the objective behind the published numbers, and
  the true likelihood of the model); ``"valid_steps"`` divides by the number of valid
  steps (see the module doc for the trade-off).
* :mod:`motioncnn_model.dataset` -- :class:`~motioncnn_model.dataset.SampleDataset`, the
  dataset interface, and :class:`~motioncnn_model.dataset.StoreDataset` over one or
  several stores; :mod:`motioncnn_model.shard_dataset` --
  :class:`~motioncnn_model.shard_dataset.ShardDataset` over TFRecord shards, rasterized
  in the loader; :func:`motioncnn_model.inputs.open_dataset` opens either from paths.
* :mod:`motioncnn_model.sampler` -- :class:`~motioncnn_model.sampler.EpochBatchSampler`
  (seeded, epoch-aware, rank-split, resumable; scene-grouped for shards).
* :mod:`motioncnn_model.loader` -- :class:`~motioncnn_model.loader.BatchLoader` (uint8
  to the device, ``/255`` there; compressed chunks from the workers, or rasters drawn
  there: :mod:`motioncnn_model.transport`); :mod:`motioncnn_model.augment` -- the
  per-sample seeded draws and the frame augmentation of shard input.
* :mod:`motioncnn_model.config` -- :class:`~motioncnn_model.config.TrainConfig`, every
  training option declared once (help, default, whether a resume may change it) in
  frozen groups (data, model, optim, schedule, loop, augment, runtime), the paper's
  recipe :data:`~motioncnn_model.config.PAPER_RECIPE`, and the resume rules.
* :mod:`motioncnn_model.train` -- the paper's recipe as a resumable
  :class:`~motioncnn_model.train.Trainer` (``motioncnn train``); its step loop is
  :mod:`motioncnn_model.train_loop`, its records :mod:`motioncnn_model.run_log`, its
  validation pass :mod:`motioncnn_model.validation`.
* :mod:`motioncnn_model.distributed` -- torchrun's process group and the collectives of
  a DDP run.
* :mod:`motioncnn_model.checkpoint` -- atomic checkpoints, RNG state, and weights into a
  model: ``load_model`` (a checkpoint), ``load_weights`` (a weights file, timm's).
* :mod:`motioncnn_model.predict` -- per-sample predictions in the agent and world frames
  (``motioncnn predict``).
* :mod:`motioncnn_model.metrics` -- the Waymo motion metrics (numpy).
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
