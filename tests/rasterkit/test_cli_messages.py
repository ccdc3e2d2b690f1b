"""Messages a user of the ``rasterkit`` command meets, in the command line's own words:
one line, no traceback, the flags the user can type."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from rasterkit.store import open_store
from rasterkit_cli.rasterkit import main as cli


@pytest.fixture(scope="module")
def example(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("messages") / "example.zarr"
    result = CliRunner().invoke(cli, ["convert", "--example", str(out), "-q"])
    assert result.exit_code == 0, result.output
    return out


def _one_line_error(result) -> str:
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1, result.output
    return lines[0]


def test_an_existing_output_names_the_cli_flags(example: Path) -> None:
    result = CliRunner().invoke(cli, ["convert", "--example", str(example), "-q"])
    line = _one_line_error(result)
    assert "--overwrite" in line and "--resume" in line
    assert "overwrite=True" not in line and "resume=True" not in line


def test_a_store_path_that_does_not_exist_says_so(tmp_path: Path) -> None:
    for command in (["info"], ["verify"]):
        result = CliRunner().invoke(cli, [*command, str(tmp_path / "nothing.zarr")])
        line = _one_line_error(result)
        assert "no such store" in line and "zarr.json" not in line


def test_a_file_given_as_a_store_or_a_shard_says_what_it_is_not(tmp_path: Path) -> None:
    text = tmp_path / "notes.tfrecord"
    text.write_text("hello\n")
    runner = CliRunner()
    line = _one_line_error(runner.invoke(cli, ["info", str(text)]))
    assert "a file, not a rasterkit store" in line and "Errno" not in line
    result = runner.invoke(cli, ["convert", str(text), str(tmp_path / "o.zarr"), "-j", "1"])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "record 0: truncated record header (6 of 12 bytes) - is it a TFRecord file?" in (
        result.output
    )
    # its only shard failed: nothing else is committed either
    assert "Nothing was committed; fix the input (or leave the shard out)" in result.output


def test_show_takes_a_negative_index_from_the_end(example: Path, tmp_path: Path) -> None:
    last, also_last = tmp_path / "last.png", tmp_path / "also-last.png"
    n = len(open_store(str(example)))
    runner = CliRunner()
    assert runner.invoke(cli, ["show", str(example), "-1", "-o", str(last)]).exit_code == 0
    result = runner.invoke(cli, ["show", str(example), str(n - 1), "-o", str(also_last)])
    assert result.exit_code == 0, result.output
    assert last.read_bytes() == also_last.read_bytes()
    line = _one_line_error(runner.invoke(cli, ["show", str(example), str(-n - 1), "-o", "x"]))
    assert "out of range" in line and str(n) in line


_WARN_BOTH = """
import warnings
from rasterkit.store import UnfinalizedStoreWarning
from rasterkit_cli.common import one_line_warnings
one_line_warnings()
warnings.warn(UnfinalizedStoreWarning("s.zarr is not finalized"), stacklevel=1)
warnings.warn("something else", UserWarning, stacklevel=1)
"""


def test_rasterkit_warnings_are_one_line_others_keep_their_format():
    """(In a fresh interpreter: pytest records the warnings of its own tests.)"""
    run = subprocess.run(
        [sys.executable, "-c", _WARN_BOTH], capture_output=True, text=True, timeout=120
    )
    err = [line for line in run.stderr.splitlines() if "oneDNN" not in line]
    assert run.returncode == 0 and err[0] == "warning: s.zarr is not finalized", run.stderr
    assert err[1] == "<string>:7: UserWarning: something else"
