"""docs/writing-a-layer.md's example layer is complete and does what the doc says: its
code block, saved as a module, converts the real record through ``--layers ...
module:Class`` (in worker processes), its parameter goes through ``--param``, and the
picture of a sample leaves its channel out of the composite (no declared role)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from click.testing import CliRunner

from rasterkit import viz
from rasterkit.store import open_store
from rasterkit_cli.rasterkit import main as cli

DOC = Path(__file__).resolve().parents[2] / "docs" / "writing-a-layer.md"


def _blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)


@pytest.mark.real
def test_the_documented_layer_converts_the_real_record(real_record, tmp_path, monkeypatch):
    module = tmp_path / "doc_speed_layer.py"
    module.write_text(_blocks()[0])
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))  # for the worker processes
    out = tmp_path / "s.zarr"
    layers = "roadmap,target_history,other_agents,doc_speed_layer:SpeedLayer"
    result = CliRunner().invoke(
        cli,
        [
            "convert",
            str(real_record),
            str(out),
            "-j",
            "2",
            "--layers",
            layers,
            "--param",
            "speed.metres_per_second_at_255=10",
        ],
    )
    assert result.exit_code == 0, result.output
    store = open_store(out)
    assert store.channel_names[-1] == "speed" and len(store.channel_names) == 26
    spec = store.raster_spec
    assert spec["layers"][-1]["params"] == {"metres_per_second_at_255": 10.0}
    sample = store[0]
    speed = sample["raster"][-1]
    assert speed.max() > 0  # other agents are drawn
    col, row = (int(v) for v in spec["geometry"]["target_pixel"])
    assert speed[row, col] == 0  # the target's own box is left out
    assert viz.channel_roles(spec)[-1] is None
    figure = viz.sample_figure(sample, store.channel_names, spec)
    assert figure.ndim == 3 and figure.shape[2] == 3


def test_the_documented_spec_block_runs(tmp_path, monkeypatch):
    namespace: dict = {}
    exec(compile(_blocks()[0], "layer", "exec"), namespace)
    from rasterkit.layers import register_layer

    register_layer(namespace["SpeedLayer"])
    exec(compile(_blocks()[1], "spec", "exec"), namespace)
    names = namespace["spec"].to_dict()["channel_names"]
    assert names[-1] == "speed" and len(names) == 26
    with pytest.raises(ValueError, match="must be positive"):
        namespace["SpeedParams"](metres_per_second_at_255=0)
