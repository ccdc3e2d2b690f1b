"""A digest of a store that ignores what legitimately differs between two runs."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

#: Attributes that hold a wall-clock time.
_TIMES = {"created", "modified", "finalized", "written"}
#: Files that are not part of the data or its description: the commit markers.
_MARKERS = {"_COMPLETE"}


def _mask(value: Any, key: str = "") -> Any:
    if key in _TIMES:
        return "<time>"
    if isinstance(value, dict):
        return {k: _mask(v, k) for k, v in value.items()}
    if isinstance(value, list):
        return [_mask(v) for v in value]
    if isinstance(value, str) and os.path.isabs(value):
        return os.path.basename(value)
    return value


def store_digest(path: str | os.PathLike[str]) -> dict[str, str]:
    """sha256 of the store's data files (path and bytes), of its metadata (every
    zarr.json, canonical JSON with times masked and absolute paths cut to their
    base names, the root's layer list apart) and of the root's layer list."""
    root = Path(path)
    data, meta = hashlib.sha256(), hashlib.sha256()
    layers = None
    for file in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = file.relative_to(root).as_posix()
        if file.name in _MARKERS:
            continue
        if file.name == "zarr.json":
            doc = _mask(json.loads(file.read_bytes()))
            if rel == "zarr.json":
                layers = doc["attributes"]["raster"].pop("layers")
            meta.update(rel.encode() + b"\0" + json.dumps(doc, sort_keys=True).encode() + b"\0")
        else:
            data.update(rel.encode() + b"\0" + file.read_bytes() + b"\0")
    return {
        "data": data.hexdigest(),
        "meta": meta.hexdigest(),
        "layers": hashlib.sha256(json.dumps(layers, sort_keys=True).encode()).hexdigest(),
    }
