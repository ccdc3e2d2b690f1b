"""Restructuring keeps stores byte-identical: digests of stores written today against
the digests of stores written by the code before the restructuring (commit 9b8efe4),
kept in ``data/store_digests.json``: the synthetic example and the real record, both
presets, both selections of the real record.

The digest covers every data file (path and bytes) and every ``zarr.json`` (canonical
JSON, wall-clock times masked, absolute paths cut to their base names). It leaves out
the commit markers of format 1 (``_COMPLETE``; a part's own ``zarr.json`` is its marker
now) and takes the root's layer list apart, because the reference preset's map layer
has its own name since (see docs/user-guide.md, "Older stores"). It also leaves out
exactly one attribute that the golden stores predate: ``manifest`` in each part
group's ``zarr.json`` (``parts/<name>/zarr.json``; the size and crc32c of the part's
other files, see docs/store-format.md), whose content follows from the data files
that the "data" digest covers; every other attribute and file is digested as before.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import pytest

from rasterkit.convert import ConvertOptions, convert
from rasterkit.presets import get_preset
from rasterkit.womd import write_example_dataset

GOLDEN = json.loads((Path(__file__).parent / "data" / "store_digests.json").read_text())

#: Attributes that hold a wall-clock time.
_TIMES = {"created", "modified", "finalized", "written"}
#: Files that are not part of the data or its description: the commit markers.
_MARKERS = {"_COMPLETE"}
#: The part attribute newer than the golden digests (checksums of the part's files).
_PART_MANIFEST = "manifest"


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
    base names, the root's layer list apart, the parts' ``manifest`` left out) and
    of the root's layer list."""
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
            elif _is_part_group(rel):
                doc["attributes"].pop(_PART_MANIFEST)
            meta.update(rel.encode() + b"\0" + json.dumps(doc, sort_keys=True).encode() + b"\0")
        else:
            data.update(rel.encode() + b"\0" + file.read_bytes() + b"\0")
    return {
        "data": data.hexdigest(),
        "meta": meta.hexdigest(),
        "layers": hashlib.sha256(json.dumps(layers, sort_keys=True).encode()).hexdigest(),
    }


def _is_part_group(rel: str) -> bool:
    """Whether ``rel`` is a part group's metadata, ``parts/<name>/zarr.json``."""
    bits = rel.split("/")
    return len(bits) == 3 and bits[0] == "parts" and bits[2] == "zarr.json"


def _convert(inputs: list[str], out: Path, preset: str, selection: str) -> dict[str, Any]:
    convert(inputs, str(out), ConvertOptions(spec=get_preset(preset), selection=selection))
    return store_digest(out)


def _layers_digest(layers: list[dict[str, Any]]) -> str:
    return hashlib.sha256(json.dumps(layers, sort_keys=True).encode()).hexdigest()


@pytest.fixture(scope="module")
def synthetic_shards(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    """The built-in example of ``rasterkit convert --example``."""
    root = tmp_path_factory.mktemp("example")
    return write_example_dataset(root, n_shards=2, scenarios_per_shard=4, seed=0)


@pytest.mark.parametrize("preset", ["motioncnn", "motioncnn-reference"])
def test_synthetic_example_store_is_unchanged(synthetic_shards, preset, tmp_path) -> None:
    got = _convert(synthetic_shards, tmp_path / "s.zarr", preset, "tracks_to_predict")
    want = GOLDEN[f"synthetic/{preset}/tracks_to_predict"]
    assert got["data"] == want["data"]
    assert got["meta"] == want["meta"]
    if preset == "motioncnn":
        assert got["layers"] == want["layers"]


@pytest.mark.real
@pytest.mark.parametrize("selection", ["tracks_to_predict", "all"])
@pytest.mark.parametrize("preset", ["motioncnn", "motioncnn-reference"])
def test_real_record_store_is_unchanged(real_record, preset, selection, tmp_path) -> None:
    got = _convert([str(real_record)], tmp_path / "r.zarr", preset, selection)
    want = GOLDEN[f"real/{preset}/{selection}"]
    assert got["data"] == want["data"]
    assert got["meta"] == want["meta"]
    if preset == "motioncnn":
        assert got["layers"] == want["layers"]
