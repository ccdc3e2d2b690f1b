"""The MotionCNN loss: NLL of a mixture of K unit-covariance 2-D Gaussians.

:func:`mixture_nll` is the loss; ``normalize="none"`` (the default, the authors' sum) or
``"valid_steps"``, and ``include_constant`` for the exact negative log-likelihood.

Specification: docs/model.md, "The loss".
"""

from __future__ import annotations

import math
from typing import Literal

import torch

__all__ = ["NORMALIZE", "REDUCTIONS", "mixture_nll"]

NORMALIZE = ("none", "valid_steps")
REDUCTIONS = ("mean", "sum", "none")
_LOG_2PI = math.log(2.0 * math.pi)


def mixture_nll(
    logits: torch.Tensor,
    trajectories: torch.Tensor,
    target: torch.Tensor,
    valid: torch.Tensor,
    *,
    normalize: Literal["none", "valid_steps"] = "none",
    reduction: Literal["mean", "sum", "none"] = "mean",
    include_constant: bool = False,
) -> torch.Tensor:
    """Negative log-likelihood of ``target`` under the predicted Gaussian mixture.

    Args:
        logits: confidence logits (B, K).
        trajectories: predicted positions (B, K, T, 2).
        target: ground-truth positions (B, T, 2), same frame and units.
        valid: (B, T) bool (or 0/1) validity of ``target``.
        normalize: ``"none"`` (default, the authors' sum over valid steps) or
            ``"valid_steps"`` (divide by the number of valid steps); see the module doc.
        reduction: ``"mean"`` over the batch (the authors'), ``"sum"`` or ``"none"``
            (per-sample values, shape (B,)).
        include_constant: add ``log(2 pi)`` per valid step (the full Gaussian NLL).

    Computed in the dtype of ``trajectories`` promoted to at least float32.
    """
    if normalize not in NORMALIZE:
        raise ValueError(f"normalize must be one of {NORMALIZE}, got {normalize!r}")
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {REDUCTIONS}, got {reduction!r}")
    if trajectories.ndim != 4 or trajectories.shape[-1] != 2:
        raise ValueError(f"trajectories must be (B, K, T, 2), got {tuple(trajectories.shape)}")
    b, k, t, _ = trajectories.shape
    if logits.shape != (b, k):
        raise ValueError(f"logits must be ({b}, {k}), got {tuple(logits.shape)}")
    if target.shape != (b, t, 2) or valid.shape != (b, t):
        raise ValueError(
            f"target must be ({b}, {t}, 2) and valid ({b}, {t}), got "
            f"{tuple(target.shape)} and {tuple(valid.shape)}"
        )
    dtype = torch.promote_types(trajectories.dtype, torch.float32)
    pred = trajectories.to(dtype)
    mask = valid.to(torch.bool)
    diff = torch.where(mask[:, None, :, None], target.to(dtype)[:, None] - pred, 0.0)
    sse = diff.square().sum(dim=(-1, -2))  # (B, K)
    loglik = -0.5 * sse
    n_valid = mask.sum(dim=-1).to(dtype)  # (B,)
    if include_constant:
        loglik = loglik - (n_valid * _LOG_2PI)[:, None]
    if normalize == "valid_steps":
        loglik = loglik / n_valid.clamp(min=1.0)[:, None]
    log_prior = torch.log_softmax(logits.to(dtype), dim=-1)
    nll = -torch.logsumexp(log_prior + loglik, dim=-1)  # (B,)
    if reduction == "mean":
        return nll.mean() if b else nll.sum()
    if reduction == "sum":
        return nll.sum()
    return nll
