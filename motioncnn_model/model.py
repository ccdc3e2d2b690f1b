"""The MotionCNN network: a timm backbone and one linear layer (Konev et al. 2021).

``MotionCNN(backbone, in_channels)`` is the architecture only, randomly initialised (it
reads no file and downloads nothing); weights are loaded by
:mod:`motioncnn_model.checkpoint`. The network, its backbones and its weights are
specified in docs/model.md ("The network", "Backbones and pretrained weights").
"""

from __future__ import annotations

import contextlib
import difflib
import logging
import sys
from typing import Any

import torch
from torch import nn

__all__ = ["MotionCNN", "create_backbone", "import_timm", "resolve_backbone"]

log = logging.getLogger("motioncnn_model.model")

# Keeps the stand-in torchvision op schemas registered (see import_timm).
_TORCHVISION_STANDIN: Any = None
_TORCHVISION_OPS = (
    "nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor",
    "qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor",
)


def import_timm() -> Any:
    """Import and return :mod:`timm`.

    timm imports torchvision. A torchvision wheel built for another torch (e.g. a
    CUDA torchvision beside a CPU torch, as PyPI serves for Linux) fails to import
    with ``RuntimeError: operator torchvision::nms does not exist`` because its C++
    ops did not load. timm never calls those ops, so in that case the two missing op
    schemas are declared (without kernels) and the import is retried; torchvision's
    own detection ops stay unusable, nothing else changes.
    """
    global _TORCHVISION_STANDIN
    try:
        import timm

        return timm
    except RuntimeError as exc:
        if "torchvision::" not in str(exc):
            raise
        first_error = exc
    log.info(
        "torchvision does not match this torch (%s); declaring its missing op schemas so "
        "that timm imports (torchvision's detection ops stay unavailable)",
        first_error,
    )
    lib = torch.library.Library("torchvision", "FRAGMENT")
    for schema in _TORCHVISION_OPS:
        with contextlib.suppress(RuntimeError):  # already defined
            lib.define(schema)
    _TORCHVISION_STANDIN = lib
    for name in [m for m in sys.modules if m.split(".")[0] in ("torchvision", "timm")]:
        del sys.modules[name]
    import timm

    return timm


def resolve_backbone(name: str) -> str:
    """Check that ``name`` is a timm model (``arch`` or ``arch.tag``) and return it.

    Raises :class:`ValueError` with close matches when it is not.
    """
    timm = import_timm()
    arch = name.split(".", 1)[0]
    if not timm.is_model(arch):
        close = timm.list_models(f"*{arch}*")[:10]
        if not close:  # a typo: the spelling nearest the name
            close = difflib.get_close_matches(arch, timm.list_models(), n=5, cutoff=0.7)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        raise ValueError(f"unknown timm backbone {name!r}{hint}")
    return name


def create_backbone(name: str, in_channels: int, **kwargs: Any) -> nn.Module:
    """The timm model ``name`` for ``in_channels`` input channels, without its classifier
    (``num_classes=0``: it returns the globally pooled features); ``kwargs`` go to
    ``timm.create_model`` (``pretrained=True`` and a ``pretrained_cfg_overlay`` there
    load weights, which :mod:`motioncnn_model.checkpoint` does)."""
    return import_timm().create_model(name, in_chans=in_channels, num_classes=0, **kwargs)


class MotionCNN(nn.Module):
    """A timm backbone with one linear head for K trajectory modes.

    Args:
        backbone: a timm model name, e.g. ``"xception71"`` (paper) or ``"resnet18"``.
        in_channels: raster channels (25 for the MotionCNN rasters).
        n_modes: K, the number of predicted trajectories.
        n_steps: T, future steps per trajectory (80 = 8 s at 10 Hz).
        **backbone_kwargs: passed on to ``timm.create_model`` (e.g. ``drop_rate``).

    The forward pass takes float rasters (B, C, H, W) and returns ``(logits, traj)``:
    confidence logits (B, K) (apply softmax for probabilities) and trajectories
    (B, K, T, 2) in the agent frame.
    """

    def __init__(
        self,
        backbone: str,
        in_channels: int,
        n_modes: int = 6,
        n_steps: int = 80,
        **backbone_kwargs: Any,
    ) -> None:
        super().__init__()
        if in_channels < 1 or n_modes < 1 or n_steps < 1:
            raise ValueError("in_channels, n_modes and n_steps must be positive")
        name = resolve_backbone(backbone)
        self.backbone = create_backbone(name, in_channels, **backbone_kwargs)
        self.backbone_name = name
        #: The extra ``timm.create_model`` arguments of the backbone.
        self.backbone_kwargs = dict(backbone_kwargs)
        self.in_channels = int(in_channels)
        self.n_modes = int(n_modes)
        self.n_steps = int(n_steps)
        #: The input channels it was trained on (set from a checkpoint; None if unknown).
        self.channel_names: list[str] | None = None
        self.head = nn.Linear(self.backbone.num_features, n_modes + n_modes * n_steps * 2)

    @property
    def config(self) -> dict[str, Any]:
        """The constructor arguments that rebuild this architecture."""
        return {
            "backbone": self.backbone_name,
            "in_channels": self.in_channels,
            "n_modes": self.n_modes,
            "n_steps": self.n_steps,
        }

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rasters (B, C, H, W) float -> (logits (B, K), trajectories (B, K, T, 2))."""
        out = self.head(self.backbone(x))
        k = self.n_modes
        logits = out[:, :k]
        traj = out[:, k:].reshape(out.shape[0], k, self.n_steps, 2)
        return logits, traj
