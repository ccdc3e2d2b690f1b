"""Known defects of the real data are repaired with a word, not a lost shard (issue #16,
point 1): on the real WOMD record, one agent's current box length made negative (a
target, then another agent: waymo-open-dataset issue #543) converts to exactly the
store of the unchanged record, and the repair is reported in the run's summary, in the
part's and the store's attributes and in ``rasterkit info``; an implausible state of an
agent that is no sample is dropped (marked invalid), the same at a target, and values
that mean corruption, stay bad records.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from rasterkit.convert import ConvertOptions, ShardError, convert
from rasterkit.presets import get_preset
from rasterkit.repair import DROPPED, NEGATIVE_LENGTH
from rasterkit.scene import CURRENT
from rasterkit.store import open_store
from rasterkit.womd import iter_records, write_records
from rasterkit.womd.example_pb import Example
from rasterkit_cli.rasterkit import main as cli

TARGET, OTHER = 3, 9  # slots of the real record: to predict, and not (valid now)


def _edited(real: Path, out: Path, edits: list[tuple[str, int, int, float]]) -> str:
    """The real record with ``(feature, slot, step within the feature, value)`` edits."""
    _, raw = next(iter_records(real))
    example = Example()
    example.ParseFromString(raw)
    features = example.features.feature
    for name, slot, step, value in edits:
        values = features[name].float_list.value
        steps = len(values) // 128
        values[slot * steps + step] = value
    write_records(out, [example.SerializeToString()])
    return str(out)


def _object_id(real: Path, slot: int) -> int:
    _, raw = next(iter_records(real))
    example = Example()
    example.ParseFromString(raw)
    return int(example.features.feature["state/id"].float_list.value[slot])


def _options() -> ConvertOptions:
    return ConvertOptions(spec=get_preset("motioncnn"))


@pytest.fixture(scope="module")
def unchanged(real_record: Path, tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("plain") / "plain.zarr"
    convert([str(real_record)], str(out), _options())
    store = open_store(out)
    return {"batch": store.get_batch(range(len(store))), "scene": store.get_scene(0)}


@pytest.mark.real
@pytest.mark.parametrize("slot", [TARGET, OTHER], ids=["target", "other-agent"])
def test_negative_box_length_is_repaired_and_reported(real_record, unchanged, tmp_path, slot):
    _, raw = next(iter_records(real_record))
    example = Example()
    example.ParseFromString(raw)
    length = example.features.feature["state/current/length"].float_list.value[slot]
    shard = _edited(
        real_record, tmp_path / "neg.tfrecord", [("state/current/length", slot, 0, -length)]
    )
    out = tmp_path / "r.zarr"
    result = CliRunner().invoke(cli, ["convert", shard, str(out), "-j", "1"])
    assert result.exit_code == 0, result.output
    oid = _object_id(real_record, slot)
    assert (
        f"repaired: 1 {NEGATIVE_LENGTH} in shard {shard} record 0 (agents {oid})" in result.output
    )
    store = open_store(out)
    got = store.get_batch(range(len(store)))
    assert all(np.array_equal(got[k], unchanged["batch"][k]) for k in unchanged["batch"])
    scene = store.get_scene(0)
    assert all(
        np.array_equal(scene[k], unchanged["scene"][k]) for k in ("gt_trajectory", "gt_valid")
    )
    want = [{"record": 0, "kind": NEGATIVE_LENGTH, "states": 1, "object_ids": [oid]}]
    assert store.attrs["sources"][0]["repairs"] == want  # the store's attributes
    assert store.part_attrs("00000")["attrs"]["source_info"]["repairs"] == want  # the part's
    info = CliRunner().invoke(cli, ["info", str(out)])
    assert info.exit_code == 0 and f"repaired    1 {NEGATIVE_LENGTH}" in info.output


@pytest.mark.real
def test_implausible_state_of_another_agent_is_dropped(real_record, unchanged, tmp_path):
    edits = [("state/current/length", OTHER, 0, 0.0), ("state/past/velocity_x", OTHER, 4, 250.0)]
    shard = _edited(real_record, tmp_path / "drop.tfrecord", edits)
    summary = convert([shard], str(tmp_path / "d.zarr"), _options())
    [line] = [x for x in summary.lines() if x.startswith("repaired")]
    assert line.startswith(f"repaired: 2 {DROPPED} in shard {shard} record 0")
    scene = open_store(tmp_path / "d.zarr").get_scene(0)
    want = unchanged["scene"]["gt_valid"].copy()
    assert want[OTHER, CURRENT] and want[OTHER, 4]
    want[OTHER, CURRENT] = want[OTHER, 4] = False  # the two states, marked invalid
    assert np.array_equal(scene["gt_valid"], want)


@pytest.mark.real
@pytest.mark.parametrize(
    ("feature", "slot", "value", "why"),
    [
        ("state/current/length", TARGET, 0.0, "agents.length"),  # a target's state
        ("state/current/velocity_x", OTHER, 1e30, "agents.velocity"),  # corruption
        ("state/current/bbox_yaw", OTHER, float("nan"), "non-finite"),  # the parser's
        ("state/current/x", OTHER, 1e7, "agents.xy"),  # beyond max_coordinate
    ],
)
def test_what_is_no_known_defect_stays_a_bad_record(
    real_record, tmp_path, feature, slot, value, why
):
    shard = _edited(real_record, tmp_path / "bad.tfrecord", [(feature, slot, 0, value)])
    with pytest.raises(ShardError, match=f"record 0: (implausible )?{why}"):
        convert([shard], str(tmp_path / "b.zarr"), _options())


@pytest.mark.slow
@pytest.mark.real
def test_failed_shards_end_with_each_reason_and_the_command_that_continues(real_record, tmp_path):
    import subprocess
    import sys

    good = str(real_record)
    bad = _edited(real_record, tmp_path / "bad.tfrecord", [("state/current/x", TARGET, 0, 1e7)])
    out = str(tmp_path / "s.zarr")
    rasterkit = str(Path(sys.executable).parent / "rasterkit")
    run = subprocess.run(
        [rasterkit, "convert", good, bad, out, "-j", "1", "-q"], capture_output=True, text=True
    )
    assert run.returncode == 1, run.stderr
    assert "1 of 2 shards failed:" in run.stderr
    assert f"{bad} record 0: implausible agents.xy" in run.stderr
    assert "The other shards are committed; 1 of them for a bad record" in run.stderr
    command = (
        f"to continue: {rasterkit} convert {good} {bad} {out} -j 1 -q --resume --skip-bad-records"
    )
    assert command.replace(rasterkit, "rasterkit") in run.stderr
    again = subprocess.run(
        [rasterkit, "convert", good, bad, out, "-j", "1", "-q", "--resume", "--skip-bad-records"],
        capture_output=True,
        text=True,
    )
    assert again.returncode == 0, again.stderr
    attrs = open_store(out).attrs
    [source] = [x for x in attrs["sources"] if x["path"] == bad]
    assert source["skipped"] == {"bad record (ImplausibleValueError)": 1}
    assert attrs["options"]["skip_bad_records"] is True  # what the resumed run did


def test_a_resume_may_enable_skipping_bad_records_but_not_disable_it(tiny, tmp_path):
    from rasterkit.errors import StoreError

    path = tmp_path / "s.zarr"
    tiny.new_store(path, options={"skip_bad_records": False, "selection": "test"})
    writer = tiny.new_store(
        path,
        resume=True,
        options={"skip_bad_records": True, "selection": "test"},
        may_enable=("skip_bad_records",),
    )
    assert writer.attrs["options"]["skip_bad_records"] is True
    with pytest.raises(StoreError, match=r"different options \(skip_bad_records\)"):
        tiny.new_store(
            path,
            resume=True,
            options={"skip_bad_records": False, "selection": "test"},
            may_enable=("skip_bad_records",),
        )
