"""The model tests: timm is imported once, through the package's own import helper
(it works around a torchvision build that does not match torch)."""

from __future__ import annotations

import importlib.util

if importlib.util.find_spec("torch") and importlib.util.find_spec("timm"):
    from motioncnn_model.model import import_timm

    import_timm()
