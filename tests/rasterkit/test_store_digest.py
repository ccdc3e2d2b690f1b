"""Stores stay what they were: digests of stores written today against digests of
stores written by the code before format 2 (commit 62ded1a, format 1; its files matched
the digests of the stores of the code before the restructuring, commit 9b8efe4), kept
in ``data/store_digests.json``: the synthetic example and the real record, both presets,
both selections of the real record.

The formats differ in how a part stores its small fields (one array each in format 1,
two record arrays in format 2), so the digest covers what must not change in either:

* ``kept_files``: the files of the arrays both formats write the same (raster shards,
  the sharded ground truth, and their ``zarr.json``), path and bytes;
* ``fields``: every per-sample field and every scene as the store's reader returns them
  (dtype, shape, bytes);
* ``meta``: the root attributes and each part's attributes (canonical JSON, wall-clock
  times masked, absolute paths cut to their base names), less what names the format
  and the code (``format_version``, ``rasterkit_version``, ``zarr_version``) and what
  describes the files of one format (a part's ``manifest`` and ``records``, the
  ``bytes`` and ``files`` of the root's part entries);
* ``layers``: the root's layer list, apart (the reference preset's map layer has its
  own name since the older digests, see docs/user-guide.md, "Older stores").
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rasterkit.convert import ConvertOptions, convert
from rasterkit.presets import get_preset
from rasterkit.womd import write_example_dataset

GOLDEN = json.loads((Path(__file__).parent / "data" / "store_digests.json").read_text())

#: Attributes that hold a wall-clock time.
_TIMES = {"created", "modified", "finalized", "written"}
#: Root attributes that say which format and code wrote the store.
_ROOT_FORMAT = {"format_version", "rasterkit_version", "zarr_version", "upgraded"}
#: Part attributes that describe the files of one format (the bytes are digested).
_PART_FORMAT = {"manifest", "records", "rasterkit_version"}
#: Arrays whose metadata and bytes are the same in every format.
_KEPT_ARRAYS = ("raster", "gt_trajectory", "gt_valid")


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
    """The four digests of the module docstring of the store at ``path``."""
    from rasterkit.store import open_store
    from rasterkit.store.format import SCENE_FIELDS, SMALL_SAMPLE_FIELDS

    root = Path(path)
    store = open_store(path)
    kept, meta, content = hashlib.sha256(), hashlib.sha256(), hashlib.sha256()
    doc = _mask(json.loads((root / "zarr.json").read_bytes()))
    layers = doc["attributes"]["raster"].pop("layers")
    for k in _ROOT_FORMAT:
        doc["attributes"].pop(k, None)
    for entry in doc["attributes"]["parts"]:  # the part's size in files and bytes: format 2's
        entry.pop("bytes", None)
        entry.pop("files", None)
    meta.update(json.dumps(doc, sort_keys=True).encode())
    for part in store.parts:
        pdir = root / "parts" / part
        pdoc = _mask(json.loads((pdir / "zarr.json").read_bytes()))
        for k in _PART_FORMAT:
            pdoc["attributes"].pop(k, None)
        meta.update(part.encode() + json.dumps(pdoc, sort_keys=True).encode())
        for array in _KEPT_ARRAYS:
            for f in sorted((pdir / array).rglob("*")):
                if f.is_file():
                    kept.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes())
    fields = store.sample_fields
    for k in (*SMALL_SAMPLE_FIELDS, "scenario_id"):
        a = np.asarray(fields[k])
        blob = "\0".join(a.tolist()).encode() if a.dtype.kind == "U" else a.tobytes()
        content.update(f"{k} {a.dtype} {a.shape}".encode() + blob)
    for g in range(store.n_scenes):
        scene = store.get_scene(g)
        for k in SCENE_FIELDS:
            v = scene[k]
            blob = v.encode() if isinstance(v, str) else f"{v.dtype}".encode() + v.tobytes()
            content.update(k.encode() + blob)
    return {
        "kept_files": kept.hexdigest(),
        "fields": content.hexdigest(),
        "meta": meta.hexdigest(),
        "layers": _layers_digest(layers),
    }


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
    assert got["kept_files"] == want["kept_files"]
    assert got["fields"] == want["fields"]
    assert got["meta"] == want["meta"]
    if preset == "motioncnn":
        assert got["layers"] == want["layers"]


@pytest.mark.real
@pytest.mark.parametrize("selection", ["tracks_to_predict", "all"])
@pytest.mark.parametrize("preset", ["motioncnn", "motioncnn-reference"])
def test_real_record_store_is_unchanged(real_record, preset, selection, tmp_path) -> None:
    got = _convert([str(real_record)], tmp_path / "r.zarr", preset, selection)
    want = GOLDEN[f"real/{preset}/{selection}"]
    assert got["kept_files"] == want["kept_files"]
    assert got["fields"] == want["fields"]
    assert got["meta"] == want["meta"]
    if preset == "motioncnn":
        assert got["layers"] == want["layers"]
