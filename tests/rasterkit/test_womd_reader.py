"""TFRecord framing: reading, writing, CRCs, truncation, input resolution."""

from __future__ import annotations

import os
import shutil
import struct
import uuid
from pathlib import Path

import fsspec
import numpy as np
import pytest

from rasterkit.errors import CorruptRecordError, RasterkitError
from rasterkit.womd import tfrecord
from rasterkit.womd.synthetic import corrupt_shard, write_shard
from rasterkit.womd.tfrecord import (
    DuplicateInputError,
    NoInputError,
    count_records,
    iter_inputs,
    iter_records,
    masked_crc32c,
    resolve_inputs,
    write_records,
)

N_SYNTHETIC = 3


@pytest.fixture(scope="module")
def synthetic_shard(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic WOMD shard of 3 scenarios."""
    path = tmp_path_factory.mktemp("womd") / "training.tfrecord-00000-of-00001"
    write_shard(path, N_SYNTHETIC, seed=11)
    return path


def _payloads(n: int, seed: int = 0) -> list[bytes]:
    rng = np.random.default_rng(seed)
    sizes = [0, 1, 7, 300, 70000][:n] + [int(s) for s in rng.integers(1, 5000, max(n - 5, 0))]
    return [rng.bytes(s) for s in sizes]


def _tf():
    return pytest.importorskip("tensorflow")


def _tf_records(path: Path) -> list[bytes]:
    tf = _tf()
    return [r.numpy() for r in tf.data.TFRecordDataset([str(path)])]


# --------------------------------------------------------------------------- CRC


def test_crc32c_check_value() -> None:
    # The CRC-32C check value of "123456789" is 0xE3069283 (RFC 3720); masked by hand.
    crc = 0xE3069283
    expected = (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF
    assert masked_crc32c(b"123456789") == expected


# --------------------------------------------------------------------------- parity with TF


@pytest.mark.slow
@pytest.mark.tf
@pytest.mark.real
def test_real_record_same_as_tfrecorddataset(real_record: Path) -> None:
    ours = [payload for _, payload in iter_records(real_record)]
    theirs = _tf_records(real_record)
    assert len(ours) == len(theirs) >= 1
    assert ours == theirs
    assert count_records(real_record) == len(theirs)
    assert count_records(real_record, check_crc=True) == len(theirs)


@pytest.mark.slow  # TensorFlow: its import alone takes about 5 s
@pytest.mark.tf
def test_synthetic_shard_same_as_tfrecorddataset(synthetic_shard: Path) -> None:
    ours = list(iter_records(synthetic_shard))
    theirs = _tf_records(synthetic_shard)
    assert [i for i, _ in ours] == list(range(N_SYNTHETIC))
    assert [p for _, p in ours] == theirs
    assert count_records(synthetic_shard) == N_SYNTHETIC


@pytest.mark.slow  # TensorFlow: its import alone takes about 5 s
@pytest.mark.tf
def test_writer_output_readable_by_tf_and_byte_identical(tmp_path: Path) -> None:
    tf = _tf()
    payloads = _payloads(12)
    ours = tmp_path / "ours.tfrecord"
    write_records(ours, payloads)
    assert _tf_records(ours) == payloads
    reference = tmp_path / "tf.tfrecord"
    with tf.io.TFRecordWriter(str(reference)) as writer:
        for payload in payloads:
            writer.write(payload)
    assert ours.read_bytes() == reference.read_bytes()


def test_roundtrip_and_count(tmp_path: Path) -> None:
    payloads = _payloads(9, seed=3)
    path = write_records(tmp_path / "x.tfrecord", payloads)
    assert [p for _, p in iter_records(path)] == payloads
    assert count_records(path) == len(payloads)
    assert count_records(path, check_crc=True) == len(payloads)
    empty = write_records(tmp_path / "empty.tfrecord", [])
    assert list(iter_records(empty)) == []
    assert count_records(empty) == 0


def test_writer_leaves_no_partial_file(tmp_path: Path) -> None:
    path = tmp_path / "a.tfrecord"
    with pytest.raises(RuntimeError), tfrecord.TFRecordWriter(path) as writer:
        writer.write(b"abc")
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- corruption


def _copy(src: Path, dst: Path) -> Path:
    shutil.copyfile(src, dst)
    return dst


def _assert_located(err: CorruptRecordError, path: Path, index: int) -> None:
    assert err.source == str(path)
    assert err.index == index
    assert str(path) in str(err)
    assert f"record {index}" in str(err)


@pytest.mark.real
def test_real_record_flipped_payload_byte(real_record: Path, tmp_path: Path) -> None:
    path = _copy(real_record, tmp_path / "flipped.tfrecord")
    data = bytearray(path.read_bytes())
    data[12 + 1000] ^= 0x40
    path.write_bytes(bytes(data))
    with pytest.raises(CorruptRecordError, match="payload CRC") as info:
        list(iter_records(path))
    _assert_located(info.value, path, 0)
    # Without CRC checks the (damaged) record is returned, not an error.
    ((index, payload),) = list(iter_records(path, check_crc=False))
    assert index == 0 and payload == bytes(data[12:-4])


def test_bad_payload_crc_in_later_record(synthetic_shard: Path, tmp_path: Path) -> None:
    path = corrupt_shard(synthetic_shard, tmp_path / "bad.tfrecord", "payload", record=2)
    seen = []
    with pytest.raises(CorruptRecordError, match="payload CRC") as info:
        for index, _ in iter_records(path):
            seen.append(index)
    assert seen == [0, 1]
    _assert_located(info.value, Path(path), 2)
    # count_records only checks headers by default, the full check finds the damage.
    assert count_records(path) == N_SYNTHETIC
    with pytest.raises(CorruptRecordError):
        count_records(path, check_crc=True)


def test_bad_length_crc(synthetic_shard: Path, tmp_path: Path) -> None:
    path = corrupt_shard(synthetic_shard, tmp_path / "bad.tfrecord", "header", record=1)
    with pytest.raises(CorruptRecordError, match="length CRC") as info:
        list(iter_records(path))
    _assert_located(info.value, Path(path), 1)
    with pytest.raises(CorruptRecordError, match="length CRC") as info:
        count_records(path)
    _assert_located(info.value, Path(path), 1)


@pytest.mark.parametrize(
    ("mode", "message"),
    [
        ("truncate_header", r"truncated record header \(7 of 12 bytes\)"),
        ("truncate_payload", r"truncated record payload \(\d+ of \d+ bytes\)"),
    ],
)
def test_truncated_shard(synthetic_shard: Path, tmp_path: Path, mode: str, message: str) -> None:
    path = corrupt_shard(synthetic_shard, tmp_path / "cut.tfrecord", mode, record=1)
    assert os.path.getsize(path) < os.path.getsize(synthetic_shard)
    seen = []
    with pytest.raises(CorruptRecordError, match=message) as info:
        for index, _ in iter_records(path):
            seen.append(index)
    assert seen == [0]
    _assert_located(info.value, Path(path), 1)
    with pytest.raises(CorruptRecordError, match="truncated") as info:
        count_records(path)
    _assert_located(info.value, Path(path), 1)


def test_truncated_payload_crc(tmp_path: Path) -> None:
    path = write_records(tmp_path / "x.tfrecord", [b"hello", b"world"])
    data = Path(path).read_bytes()
    Path(path).write_bytes(data[:-2])  # cut inside the last payload CRC
    with pytest.raises(CorruptRecordError, match=r"payload CRC missing") as info:
        list(iter_records(path))
    _assert_located(info.value, Path(path), 1)


def test_truncated_real_record_in_header(real_record: Path, tmp_path: Path) -> None:
    path = tmp_path / "cut.tfrecord"
    path.write_bytes(real_record.read_bytes()[:5])
    with pytest.raises(CorruptRecordError, match="header") as info:
        list(iter_records(path))
    _assert_located(info.value, path, 0)


def test_huge_length_is_truncation_not_allocation(tmp_path: Path) -> None:
    # A header claiming 2**40 bytes (with a valid CRC) must fail cleanly as truncated.
    length = struct.pack("<Q", 1 << 40)
    path = tmp_path / "huge.tfrecord"
    path.write_bytes(length + struct.pack("<I", masked_crc32c(length)) + b"abc")
    with pytest.raises(CorruptRecordError, match="truncated"):
        count_records(path)
    for check_crc in (True, False):
        with pytest.raises(CorruptRecordError, match=r"truncated record payload \(3 of"):
            list(iter_records(path, check_crc=check_crc))


# --------------------------------------------------------------------------- streaming


class _CountingFile:
    def __init__(self, f):
        self.f = f
        self.requests: list[int] = []
        self.total = 0

    def read(self, n: int = -1) -> bytes:
        self.requests.append(n)
        data = self.f.read(n)
        self.total += len(data)
        return data

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.f.close()


def test_iter_records_streams(synthetic_shard: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    opened: list[_CountingFile] = []
    real_open = tfrecord.open_source

    def counting_open(source, mode="rb"):
        opened.append(_CountingFile(real_open(source, mode)))
        return opened[-1]

    monkeypatch.setattr(tfrecord, "open_source", counting_open)
    records = iter_records(synthetic_shard)
    _, first = next(records)
    # After the first record only that record has been read, not the shard.
    assert opened[0].total == 12 + len(first) + 4
    sizes = [len(first)] + [len(p) for _, p in records]
    assert len(sizes) == N_SYNTHETIC
    assert max(r for r in opened[0].requests) <= max(sizes)
    assert all(r >= 0 for r in opened[0].requests)  # never "read everything"


# --------------------------------------------------------------------------- inputs


@pytest.fixture
def shard_dir(tmp_path: Path) -> Path:
    root = tmp_path / "womd"
    for k in range(3):
        write_records(
            root / f"training.tfrecord-{k:05d}-of-00003",
            [f"r{k}-{i}".encode() for i in range(k + 1)],
        )
    (root / "README.txt").write_text("not a shard")
    (root / ".training.tfrecord-00009-of-00003.partial").write_bytes(b"")
    (root / "sub").mkdir()
    write_records(root / "sub" / "validation.tfrecord-00000-of-00001", [b"v"])
    return root


def test_resolve_directory(shard_dir: Path) -> None:
    expected = [str(shard_dir / f"training.tfrecord-{k:05d}-of-00003") for k in range(3)]
    assert resolve_inputs([str(shard_dir)]) == expected
    assert resolve_inputs(shard_dir) == expected


def test_resolve_globs_sorted_and_overlaps_refused(
    shard_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(shard_dir)
    got = resolve_inputs(["training.tfrecord-0000[12]-of-00003", "*.tfrecord-00000-*"])
    assert got == [str(shard_dir / f"training.tfrecord-{k:05d}-of-00003") for k in range(3)]
    # a shard that two inputs name would be converted twice: refused, naming both
    with pytest.raises(
        DuplicateInputError, match=r"given twice \(by 'training\.tfrecord-0000\[12\]"
    ):
        resolve_inputs(["training.tfrecord-0000[12]-of-00003", "training.tfrecord-00002-of-00003"])
    assert resolve_inputs([str(shard_dir / "*" / "*.tfrecord*")]) == [
        str(shard_dir / "sub" / "validation.tfrecord-00000-of-00001")
    ]


def test_resolve_nothing_matches(shard_dir: Path) -> None:
    missing = str(shard_dir / "nope-*.tfrecord")
    with pytest.raises(NoInputError, match="nope-") as info:
        resolve_inputs([str(shard_dir), missing])
    assert isinstance(info.value, RasterkitError)
    assert isinstance(info.value, FileNotFoundError)
    missing_file = shard_dir / "sub" / "missing.tfrecord"
    with pytest.raises(NoInputError, match=r"missing\.tfrecord: no such file or directory"):
        resolve_inputs([str(missing_file)])
    empty = shard_dir / "empty"
    empty.mkdir()
    with pytest.raises(NoInputError, match="directory without TFRecord shards"):
        resolve_inputs([str(empty)])


def test_iter_inputs(shard_dir: Path) -> None:
    got = [(Path(s).name, i, p) for s, i, p in iter_inputs(shard_dir)]
    assert got == [
        (f"training.tfrecord-{k:05d}-of-00003", i, f"r{k}-{i}".encode())
        for k in range(3)
        for i in range(k + 1)
    ]


def test_memory_urls(synthetic_shard: Path) -> None:
    root = f"memory://womd-{uuid.uuid4().hex}/train"
    payloads = [p for _, p in iter_records(synthetic_shard)]
    write_records(f"{root}/training.tfrecord-00000-of-00002", payloads[:2])
    write_records(f"{root}/training.tfrecord-00001-of-00002", payloads[2:])
    with fsspec.open(f"{root}/notes.txt", "wb") as f:
        f.write(b"x")
    try:
        by_dir = resolve_inputs([root])
        by_glob = resolve_inputs([f"{root}/*-00000-*", f"{root}/training.tfrecord-00001-of-00002"])
        assert by_dir == by_glob
        assert [u.rsplit("/", 1)[-1] for u in by_dir] == [
            "training.tfrecord-00000-of-00002",
            "training.tfrecord-00001-of-00002",
        ]
        assert all(u.startswith("memory://") for u in by_dir)
        assert [p for _, _, p in iter_inputs(by_dir)] == payloads
        assert [count_records(u) for u in by_dir] == [2, 1]
        with pytest.raises(NoInputError):
            resolve_inputs([f"{root}/missing-*"])
    finally:
        fsspec.filesystem("memory").rm(root.removeprefix("memory://"), recursive=True)


def test_memory_url_corruption_is_located(synthetic_shard: Path) -> None:
    url = f"memory://womd-{uuid.uuid4().hex}/bad.tfrecord"
    data = bytearray(synthetic_shard.read_bytes())
    data[100] ^= 0xFF
    with fsspec.open(url, "wb") as f:
        f.write(bytes(data))
    with pytest.raises(CorruptRecordError) as info:
        list(iter_records(url))
    assert info.value.source == url and info.value.index == 0
    assert url in str(info.value)


def test_file_url(synthetic_shard: Path) -> None:
    url = f"file://{synthetic_shard}"
    (resolved,) = resolve_inputs([url])
    assert resolved.startswith("file://")
    assert [p for _, p in iter_records(resolved)] == [p for _, p in iter_records(synthetic_shard)]
