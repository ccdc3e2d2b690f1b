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
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner, Result

from rasterkit import store as rks
from rasterkit.errors import StoreError
from rasterkit.store import DamagedStoreError, UnfinalizedStoreWarning, verify_store
from rasterkit.store.format import PART_ARRAYS, PartInfo
from rasterkit.store.location import Location
from rasterkit.store.open_checks import chunk_keys, expected_files
from rasterkit.store.verify import MANIFEST_KEY, manifest_entry
from rasterkit_cli.rasterkit import main as cli

#: The arrays of a part other than the raster.
SMALL_ARRAYS = [k for k in PART_ARRAYS if k != "raster"]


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


@pytest.fixture(params=["local", "latency"])
def url(request, store_path: Path) -> str:
    """The store of ``store_path`` as readers see it: the local path, or the same files
    through the latency test file system (rasterkit's object-store paths)."""
    return str(store_path) if request.param == "local" else f"latency://{store_path}"


@pytest.fixture
def chunk_file(tiny, parts) -> Callable[..., Path]:
    """``chunk_file(path, part, array, k=0)``, for the stores of ``parts``."""

    def chunk(path: Path, part: str, array: str, k: int = 0) -> Path:
        """Chunk (or shard) number ``k`` of ``array`` of ``part``."""
        n, s, _ = parts[part]
        keys = chunk_keys(array, n if PART_ARRAYS[array][0] == "sample" else s, tiny.SHARD)
        return path / "parts" / part / array / keys[k]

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


def test_clean_store_verifies_clean(parts, tiny, url):
    report = verify_store(url)
    assert report.ok and not report.notes
    assert report.parts == 2 and report.samples == sum(p[0] for p in parts.values())
    assert report.files == sum(
        len(expected_files(PartInfo(k, *v[:2]), tiny.SHARD)) for k, v in parts.items()
    )
    result = run_cli("verify", url)
    assert result.exit_code == 0, result.output
    assert result.output.splitlines() == [report.summary()]
    assert report.summary().startswith(f"{url}: OK: 2 parts, ")
    assert "crc32c of every file" in report.summary()
    as_json = json.loads(run_cli("verify", "--json", url).output)
    assert as_json["ok"] and as_json["problems"] == []


# ------------------------------------------------------------ missing chunks

#: What reads each small array: the small fields (store[i], sample_fields) read the
#: records of both levels, get_scene reads every array.
READS = {
    "samples": ("item", "sample_fields", "scene"),
    "scenes": ("item", "sample_fields", "scene"),
    "gt_trajectory": ("scene",),
    "gt_valid": ("scene",),
}


def _read(store: rks.Store, what: str) -> object:
    return {"item": lambda: store[0], "sample_fields": lambda: store.sample_fields}.get(
        what, lambda: store.get_scene(0)
    )()


@pytest.mark.parametrize("array", SMALL_ARRAYS)
def test_missing_chunk_of_a_small_array(chunk_file, store_path, url, array):
    chunk = chunk_file(store_path, "00000", array)
    chunk.unlink()
    key = chunk.relative_to(store_path).as_posix()
    store = rks.open_store(url)  # open stays cheap: parts are checked when read
    for what in ("item", "sample_fields", "scene"):
        if what in READS[array]:
            with pytest.raises(DamagedStoreError, match=f"part 00000: array {array}: .*{key}"):
                _read(store, what)
        else:
            _read(store, what)  # this read does not need the lost chunk
    assert store[len(store) - 1]["part"] == "00001"  # the other part reads
    assert problems(url) == [f"{key}: missing (chunk of array {array})"]
    if "item" in READS[array]:
        assert_info_and_show_fail(store_path, array, "00000", key)
    verify = run_cli("verify", "-q", url)
    assert verify.exit_code == 1
    assert verify.output.splitlines()[0] == f"{key}: missing (chunk of array {array})"
    assert verify.output.splitlines()[-1].startswith(f"{url}: DAMAGED: 1 problem in part")


