"""`rasterkit upgrade`: a store of format 1 (each small field an array of its own, laid
out here by hand as docs/store-format.md of format 1 and the format-1 writer did) is
refused by the reader in one line that names the command, and reads after the upgrade
exactly as the store it was made from, verifies clean, and holds no format-1 file.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr
from click.testing import CliRunner
from zarr.codecs import ZstdCodec

from rasterkit import store as rks
from rasterkit.errors import StoreError
from rasterkit.store.format import SMALL_SAMPLE_FIELDS, SMALL_SCENE_FIELDS
from rasterkit_cli.rasterkit import main as cli


def _downgrade(path: Path, data: dict, manifest: bool) -> None:
    """Make the format-2 store at ``path`` a format-1 store of the same ``data``: per
    part one zarr array per small field (one zstd-3 chunk, strings as zarr's string
    type), no record arrays, a marker without record layouts (and without a manifest
    unless ``manifest``, as parts older than checksums), root version 1."""
    for name, (samples, scenes) in data.items():
        part = path / "parts" / name
        group = zarr.open_group(str(part), mode="r+")
        for k in (*SMALL_SAMPLE_FIELDS, *SMALL_SCENE_FIELDS):
            value = samples[k] if k in samples else scenes[k]
            arr = group.create_array(
                k,
                shape=value.shape,
                dtype=str if value.dtype.kind == "U" else value.dtype,
                chunks=(max(1, value.shape[0]), *value.shape[1:]),
                compressors=[ZstdCodec(level=3, checksum=False)],
                config={"write_empty_chunks": True},
            )
            arr[:] = value
        shutil.rmtree(part / "samples")
        shutil.rmtree(part / "scenes")
        meta = json.loads((part / "zarr.json").read_text())
        del meta["attributes"]["records"]
        if not manifest:
            del meta["attributes"]["manifest"]
        (part / "zarr.json").write_text(json.dumps(meta))
    root = json.loads((path / "zarr.json").read_text())
    root["attributes"]["format_version"] = 1
    (path / "zarr.json").write_text(json.dumps(root))


@pytest.mark.parametrize("manifest", [True, False], ids=["with-manifest", "without"])
def test_upgrade_of_a_format_1_store(tiny, tmp_path, manifest):
    path = tmp_path / "old.zarr"
    writer = tiny.new_store(path)
    data = tiny.write_parts(writer, {"00000": (2 * tiny.SHARD + 1, 3, 0), "00001": (4, 1, 1)})
    writer.finalize()
    want = rks.open_store(path)
    want_batch = want.get_batch(range(len(want)))
    want_scenes = [want.get_scene(g) for g in range(want.n_scenes)]
    _downgrade(path, data, manifest)
    with pytest.raises(StoreError, match=f"format version 1: .*`rasterkit upgrade {path}`"):
        rks.open_store(path)
    result = CliRunner().invoke(cli, ["upgrade", "-q", str(path)])
    assert result.exit_code == 0, result.output
    assert (
        result.output.strip()
        == f"{path}: upgraded to format 2: 2 of 2 parts rewritten (0 done before)"
    )
    store = rks.open_store(path)
    got = store.get_batch(range(len(store)))
    assert set(got) == set(want_batch)
    assert all(np.array_equal(got[k], want_batch[k]) for k in want_batch)
    for g, scene in enumerate(want_scenes):
        assert all(np.array_equal(store.get_scene(g)[k], v) for k, v in scene.items())
    report = rks.verify_store(str(path))
    assert report.ok and not report.notes, report.lines()
    left = {p.name for p in (path / "parts" / "00000").iterdir()}
    assert left == {"zarr.json", "raster", "samples", "scenes", "gt_trajectory", "gt_valid"}
    assert store.attrs["upgraded"]["from"] == 1
    again = CliRunner().invoke(cli, ["upgrade", str(path)])
    assert again.exit_code == 0 and "already format 2 (2 parts)" in again.output


def test_upgrade_killed_between_parts_is_continued(tiny, tmp_path, monkeypatch):
    from rasterkit.store import upgrade

    path = tmp_path / "old.zarr"
    writer = tiny.new_store(path)
    data = tiny.write_parts(writer, {"00000": (3, 1, 0), "00001": (4, 1, 1)})
    writer.finalize()
    want = rks.open_store(path).get_batch(range(7))
    _downgrade(path, data, manifest=True)
    real = upgrade._upgrade_part
    calls = []

    def dies_on_the_second(loc, info, dims):
        calls.append(info.name)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(loc, info, dims)

    monkeypatch.setattr(upgrade, "_upgrade_part", dies_on_the_second)
    with pytest.raises(KeyboardInterrupt):
        upgrade.upgrade_store(str(path))
    with pytest.raises(StoreError, match="format version 1"):
        rks.open_store(path)  # the root changes last
    monkeypatch.setattr(upgrade, "_upgrade_part", real)
    assert upgrade.upgrade_store(str(path)) == {"parts": 2, "upgraded": 1, "skipped": 1}
    got = rks.open_store(path).get_batch(range(7))
    assert all(np.array_equal(got[k], want[k]) for k in want)
    assert rks.verify_store(str(path)).ok


def test_upgrade_of_something_else_is_one_line(tmp_path):
    result = CliRunner().invoke(cli, ["upgrade", str(tmp_path / "none.zarr")])
    assert result.exit_code == 1 and "no rasterkit store there" in result.output
    assert "Traceback" not in result.output
