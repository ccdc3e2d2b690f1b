"""Checkpoints that survive a kill at any moment, RNG state capture, and every way
weights get into a model: a training checkpoint (:func:`load_model`), a weights file or
timm's ImageNet weights at the start of a run (:func:`load_weights`).

:func:`atomic_save` writes to a temporary file in the destination's directory, flushes
and fsyncs it, then ``os.replace``-s it over the destination and fsyncs the directory:
at every instant the destination is either the complete old file or the complete new
one (:func:`motioncnn_model.files.atomic_write`). The checkpoint's contents are
specified in docs/model.md ("Checkpoints").
"""

from __future__ import annotations

import os
import pickle
import random
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from motioncnn_model.config import TrainConfig
from motioncnn_model.files import atomic_link, atomic_write, atomic_write_bytes, file_kind
from motioncnn_model.model import MotionCNN, create_backbone

__all__ = [
    "CHECKPOINT_FORMAT",
    "atomic_link",  # from motioncnn_model.files, where it lives
    "atomic_save",
    "atomic_write_bytes",  # likewise
    "load_checkpoint",
    "load_model",
    "load_state_file",
    "load_weights",
    "rng_state",
    "set_rng_state",
]

CHECKPOINT_FORMAT = "motioncnn.checkpoint/1"


def atomic_save(obj: Any, path: str | os.PathLike[str]) -> None:
    """``torch.save(obj)`` to ``path`` atomically and durably (see the module doc)."""
    atomic_write(path, lambda f: torch.save(obj, f))


def rng_state() -> dict[str, Any]:
    """The state of every RNG training draws from: torch (CPU and CUDA), numpy's
    global generator and Python's :mod:`random`, as plain tensors/ints/lists."""
    np_state = np.random.get_state()  # noqa: NPY002 - the legacy global RNG is saved
    state: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {
            "name": str(np_state[0]),
            "key": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "python": _to_lists(random.getstate()),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _to_lists(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_to_lists(v) for v in value]
    return value


def _to_tuples(value: Any) -> Any:
    if isinstance(value, list):
        return tuple(_to_tuples(v) for v in value)
    return value


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore :func:`rng_state` output."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    key = n["key"].numpy().astype(np.uint32)
    np_state = (n["name"], key, n["pos"], n["has_gauss"], n["cached_gaussian"])
    np.random.set_state(np_state)  # noqa: NPY002
    random.setstate(_to_tuples(state["python"]))
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def load_checkpoint(
    path: str | os.PathLike[str], map_location: str | torch.device = "cpu"
) -> dict[str, Any]:
    """Load a training checkpoint (``weights_only``: no code runs on load). A file that
    is not one (not a torch file, truncated, another kind of object) is a
    ``ValueError`` saying so; a missing one is ``FileNotFoundError``."""
    try:
        ckpt = torch.load(os.fspath(path), map_location=map_location, weights_only=True)
    except (FileNotFoundError, IsADirectoryError, PermissionError):
        raise
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, OSError):
        raise ValueError(_not_a_checkpoint(path, file_kind(path))) from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(_not_a_checkpoint(path, "a PyTorch file of other content"))
    return ckpt


def _not_a_checkpoint(path: str | os.PathLike[str], kind: str) -> str:
    """The one line for a file that is not a checkpoint: what it is, what was expected."""
    return (
        f"{path}: {kind}, not a MotionCNN training checkpoint (the last.pt or best.pt "
        "that motioncnn train writes)"
    )


def load_model(
    path: str | os.PathLike[str], device: str | torch.device = "cpu"
) -> tuple[MotionCNN, TrainConfig]:
    """The model of a checkpoint (``last.pt``/``best.pt``), in eval mode on ``device``
    (its ``channel_names`` those it was trained on, where the checkpoint records them),
    and the options of the run that wrote it (e.g. ``model.transpose_hw``, the input
    convention; checkpoints of runs before the options were grouped load too)."""
    ckpt = load_checkpoint(path)
    model = MotionCNN(**ckpt["model_config"])
    model.load_state_dict(ckpt["model"])
    names = ckpt.get("channel_names")  # absent in checkpoints before it was recorded
    model.channel_names = [str(c) for c in names] if names is not None else None
    model.to(device).eval()
    return model, TrainConfig.from_dict(ckpt["config"])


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


def load_weights(
    model: MotionCNN,
    weights: str | os.PathLike[str] | None = None,
    *,
    pretrained: bool = False,
) -> MotionCNN:
    """Give a freshly built ``model`` its initial weights, and return it: those of the
    local file ``weights`` (see :func:`load_state_file`), else with ``pretrained`` timm's
    ImageNet weights (a download), else none (it keeps its random initialisation).

    A file of a full MotionCNN state dict (keys ``backbone.*`` and ``head.*``, e.g. a
    ``last.pt``) is loaded as is; any other is a timm backbone state dict, which timm
    adapts as it does its own pretrained weights: the stem to ``model.in_channels``
    input channels, the classifier dropped. The global RNG is left as it was, so a run
    draws the same random numbers with or without initial weights.
    """
    if weights is None and not pretrained:
        return model
    state = load_state_file(weights) if weights is not None else None
    if state is not None and any(k.startswith("backbone.") for k in state):
        model.load_state_dict(state, strict=True)
        return model
    overlay = {"pretrained_cfg_overlay": {"state_dict": state}} if state is not None else {}
    with torch.random.fork_rng(devices=[]):  # timm initialises before it loads
        loaded = create_backbone(
            model.backbone_name,
            model.in_channels,
            pretrained=True,
            **overlay,
            **model.backbone_kwargs,
        )
    model.backbone.load_state_dict(loaded.state_dict())
    return model