@pytest.mark.parametrize("fast", [True, False], ids=["direct", "zarr"])
def test_missing_raster_shard(chunk_file, tiny, store_path, url, fast):
    shard = chunk_file(store_path, "00000", "raster", 1)
    shard.unlink()
    key = shard.relative_to(store_path).as_posix()
    store = rks.open_store(url, fast=fast)
    with pytest.raises(
        DamagedStoreError, match=f"array raster: chunk c/1/0/0/0 is missing .*{key}"
    ):
        store.get_raster(tiny.SHARD)  # zarr alone would return zeros here
    assert problems(url) == [f"{key}: missing (chunk of array raster)"]
    # info reads no raster (it costs a few requests however large the store); show does
    assert run_cli("info", url).exit_code == 0
    png = str(store_path.parent / "s.png")
    assert_one_line_error(run_cli("show", url, str(tiny.SHARD), "-o", png), "raster", key)


# --------------------------------------------------------- corrupt contents


@pytest.mark.parametrize("array", ["samples", "scenes", "gt_trajectory"])
def test_corrupt_chunk_bytes_of_a_small_array(chunk_file, store_path, url, array):
    chunk = chunk_file(store_path, "00000", array)
    chunk.write_bytes(b"\x07" * chunk.stat().st_size)  # same size, other bytes
    key = chunk.relative_to(store_path).as_posix()
    store = rks.open_store(url)
    with pytest.raises(DamagedStoreError, match=f"parts/00000/{array} does not decode"):
        store.get_scene(0) if array == "gt_trajectory" else store[0]
    [problem] = problems(url)
    assert problem.startswith(f"{key}: checksum mismatch: crc32c ")
    if array != "gt_trajectory":  # info reads the small fields, not the ground truth
        assert_one_line_error(run_cli("info", url), array, "does not decode")


def test_corrupt_raster_chunk(chunk_file, store_path, url):
    shard = chunk_file(store_path, "00000", "raster", 0)
    blob = bytearray(shard.read_bytes())
    blob[:8] = b"\x07" * 8  # the first sample's zstd frame header; the index stays intact
    shard.write_bytes(bytes(blob))
    key = shard.relative_to(store_path).as_posix()
    store = rks.open_store(url)
    with pytest.raises(DamagedStoreError, match=f"{key} \\(sample 0\\) does not decode"):
        store.get_raster(0)
    store.get_raster(1)  # the other samples of the shard read
    [problem] = problems(url)
    assert problem.startswith(f"{key}: checksum mismatch")
    png = str(store_path.parent / "s.png")
    assert_one_line_error(run_cli("show", url, "0", "-o", png), key, "does not decode")


