"""Damaged stores: every kind of damage is an error on open or read, never zeros or a
smaller store, `rasterkit info`/`show` say so in one line, and `rasterkit verify`
reports it.

Damage kinds: a missing chunk of each small array and of a raster shard, corrupt chunk
bytes, a truncated array or part ``zarr.json``, a deleted part ``zarr.json`` (the
commit marker), a deleted part directory, an unexpected extra part, edited root
attributes. Also: a clean store verifies clean, a store written before the manifest
verifies presence and decoding, an unfinished store opens with a warning, the
object-store path (``memory://``) lists each part once, and ``--resume`` repairs a
lost part.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path

import fsspec
import numpy as np
import pytest
from click.testing import CliRunner, Result

from rasterkit import store as rks
from rasterkit.store import DamagedStoreError, UnfinalizedStoreWarning, verify_store
from rasterkit.store.checks import chunk_keys, expected_files
from rasterkit.store.format import PartInfo
from rasterkit.store.location import Location
from rasterkit.store.verify import MANIFEST_KEY, manifest_entry
from rasterkit_cli.rasterkit import main as cli

SMALL_ARRAYS = [k for k in rks.SCHEMA if k != "raster"]


@pytest.fixture
def parts(tiny) -> dict[str, tuple[int, int, int]]:
    """The parts {name: (n, s, seed)} of the stores here: part 00000 has three raster
    shards (the last one partial), part 00001 one."""
    return {"00000": (2 * tiny.SHARD + 3, 3, 0), "00001": (5, 2, 1)}


@pytest.fixture
def store_path(parts, tiny, tmp_path: Path) -> Path:
    """A finalized store of two parts."""
    path = tmp_path / "d.zarr"
    writer = tiny.new_store(path)
    tiny.write_parts(writer, parts)
    writer.finalize()
    return path


@pytest.fixture
def chunk_file(tiny, parts) -> Callable[..., Path]:
    """``chunk_file(path, part, field, k=0)``, for the stores of ``parts``."""

    def chunk(path: Path, part: str, field: str, k: int = 0) -> Path:
        """Chunk (or shard) number ``k`` of array ``field`` of ``part``."""
        n, s, _ = parts[part]
        keys = chunk_keys(field, n if rks.SCHEMA[field].level == "sample" else s, tiny.SHARD)
        return path / "parts" / part / field / keys[k]

    return chunk


def run_cli(*args: str) -> Result:
    """``rasterkit ARGS...`` in this process."""
    return CliRunner().invoke(cli, list(args))


def assert_one_line_error(result: Result, *words: str) -> str:
    """The command failed with exit code 1 and one ``Error:`` line holding ``words``."""
    assert result.exit_code == 1, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exception
    assert "Traceback" not in result.output
    errors = [line for line in result.output.splitlines() if line.startswith("Error:")]
    assert len(errors) == 1, result.output
    for word in words:
        assert word in errors[0], (word, errors[0])
    return errors[0]


def assert_info_and_show_fail(path: Path, *words: str, index: int = 0) -> None:
    """``info`` and ``show`` of sample ``index`` both fail in one line holding ``words``."""
    assert_one_line_error(run_cli("info", str(path)), *words)
    png = str(path.parent / "s.png")
    assert_one_line_error(run_cli("show", str(path), str(index), "-o", png), *words)


def problems(path: Path) -> list[str]:
    """The problem lines of verifying the (damaged) store at ``path``."""
    report = verify_store(str(path))
    assert not report.ok
    return [str(p) for p in report.problems]


def cut(file: Path, keep: float = 0.5) -> None:
    """Truncate ``file`` to ``keep`` of its size."""
    data = file.read_bytes()
    file.write_bytes(data[: int(len(data) * keep)])


# ----------------------------------------------------------------- manifest


def test_manifest_lists_every_file_of_each_part(parts, tiny, store_path):
    loc = Location(str(store_path))
    for name, (n, s, _) in parts.items():
        meta = json.loads((store_path / "parts" / name / "zarr.json").read_text())
        manifest = meta["attributes"][MANIFEST_KEY]
        assert manifest["checksum"] == "crc32c"
        on_disk = loc.file_sizes(f"parts/{name}")
        del on_disk["zarr.json"]
        assert set(manifest["files"]) == set(on_disk)
        assert sorted(manifest["files"]) == sorted(expected_files(PartInfo(name, n, s), tiny.SHARD))
        for key, entry in manifest["files"].items():
            assert entry == manifest_entry((store_path / "parts" / name / key).read_bytes())


def test_clean_store_verifies_clean(parts, tiny, store_path):
    report = verify_store(str(store_path))
    assert report.ok and not report.notes and not report.unchecksummed
    assert report.parts == 2 and report.samples == sum(p[0] for p in parts.values())
    assert report.files == sum(
        len(expected_files(PartInfo(k, *v[:2]), tiny.SHARD)) for k, v in parts.items()
    )
    result = run_cli("verify", str(store_path))
    assert result.exit_code == 0, result.output
    assert result.output.splitlines() == [report.summary()]
    assert report.summary().startswith(f"{store_path}: OK: 2 parts, ")
    assert "crc32c of every file" in report.summary()
    as_json = json.loads(run_cli("verify", "--json", str(store_path)).output)
    assert as_json["ok"] and as_json["problems"] == []


# ------------------------------------------------------------ missing chunks


@pytest.mark.parametrize("field", SMALL_ARRAYS)
def test_missing_chunk_of_a_small_array(chunk_file, store_path, field):
    chunk = chunk_file(store_path, "00000", field)
    chunk.unlink()
    key = chunk.relative_to(store_path).as_posix()
    store = rks.open_store(store_path)  # open stays cheap: parts are checked when read
    for read in (lambda: store[0], lambda: store.sample_fields, lambda: store.get_scene(0)):
        with pytest.raises(DamagedStoreError, match=f"part 00000: array {field}: .*{key}"):
            read()
    assert store[len(store) - 1]["part"] == "00001"  # the other part reads
    assert problems(store_path) == [f"{key}: missing (chunk of array {field})"]
    assert_info_and_show_fail(store_path, field, "00000", key)
    verify = run_cli("verify", "-q", str(store_path))
    assert verify.exit_code == 1
    assert verify.output.splitlines()[0] == f"{key}: missing (chunk of array {field})"
    assert verify.output.splitlines()[-1].startswith(f"{store_path}: DAMAGED: 1 problem in part")


@pytest.mark.parametrize("fast", [True, False], ids=["direct", "zarr"])
def test_missing_raster_shard(chunk_file, tiny, store_path, fast):
    shard = chunk_file(store_path, "00000", "raster", 1)
    shard.unlink()
    key = shard.relative_to(store_path).as_posix()
    store = rks.open_store(store_path, fast=fast)
    with pytest.raises(
        DamagedStoreError, match=f"array raster: chunk c/1/0/0/0 is missing .*{key}"
    ):
        store.get_raster(tiny.SHARD)  # zarr alone would return zeros here
    assert problems(store_path) == [f"{key}: missing (chunk of array raster)"]
    assert_info_and_show_fail(store_path, "raster", key)


# --------------------------------------------------------- corrupt contents


@pytest.mark.parametrize("field", ["future_xy", "object_id", "scenario_id", "gt_trajectory"])
def test_corrupt_chunk_bytes_of_a_small_array(chunk_file, store_path, field):
    chunk = chunk_file(store_path, "00000", field)
    chunk.write_bytes(b"\x07" * chunk.stat().st_size)  # same size, other bytes
    key = chunk.relative_to(store_path).as_posix()
    store = rks.open_store(store_path)
    with pytest.raises(DamagedStoreError, match=f"parts/00000/{field} does not decode"):
        store.get_scene(0) if field == "gt_trajectory" else store[0]
    [problem] = problems(store_path)
    assert problem.startswith(f"{key}: checksum mismatch: crc32c ")
    if field != "gt_trajectory":  # info reads the small fields, not the ground truth
        assert_one_line_error(run_cli("info", str(store_path)), field, "does not decode")


def test_corrupt_raster_chunk(chunk_file, store_path):
    shard = chunk_file(store_path, "00000", "raster", 0)
    blob = bytearray(shard.read_bytes())
    blob[:8] = b"\x07" * 8  # the first sample's zstd frame header; the index stays intact
    shard.write_bytes(bytes(blob))
    key = shard.relative_to(store_path).as_posix()
    store = rks.open_store(store_path)
    with pytest.raises(DamagedStoreError, match=f"{key} \\(sample 0\\) does not decode"):
        store.get_raster(0)
    store.get_raster(1)  # the other samples of the shard read
    [problem] = problems(store_path)
    assert problem.startswith(f"{key}: checksum mismatch")
    png = str(store_path.parent / "s.png")
    assert_one_line_error(run_cli("show", str(store_path), "0", "-o", png), key, "does not decode")


def test_flipped_bit_is_found_by_verify(chunk_file, store_path):
    """Chunks without an inner checksum may decode after a bit flip: verify finds it."""
    chunk = chunk_file(store_path, "00001", "object_id")
    blob = bytearray(chunk.read_bytes())
    blob[len(blob) // 2] ^= 0x01
    chunk.write_bytes(bytes(blob))
    [problem] = problems(store_path)
    assert problem.startswith("parts/00001/object_id/c/0: checksum mismatch")


def test_truncated_raster_shard(chunk_file, store_path):
    shard = chunk_file(store_path, "00001", "raster", 0)
    cut(shard, 0.01)
    key = shard.relative_to(store_path).as_posix()
    with pytest.raises(DamagedStoreError, match="truncated"):
        rks.open_store(store_path).get_raster(-1)
    [problem] = problems(store_path)
    assert problem.startswith(f"{key}: {shard.stat().st_size} bytes, the manifest records ")


@pytest.mark.parametrize("field", ["future_xy", "scenario_id", "raster"])
def test_truncated_array_metadata(store_path, field):
    meta = store_path / "parts" / "00000" / field / "zarr.json"
    cut(meta)
    key = meta.relative_to(store_path).as_posix()
    store = rks.open_store(store_path)
    with pytest.raises(DamagedStoreError, match=f"{key} is unreadable"):
        store[0]
    [problem] = problems(store_path)
    assert problem.startswith(f"{key}: {meta.stat().st_size} bytes, the manifest records ")
    assert_info_and_show_fail(store_path, key, "unreadable")


# ------------------------------------------------------------- whole parts


PART_DAMAGE: dict[str, tuple[Callable[[Path], None], str]] = {
    "truncated-marker": (
        lambda p: cut(p / "parts" / "00001" / "zarr.json"),
        "its parts/00001/zarr.json is unreadable (truncated or corrupt)",
    ),
    "deleted-marker": (
        lambda p: (p / "parts" / "00001" / "zarr.json").unlink(),
        "its parts/00001/zarr.json (the commit marker) is missing",
    ),
    "deleted-directory": (
        lambda p: shutil.rmtree(p / "parts" / "00001"),
        "no parts/00001 directory",
    ),
}


@pytest.mark.parametrize("kind", list(PART_DAMAGE))
def test_lost_part_fails_to_open(parts, store_path, kind):
    damage, why = PART_DAMAGE[kind]
    damage(store_path)
    n, s, _ = parts["00001"]
    with pytest.raises(DamagedStoreError) as err:
        rks.open_store(store_path)
    message = str(err.value)
    assert f"part 00001 ({n} samples, {s} scenes) is recorded but not on storage: {why}" in message
    assert "--resume" in message and "rasterkit verify" in message and "\n" not in message
    assert problems(store_path) == [
        f"parts/00001: part 00001 ({n} samples, {s} scenes) is recorded but not on storage: {why}"
    ]
    assert_info_and_show_fail(store_path, "part 00001", why)


def test_extra_part_fails_to_open(store_path):
    shutil.copytree(store_path / "parts" / "00001", store_path / "parts" / "00002")
    message = "part 00002 (5 samples) is on storage but not recorded in the root attributes"
    with pytest.raises(DamagedStoreError, match=message.replace("(", r"\(").replace(")", r"\)")):
        rks.open_store(store_path)
    assert problems(store_path) == [f"parts/00002: {message}"]
    assert_info_and_show_fail(store_path, "part 00002", "not recorded")


def _edit_root(path: Path, edit: Callable[[dict], None]) -> None:
    """Change the root attributes of the store at ``path`` in place."""
    meta_path = path / "zarr.json"
    meta = json.loads(meta_path.read_text())
    edit(meta["attributes"])
    meta_path.write_text(json.dumps(meta))


def test_root_attributes_with_other_part_counts(store_path):
    _edit_root(store_path, lambda a: a["parts"][1].update(samples=480))
    message = "part 00001 holds 5 samples, 2 scenes; the root records 480 samples, 2 scenes"
    with pytest.raises(DamagedStoreError, match=message):
        rks.open_store(store_path)
    assert f"parts/00001: {message}" in problems(store_path)
    assert_info_and_show_fail(store_path, message)


def test_root_attributes_with_other_totals(store_path):
    _edit_root(store_path, lambda a: a["totals"].update(samples=960))
    with pytest.raises(DamagedStoreError, match=r"totals .* disagree with its parts list"):
        rks.open_store(store_path)
    [problem] = problems(store_path)
    assert problem.startswith("zarr.json: the root's totals")
    assert_info_and_show_fail(store_path, "totals")


def test_root_attributes_with_another_raster_shape(store_path):
    _edit_root(store_path, lambda a: a["raster_shape"].__setitem__(1, 99))
    with pytest.raises(DamagedStoreError, match=r"parts/00000/raster/zarr\.json: shape"):
        rks.open_store(store_path).get_raster(0)
    found = problems(store_path)
    assert len(found) == 2 and all("the root a raster shape of [25, 99, 16]" in p for p in found)
    assert_info_and_show_fail(store_path, "raster/zarr.json: shape")


# ----------------------------------------------- unfinished and older stores


def test_unfinalized_store_opens_with_its_committed_parts_and_a_warning(parts, tiny, tmp_path):
    path = tmp_path / "u.zarr"
    writer = tiny.new_store(path)
    data = tiny.write_parts(writer, parts)
    shutil.rmtree(path / "parts" / "00001")  # e.g. rewritten by a running conversion
    with pytest.warns(UnfinalizedStoreWarning, match="not finalized.*part 00001"):
        store = rks.open_store(path)
    assert store.parts == ["00000"]
    assert np.array_equal(store.get_raster(-1), data["00000"][0]["raster"][-1])
    result = run_cli("info", str(path))
    assert result.exit_code == 0, result.output
    assert "warning: " in result.output and "NOT finalized" in result.output
    report = verify_store(str(path))
    assert report.ok and not report.finalized
    assert [n.key for n in report.notes] == ["parts/00001"]
    assert report.summary().endswith("; not finalized")


def _strip_manifests(path: Path) -> None:
    """Make the store look written before the manifest existed."""
    for meta_path in (path / "parts").glob("*/zarr.json"):
        meta = json.loads(meta_path.read_text())
        del meta["attributes"][MANIFEST_KEY]
        meta_path.write_text(json.dumps(meta, indent=2))


def test_store_without_manifest_verifies_presence_and_decoding(chunk_file, store_path):
    _strip_manifests(store_path)
    report = verify_store(str(store_path))
    assert report.ok and report.unchecksummed == ["00000", "00001"]
    assert "2 of them predate checksums: presence and decoding only" in report.summary()
    result = run_cli("verify", str(store_path))
    assert result.exit_code == 0
    assert "presence and decodability checked only" in result.output
    shard = chunk_file(store_path, "00000", "raster", 2)
    shard.unlink()
    chunk = chunk_file(store_path, "00001", "future_xy")
    chunk.write_bytes(b"\x07" * chunk.stat().st_size)
    found = problems(store_path)
    assert found[0] == "parts/00000/raster/c/2/0/0/0: missing (chunk of array raster)"
    assert found[1].startswith("parts/00001/future_xy: unreadable: parts/00001/future_xy does not")
    assert len(found) == 2


def test_resume_rewrites_a_lost_part(tmp_path):
    """What the open error tells the user to do works: --resume rewrites the part."""
    from rasterkit.convert import ConvertOptions, convert
    from rasterkit.presets import get_preset
    from rasterkit.womd import write_example_dataset

    shards = write_example_dataset(tmp_path / "in", n_shards=2, scenarios_per_shard=2, seed=0)
    out = str(tmp_path / "c.zarr")
    options = ConvertOptions(spec=get_preset("motioncnn"), limit=2)
    convert(shards, out, options)
    want = rks.open_store(out).get_batch(range(len(rks.open_store(out))))
    shutil.rmtree(Path(out) / "parts" / "00001")
    with pytest.raises(DamagedStoreError, match="--resume"):
        rks.open_store(out)
    convert(shards, out, options, resume=True)
    store = rks.open_store(out)
    got = store.get_batch(range(len(store)))
    assert all(np.array_equal(got[k], want[k]) for k in want)
    assert verify_store(out).ok


# ------------------------------------------------------------- object stores


def test_memory_store_lists_each_part_once_and_verifies(parts, tiny, monkeypatch):
    url = f"memory://rasterkit-damage-{uuid.uuid4().hex}.zarr"
    fs, root = fsspec.core.url_to_fs(url)
    try:
        writer = tiny.new_store(url)
        tiny.write_parts(writer, parts)
        writer.finalize()
        assert verify_store(url).ok
        listings: list[str] = []
        original = Location.file_sizes

        def counting(self: Location, key: str) -> dict[str, int]:
            listings.append(key)
            return original(self, key)

        monkeypatch.setattr(Location, "file_sizes", counting)
        store = rks.open_store(url)
        assert listings == []  # open lists no part
        assert len(store.sample_fields["object_id"]) == len(store)
        store.get_raster(0)
        assert listings == ["parts/00000", "parts/00001"]  # one listing per part
        fs.rm(f"{root}/parts/00001/future_xy/c/0/0/0")
        fresh = rks.open_store(url)
        with pytest.raises(DamagedStoreError, match="array future_xy: chunk c/0/0/0 is missing"):
            fresh[len(fresh) - 1]
        assert [str(p) for p in verify_store(url).problems] == [
            "parts/00001/future_xy/c/0/0/0: missing (chunk of array future_xy)"
        ]
        fs.rm(f"{root}/parts/00000/zarr.json")
        with pytest.raises(
            DamagedStoreError, match=r"part 00000 .* is recorded but not on storage"
        ):
            rks.open_store(url)
    finally:
        if fs.exists(root):
            fs.rm(root, recursive=True)


def test_verify_of_a_missing_store_is_one_line(tmp_path):
    assert_one_line_error(run_cli("verify", str(tmp_path / "none.zarr")), "no such store")
    assert not os.path.exists(tmp_path / "none.zarr")
