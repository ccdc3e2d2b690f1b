"""Checkpoints that survive a kill at any moment, RNG state capture, and model loading.

:func:`atomic_save` writes to a temporary file in the destination's directory, flushes
and fsyncs it, then ``os.replace``-s it over the destination and fsyncs the directory:
at every instant the destination is either the complete old file or the complete new
one (:func:`motioncnn_model.files.atomic_write`). :func:`~motioncnn_model.files.atomic_link`
makes ``best.pt`` share ``last.pt``'s file (a hard link, falling back to a copy), so
keeping the best checkpoint costs no second write.

A training checkpoint (see :mod:`motioncnn_model.train`) is a dict with ``model``
(state dict of the unwrapped model), ``model_config`` (:attr:`MotionCNN.config`),
``optimizer``, ``scheduler``, ``sampler`` (epoch and start batch), ``step``,
``rng`` (:func:`rng_state`; ``rng_ranks``: every DDP rank's), ``world_size``,
``config`` (the run's options, :meth:`~motioncnn_model.config.TrainConfig.to_dict`),
``best`` and ``format``. Everything in it loads with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import os
import pickle
import random
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from motioncnn_model.files import atomic_link, atomic_write, atomic_write_bytes, file_kind
from motioncnn_model.model import MotionCNN

__all__ = [
    "CHECKPOINT_FORMAT",
    "atomic_link",  # from motioncnn_model.files, where it lives
    "atomic_save",
    "atomic_write_bytes",  # likewise
    "load_checkpoint",
    "load_model",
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
) -> tuple[MotionCNN, dict[str, Any]]:
    """The model of a checkpoint (``last.pt``/``best.pt``), in eval mode on ``device``
    (its ``channel_names`` those it was trained on, where the checkpoint records them),
    and the checkpoint's run config (e.g. ``transpose_hw``, the input convention)."""
    ckpt = load_checkpoint(path)
    model = MotionCNN(**ckpt["model_config"], pretrained=False)
    model.load_state_dict(ckpt["model"])
    names = ckpt.get("channel_names")  # absent in checkpoints before it was recorded
    model.channel_names = [str(c) for c in names] if names is not None else None
    model.to(device).eval()
    return model, dict(ckpt.get("config") or {})
