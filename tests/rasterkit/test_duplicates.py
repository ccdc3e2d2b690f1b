"""Duplicates are caught where they start (issue #16, point 2): one shard given twice (by
its path, by two overlapping globs, or as a copy under another name) is refused before
any work, naming both; the same scenario in two parts is a warning when the store is
finalized, naming the parts (predict and submit refusing such a store:
tests/motioncnn_model/test_duplicate_pairs.py).
"""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import pytest
from click.testing import CliRunner

from rasterkit.convert import ConvertOptions, convert
from rasterkit.presets import get_preset
from rasterkit.store import DuplicateScenarioWarning, open_store
from rasterkit.womd import DuplicateInputError, iter_records, write_example_dataset, write_records
from rasterkit_cli.rasterkit import main as cli


def _options() -> ConvertOptions:
    return ConvertOptions(spec=get_preset("motioncnn"))


@pytest.fixture(scope="module")
def shards(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    root = tmp_path_factory.mktemp("dup")
    return write_example_dataset(root / "in", n_shards=2, scenarios_per_shard=2, seed=3)


def test_the_same_path_twice_is_refused_before_any_work(shards, tmp_path):
    out = tmp_path / "s.zarr"
    with pytest.raises(DuplicateInputError, match=f"{shards[0]} is given twice"):
        convert([shards[0], shards[1], shards[0]], str(out), _options())
    assert not out.exists()  # nothing was created


def test_overlapping_globs_are_refused_naming_both(shards, tmp_path):
    folder = str(Path(shards[0]).parent)
    first, second = f"{folder}/*", f"{folder}/*00000*"
    result = CliRunner().invoke(cli, ["convert", first, second, str(tmp_path / "s.zarr")])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert f"is given twice (by '{first}' and by '{second}')" in result.output


@pytest.mark.real
def test_a_copy_of_a_shard_under_another_name_is_refused(real_record, tmp_path):
    copy = tmp_path / "copy-of-a.tfrecord"
    shutil.copyfile(real_record, copy)
    result = CliRunner().invoke(
        cli, ["convert", str(real_record), str(copy), str(tmp_path / "s.zarr")]
    )
    assert result.exit_code == 1
    first, second = sorted([str(real_record), str(copy)])  # in input order: sorted
    assert f"{first} and {second} hold the same shard" in result.output
    assert not (tmp_path / "s.zarr").exists()


def test_shards_of_equal_size_but_other_content_are_no_copies(shards, tmp_path):
    a, b = tmp_path / "a.tfrecord", tmp_path / "b.tfrecord"
    data = bytearray(Path(shards[0]).read_bytes())
    a.write_bytes(bytes(data))
    data[-5] ^= 0xFF  # the last record's payload CRC differs: another file of one size
    b.write_bytes(bytes(data))
    from rasterkit.womd import resolve_inputs

    assert resolve_inputs([str(a), str(b)]) == [str(a), str(b)]


def test_the_same_scenario_in_two_parts_is_a_warning_naming_the_parts(shards, tmp_path):
    records = [raw for _, raw in iter_records(shards[0])]
    other = [raw for _, raw in iter_records(shards[1])]
    mixed = tmp_path / "mixed.tfrecord"  # the second shard, plus a scene of the first
    write_records(mixed, [*other, records[1]])
    with pytest.warns(DuplicateScenarioWarning, match=r"1 scenarios appear in more than one"):
        convert([shards[0], str(mixed)], str(tmp_path / "s.zarr"), _options())
    store = open_store(tmp_path / "s.zarr")
    dups = store.duplicate_scenarios()
    assert len(dups) == 1 and list(dups.values()) == [["00000", "00001"]]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        convert(shards, str(tmp_path / "clean.zarr"), _options())  # no warning without
    assert open_store(tmp_path / "clean.zarr").duplicate_scenarios() == {}
