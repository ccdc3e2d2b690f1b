"""Inference: per-sample confidences and trajectories in the agent and world frames.

:func:`predict` runs a model over stores or TFRecord shards and returns numpy arrays, one
row per sample (``motioncnn predict`` writes them with
:func:`motioncnn_model.predictions.save_predictions`); :func:`check_inputs_match` refuses
inputs the model was not trained on.

Specification: docs/model.md, "Predict".
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from motioncnn_model.augment import FrameAugment
from motioncnn_model.inputs import InputLike, open_dataset
from motioncnn_model.loader import BatchLoader, resolve_device
from motioncnn_model.predictions import refuse_duplicate_samples
from motioncnn_model.sampler import EpochBatchSampler
from rasterkit.frame import local_to_world
from rasterkit.reading import ConvertOptions

#: ``local_to_world`` lives in :mod:`rasterkit.frame`; it is here too, where predictions
#: are made world coordinates.
__all__ = ["local_to_world", "predict"]


def check_inputs_match(model: torch.nn.Module, channel_names: Sequence[str]) -> None:
    """Raise ``ValueError`` unless rasters of ``channel_names`` are what ``model`` takes:
    as many channels as its ``in_channels`` and, where the model knows them (from its
    checkpoint), the same channels in the same order."""
    names = list(channel_names)
    trained = getattr(model, "channel_names", None)
    if trained is not None and list(trained) != names:
        pairs = enumerate(zip(names, trained))
        differ = [f"{i}: {a!r} here, {b!r} trained" for i, (a, b) in pairs if a != b]
        detail = "; ".join(differ[:3]) or f"{len(names)} channels here, {len(trained)} trained"
        raise ValueError(
            f"the inputs' raster channels differ from those the model was trained on "
            f"({detail}): predict from inputs drawn with the run's preset and layers"
        )
    expected = getattr(model, "in_channels", None)
    if expected is not None and expected != len(names):
        raise ValueError(
            f"the inputs have {len(names)} raster channels, the model takes {expected}: "
            "predict from inputs drawn with the run's preset and layers"
        )


@torch.no_grad()
def predict(
    model: torch.nn.Module,
    stores: InputLike,
    batch_size: int = 64,
    device: str | torch.device = "auto",
    *,
    num_workers: int = 0,
    amp: bool | None = None,
    transpose_hw: bool = False,
    transport: str = "auto",
    shard_options: ConvertOptions | None = None,
    augment: FrameAugment | None = None,
) -> dict[str, np.ndarray]:
    """Predictions of ``model`` for every sample of ``stores`` (see the module doc): store
    paths, TFRecord shards (read with ``shard_options``, the conversion's options;
    default the default preset), or a dataset (:func:`motioncnn_model.inputs.open_dataset`).

    ``amp`` (bf16 autocast) defaults to on for CUDA; ``transpose_hw`` must match how the
    model was trained (a checkpoint's config says: ``load_model(...)[1]``). ``augment``
    (shard input only) predicts from moved frames (epoch 0 of its draws).
    """
    dataset = open_dataset(stores, shard_options, workers=max(1, num_workers))
    check_inputs_match(model, dataset.channel_names)
    refuse_duplicate_samples(dataset.fields, "their predictions could not be told apart")
    dev = resolve_device(device)
    use_amp = dev.type == "cuda" if amp is None else bool(amp)
    model = model.to(dev)
    was_training = model.training
    model.eval()
    sampler = EpochBatchSampler(
        len(dataset), batch_size, shuffle=False, drop_last=False, groups=dataset.sample_groups()
    )
    augment = augment or FrameAugment()
    loader = BatchLoader(
        dataset,
        sampler,
        device=dev,
        num_workers=num_workers,
        transport=transport,  # type: ignore[arg-type]
        transpose_hw=transpose_hw,
        channels_last=dev.type == "cuda",
        rotate_deg=augment.rotate_deg,
        shift_m=augment.shift_m,
        seed=augment.seed,
    )
    confs, trajs, idx, frames = [], [], [], []
    try:
        for batch in loader:
            with torch.autocast(device_type=dev.type, dtype=torch.bfloat16, enabled=use_amp):
                logits, traj = model(batch["raster"])
            confs.append(torch.softmax(logits.float(), dim=-1).cpu())
            trajs.append(traj.float().cpu())
            idx.append(batch["index"])
            frames.append((batch["current_xy"], batch["yaw"]))
    finally:
        loader.close()
        model.train(was_training)
    k = getattr(model, "n_modes", None)
    t = getattr(model, "n_steps", None)
    if confs:
        conf = torch.cat(confs).numpy()
        local = torch.cat(trajs).numpy()
        gidx = torch.cat(idx).numpy()
        c = torch.cat([f[0] for f in frames]).numpy()
        yaw = torch.cat([f[1] for f in frames]).numpy()
    else:
        conf = np.zeros((0, k or 0), np.float32)
        local = np.zeros((0, k or 0, t or 0, 2), np.float32)
        gidx = np.zeros((0,), np.int64)
        c, yaw = np.zeros((0, 2), np.float32), np.zeros((0,), np.float32)
    fields = dataset.fields
    meta = {name: fields[name][gidx] for name in ("object_id", "scenario_id", "agent_type")}
    return {
        "confidences": conf.astype(np.float32),
        "trajectories": local.astype(np.float32),
        "trajectories_world": local_to_world(local, c, yaw).astype(np.float32),
        **meta,
        "current_xy": c,
        "yaw": yaw,
        "index": gidx,
    }
