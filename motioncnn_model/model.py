"""The MotionCNN network: a timm backbone and one linear layer (Konev et al. 2021).

``MotionCNN(backbone, in_channels)`` creates the timm model ``backbone`` with
``in_chans=in_channels`` and ``num_classes=0`` (so it returns the globally pooled
features), then one :class:`torch.nn.Linear` maps them to ``n_modes`` confidence
logits followed by ``n_modes * n_steps * 2`` coordinates, as in the paper.
:meth:`MotionCNN.forward` returns ``(logits (B, K), trajectories (B, K, T, 2))``; the
trajectories are in the agent frame, in metres, like the store's ``future_xy``.

Backbones: any timm name (``timm.list_models()``), with or without a pretrained tag;
``xception71`` (timm's ``xception71``, pretrained tag ``xception71.tf_in1k``, the
paper's best) and ``resnet18`` are tested.

Pretrained weights: ``pretrained=True`` lets timm download ImageNet weights (needs
network access; the first convolution is adapted to ``in_channels`` by timm). Without
network access, download the file elsewhere and pass ``weights=PATH`` (``.pth``,
``.pt``, ``.bin`` or ``.safetensors``): either a timm backbone state dict (3 input
channels are adapted to ``in_channels`` the same way, the classifier is dropped), or a
full MotionCNN state dict / training checkpoint (``last.pt``, ``best.pt``). The tests
use ``pretrained=False``: the machines they run on cannot download weights.
"""

from __future__ import annotations

import contextlib
import difflib
import logging
import os
import sys
from collections.abc import Mapping
from typing import Any

import torch
from torch import nn

__all__ = ["MotionCNN", "import_timm", "load_state_file", "resolve_backbone"]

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


def load_state_file(path: str | os.PathLike[str]) -> dict[str, torch.Tensor]:
    """Tensors of a weights file: a state dict saved by :func:`torch.save` (plain, or
    a training checkpoint with a ``model`` entry) or a ``.safetensors`` file."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"weights file not found: {path}")
    if path.endswith(".safetensors"):
        from safetensors.torch import load_file

        return dict(load_file(path))
    obj = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(obj, Mapping):
        for key in ("model", "state_dict", "model_state_dict"):
            inner = obj.get(key)
            if isinstance(inner, Mapping):
                obj = inner
                break
    if not isinstance(obj, Mapping) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"{path}: not a state dict of tensors")
    return {str(k): v for k, v in obj.items()}


class MotionCNN(nn.Module):
    """A timm backbone with one linear head for K trajectory modes.

    Args:
        backbone: a timm model name, e.g. ``"xception71"`` (paper) or ``"resnet18"``.
        in_channels: raster channels (25 for the MotionCNN rasters).
        n_modes: K, the number of predicted trajectories.
        n_steps: T, future steps per trajectory (80 = 8 s at 10 Hz).
        pretrained: let timm download ImageNet weights (needs network access).
        weights: a local weights file (see the module doc); overrides ``pretrained``.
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
        pretrained: bool = False,
        weights: str | os.PathLike[str] | None = None,
        **backbone_kwargs: Any,
    ) -> None:
        super().__init__()
        if in_channels < 1 or n_modes < 1 or n_steps < 1:
            raise ValueError("in_channels, n_modes and n_steps must be positive")
        timm = import_timm()
        name = resolve_backbone(backbone)
        state = load_state_file(weights) if weights is not None else None
        full = state is not None and any(k.startswith("backbone.") for k in state)
        kwargs: dict[str, Any] = dict(backbone_kwargs)
        if state is not None and not full:
            # A backbone state dict: timm adapts the stem to in_chans, drops the classifier.
            kwargs["pretrained_cfg_overlay"] = {"state_dict": state}
        self.backbone = timm.create_model(
            name,
            pretrained=bool(pretrained or (state is not None and not full)),
            in_chans=in_channels,
            num_classes=0,
            **kwargs,
        )
        self.backbone_name = name
        self.in_channels = int(in_channels)
        self.n_modes = int(n_modes)
        self.n_steps = int(n_steps)
        #: The input channels it was trained on (set from a checkpoint; None if unknown).
        self.channel_names: list[str] | None = None
        self.head = nn.Linear(self.backbone.num_features, n_modes + n_modes * n_steps * 2)
        if full and state is not None:
            self.load_state_dict(state, strict=True)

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
