"""docs/model.md's CPU recipe, its first block, runs as written: the example converted,
a small backbone trained for a few steps, predicted and evaluated, each command
exiting 0 (in a fresh directory, through the installed commands)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[2] / "docs" / "model.md"


def _cpu_recipe() -> list[str]:
    """The commands of the block under "A first try on a CPU" (continuations joined)."""
    section = DOC.read_text().split("## A first try on a CPU", 1)[1]
    block = re.search(r"```bash\n(.*?)```", section, flags=re.S).group(1)
    return [c.strip() for c in block.replace("\\\n", " ").splitlines() if c.strip()]


@pytest.mark.slow
def test_the_cpu_recipe_runs(tmp_path: Path) -> None:
    commands = _cpu_recipe()
    assert [c.split()[:2] for c in commands] == [
        ["rasterkit", "convert"],
        ["motioncnn", "train"],
        ["motioncnn", "predict"],
        ["motioncnn", "evaluate"],
    ]
    bin_dir = Path(sys.executable).parent
    for command in commands:
        run = subprocess.run(
            f"{bin_dir}/{command}", shell=True, cwd=tmp_path, capture_output=True, text=True,
            timeout=600,
        )  # fmt: skip
        assert run.returncode == 0, (command, run.stdout[-2000:], run.stderr[-2000:])
    assert (tmp_path / "runs" / "cpu" / "last.pt").is_file()
    assert "AVG" in run.stdout and "minADE" in run.stdout  # evaluate's table
