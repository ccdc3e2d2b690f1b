"""The validation pass of training: the training loss, minADE and minFDE on held-out data.

These are quick training diagnostics over the 80 steps at 10 Hz, not the Waymo motion
metrics (those are :func:`motioncnn_model.evaluate.evaluate`). :func:`validation_sums`
returns sums and counts, so that DDP ranks can add theirs before
:func:`validation_metrics` divides.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch

from motioncnn_model.loader import BatchLoader
from motioncnn_model.loss import mixture_nll

__all__ = ["validation_metrics", "validation_sums"]


@torch.no_grad()
def validation_sums(
    model: torch.nn.Module,
    loader: BatchLoader,
    *,
    amp: bool = False,
    loss_normalize: str = "none",
) -> dict[str, torch.Tensor]:
    """Sums over ``loader``: ``loss`` (the training loss per sample), ``ade`` (minADE
    over valid steps), ``fde`` (minFDE at the last valid step), and the counts ``n`` and
    ``n_valid`` (samples with a valid future). Tensors on the loader's device, so that
    ranks can sum them before dividing. The model is in eval mode meanwhile."""
    was_training = model.training
    model.eval()
    dev = loader.device
    sums = {k: torch.zeros((), dtype=torch.float64, device=dev) for k in ("loss", "ade", "fde")}
    n = torch.zeros((), dtype=torch.float64, device=dev)
    n_valid = torch.zeros((), dtype=torch.float64, device=dev)
    loader.sampler.set_epoch(0, 0)
    for batch in loader:
        with torch.autocast(device_type=dev.type, dtype=torch.bfloat16, enabled=amp):
            logits, traj = model(batch["raster"])
        logits, traj = logits.float(), traj.float()
        gt, valid = batch["future_xy"], batch["future_valid"]
        nll = mixture_nll(logits, traj, gt, valid, normalize=loss_normalize, reduction="none")
        sums["loss"] += nll.sum().double()
        n += nll.shape[0]
        dist = torch.linalg.vector_norm(traj - gt[:, None], dim=-1)  # (B, K, T)
        count = valid.sum(-1)
        has = count > 0
        ade = (dist * valid[:, None]).sum(-1) / count.clamp(min=1)[:, None]
        steps = torch.arange(valid.shape[1], device=dev)
        last = torch.where(valid, steps, -1).amax(-1).clamp(min=0)
        fde = dist.gather(2, last[:, None, None].expand(-1, dist.shape[1], 1))[..., 0]
        sums["ade"] += ade.amin(-1)[has].sum().double()
        sums["fde"] += fde.amin(-1)[has].sum().double()
        n_valid += has.sum()
    model.train(was_training)
    return {**sums, "n": n, "n_valid": n_valid}


def validation_metrics(sums: Mapping[str, torch.Tensor]) -> dict[str, float]:
    """The means of :func:`validation_sums` output (summed over ranks): ``loss`` per
    sample, ``min_ade`` and ``min_fde`` per sample with a valid future, and ``n``."""
    n, nv = float(sums["n"]), float(sums["n_valid"])
    return {
        "loss": float(sums["loss"]) / max(n, 1.0),
        "min_ade": float(sums["ade"]) / max(nv, 1.0),
        "min_fde": float(sums["fde"]) / max(nv, 1.0),
        "n": int(n),
    }