def test_flipped_bit_is_found_by_verify(chunk_file, store_path, url):
    """Chunks without an inner checksum may decode after a bit flip: verify finds it."""
    chunk = chunk_file(store_path, "00001", "samples")
    blob = bytearray(chunk.read_bytes())
    blob[len(blob) // 2] ^= 0x01
    chunk.write_bytes(bytes(blob))
    [problem] = problems(url)
    assert problem.startswith("parts/00001/samples/c/0/0: checksum mismatch")


def test_truncated_raster_shard(chunk_file, store_path, url):
    shard = chunk_file(store_path, "00001", "raster", 0)
    cut(shard, 0.01)
    key = shard.relative_to(store_path).as_posix()
    with pytest.raises(DamagedStoreError, match="truncated"):
        rks.open_store(url).get_raster(-1)
    [problem] = problems(url)
    assert problem.startswith(f"{key}: {shard.stat().st_size} bytes, the manifest records ")


@pytest.mark.parametrize("array", ["samples", "scenes", "raster"])
def test_truncated_array_metadata(store_path, url, array):
    """Reads take an array's layout from the store's format, not from its zarr.json:
    they go on; zarr's own path and verify find the damage."""
    meta = store_path / "parts" / "00000" / array / "zarr.json"
    cut(meta)
    key = meta.relative_to(store_path).as_posix()
    assert rks.open_store(url)[0]["part"] == "00000"
    if array == "raster":
        with pytest.raises(DamagedStoreError, match=f"{key} is unreadable"):
            rks.open_store(url, fast=False)[0]
    [problem] = problems(url)
    assert problem.startswith(f"{key}: {meta.stat().st_size} bytes, the manifest records ")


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
def test_lost_part_fails_to_open_or_at_its_first_read(parts, store_path, url, kind):
    """A lost directory fails the open (one listing of parts/ shows it); a lost or
    broken commit marker fails the part's first read (open reads no part)."""
    damage, why = PART_DAMAGE[kind]
    damage(store_path)
    n, s, _ = parts["00001"]
    if kind == "deleted-directory":
        with pytest.raises(DamagedStoreError) as err:
            rks.open_store(url)
    else:
        store = rks.open_store(url)
        assert store[0]["part"] == "00000"  # the intact part reads
        with pytest.raises(DamagedStoreError) as err:
            store[len(store) - 1]
    message = str(err.value)
    assert f"part 00001 ({n} samples, {s} scenes) is recorded but not on storage: {why}" in message
    assert "--resume" in message and "rasterkit verify" in message and "\n" not in message
    assert problems(url) == [
        f"parts/00001: part 00001 ({n} samples, {s} scenes) is recorded but not on storage: {why}"
    ]
    assert_info_and_show_fail(store_path, "part 00001", why, index=-1)


def test_extra_part_fails_to_open(store_path, url):
    shutil.copytree(store_path / "parts" / "00001", store_path / "parts" / "00002")
    message = "part 00002 (5 samples) is on storage but not recorded in the root attributes"
    with pytest.raises(DamagedStoreError, match=message.replace("(", r"\(").replace(")", r"\)")):
        rks.open_store(url)
    assert problems(url) == [f"parts/00002: {message}"]
    assert_info_and_show_fail(store_path, "part 00002", "not recorded")


def test_extra_directory_that_is_no_part_does_not_fail_open(store_path, url):
    (store_path / "parts" / "stray").mkdir()
    (store_path / "parts" / "stray" / "file").write_bytes(b"x")
    assert len(rks.open_store(url)) == 2 * 8 + 3 + 5
    assert verify_store(url).ok


def _edit_root(path: Path, edit: Callable[[dict], None]) -> None:
    """Change the root attributes of the store at ``path`` in place."""
    meta_path = path / "zarr.json"
    meta = json.loads(meta_path.read_text())
    edit(meta["attributes"])
    meta_path.write_text(json.dumps(meta))


def test_root_attributes_with_other_part_counts(store_path, url):
    def edit(attrs: dict) -> None:
        attrs["parts"][1].update(samples=480)
        attrs["totals"]["samples"] += 475  # consistent totals: only the part read finds it

    _edit_root(store_path, edit)
    message = "part 00001 holds 5 samples, 2 scenes; the root records 480 samples, 2 scenes"
    store = rks.open_store(url)
    with pytest.raises(DamagedStoreError, match=message):
        store[len(store) - 1]
    assert f"parts/00001: {message}" in problems(url)
    assert_info_and_show_fail(store_path, message, index=-1)


def test_root_attributes_with_other_totals(store_path, url):
    _edit_root(store_path, lambda a: a["totals"].update(samples=960))
    with pytest.raises(DamagedStoreError, match=r"totals .* disagree with its parts list"):
        rks.open_store(url)
    [problem] = problems(url)
    assert problem.startswith("zarr.json: the root's totals")
    assert_info_and_show_fail(store_path, "totals")


def test_root_attributes_with_another_raster_shape(store_path, url):
    _edit_root(store_path, lambda a: a["raster_shape"].__setitem__(1, 99))
    with pytest.raises(DamagedStoreError, match=r"raster_shape disagrees with the stored chunks"):
        rks.open_store(url).get_raster(0)
    found = problems(url)
    assert len(found) == 2 and all("the root a raster shape of [25, 99, 16]" in p for p in found)
    png = str(store_path.parent / "s.png")
    assert_one_line_error(run_cli("show", url, "0", "-o", png), "raster_shape disagrees")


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


def test_part_without_manifest_is_a_problem(store_path, url):
    meta_path = store_path / "parts" / "00001" / "zarr.json"
    meta = json.loads(meta_path.read_text())
    del meta["attributes"][MANIFEST_KEY]
    meta_path.write_text(json.dumps(meta, indent=2))
    assert problems(url) == [
        "parts/00001/zarr.json: its manifest: missing (every part of this format has one)"
    ]


def test_store_of_format_1_is_refused_in_one_line(store_path, url):
    _edit_root(store_path, lambda a: a.update(format_version=1))
    with pytest.raises(StoreError, match=r"store format version 1: .*rasterkit upgrade"):
        rks.open_store(url)
    assert_one_line_error(run_cli("info", url), "format version 1", "rasterkit upgrade")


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


def test_verify_of_a_missing_store_is_one_line(tmp_path):
    assert_one_line_error(run_cli("verify", str(tmp_path / "none.zarr")), "no such store")
    assert not os.path.exists(tmp_path / "none.zarr")
