"""Scene validation (issue #9, points 1 and 2): values no real scene has, and casts
that would change values, are errors naming shard, record and field, never data.

Every case found by fuzzing, on synthetic records (tf.Example, and Scenario where
the format has its own decoding), through parse + validate and through
``rasterkit convert`` (fails the shard; ``--skip-bad-records`` counts it by reason);
the real records pass with the default limits; the limits are parameters.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from rasterkit.convert import ConvertOptions, ShardError, convert
from rasterkit.limits import DEFAULT_LIMITS, ImplausibleValueError, SceneLimits, validate_scene
from rasterkit.presets import get_preset
from rasterkit.scene import CURRENT
from rasterkit.store import open_store
from rasterkit.womd import encode_example, make_features, write_records
from rasterkit.womd.features import SEGMENTS
from rasterkit.womd.formats import parse_record
from rasterkit.womd.scenario import FieldValueError, parse_scenario
from rasterkit.womd.scenario_pb import Scenario
from rasterkit.womd.synthetic_scenario import encode_scenario
from rasterkit.womd.tf_example import FeatureValueError, parse_scene
from rasterkit.womd.tfrecord import iter_records
from rasterkit_cli.rasterkit import main as cli

SRC = "gs://bucket/training.tfrecord-00042-of-01000"
SHARED_WOMD = Path(__file__).resolve().parents[2].parent / "shared" / "womd"
REAL = (
    "motion_data_one_example.tfrecord",
    "motion_data_one_scenario.tfrecord",
    "womd_scenario_input.tfrecord",
)
SEED = 4

Features = dict[str, np.ndarray]

# --------------------------------------------------------------------------- helpers


def _features() -> Features:
    return {k: np.array(v, copy=True) for k, v in make_features(SEED).items()}


def _targets(f: Features) -> np.ndarray:
    """Slots to predict that are valid at the current step (they become samples)."""
    ttp = f["state/tracks_to_predict"] > 0
    return np.flatnonzero(ttp & (f["state/current/valid"][:, 0] > 0))


def _other_agent(f: Features) -> int:
    """A slot with valid states that is not to predict."""
    valid = np.concatenate([f[f"state/{s}/valid"] for s, _ in SEGMENTS], axis=1) > 0
    return int(np.flatnonzero(valid.any(axis=1) & ~(f["state/tracks_to_predict"] > 0))[0])


def _put(f: Features, field: str, slot: int, value: float, step: int = CURRENT) -> None:
    """Set ``state/<segment>/<field>`` of one agent at global step ``step``."""
    start = 0
    for segment, steps in SEGMENTS:
        if step < start + steps:
            f[f"state/{segment}/{field}"][slot, step - start] = value
            return
        start += steps


def _shift(f: Features, offset: float) -> None:
    """Move the whole scene (agents, roadgraph, traffic lights) by ``offset`` metres."""
    for segment, _ in SEGMENTS:
        for c in "xy":
            f[f"state/{segment}/{c}"] += np.float32(offset)
            f[f"traffic_light_state/{segment}/{c}"] += np.float32(offset)
    f["roadgraph_samples/xyz"][:, :2] += np.float32(offset)


def _scene_error(f: Features, limits: SceneLimits = DEFAULT_LIMITS) -> ImplausibleValueError:
    scene = parse_scene(encode_example(f), source=SRC, index=7)
    with pytest.raises(ImplausibleValueError) as info:
        validate_scene(scene, limits, source=SRC, index=7)
    error = info.value
    assert error.source == SRC and error.index == 7
    assert str(error).startswith(f"{SRC} record 7: ")
    return error


def _ok(f: Features, limits: SceneLimits = DEFAULT_LIMITS) -> None:
    validate_scene(parse_scene(encode_example(f)), limits)


# ---------------------------------------------------------- point 1: implausible values


def test_synthetic_scenes_pass() -> None:
    for seed in range(6):
        validate_scene(parse_scene(encode_example(make_features(seed))))
        validate_scene(parse_scenario(encode_scenario(make_features(seed)), version="1.1"))


@pytest.mark.parametrize("value", [1e30, -1e30, 3e38, 1e7, 100_001.0])
def test_a_far_target_is_an_error(value: float) -> None:
    f = _features()
    slot = int(_targets(f)[0])
    _put(f, "x", slot, value)
    error = _scene_error(f)
    assert error.field == error.feature == "agents.xy" and error.limit == "max_coordinate"
    assert f"agent slot {slot} (object id {int(f['state/id'][slot])}, to predict" in str(error)
    assert f"step {CURRENT} (the current step)" in str(error)
    assert error.value[0] == np.float32(value)


@pytest.mark.parametrize("offset", [1e7, 1e30])
def test_a_shifted_scene_is_an_error(offset: float) -> None:
    f = _features()
    _shift(f, offset)
    assert _scene_error(f).field == "agents.xy"


def test_far_roadgraph_points_and_signals_are_errors() -> None:
    f = _features()
    valid = np.flatnonzero(f["roadgraph_samples/valid"][:, 0] > 0)
    f["roadgraph_samples/xyz"][valid[5], 0] = 1e30
    error = _scene_error(f)
    assert error.field == "roadgraph.xy" and error.limit == "max_coordinate"
    assert f"polyline {int(f['roadgraph_samples/id'][valid[5], 0])}" in str(error)
    f = _features()
    step, slot = np.argwhere(f["traffic_light_state/current/valid"] > 0)[0]
    f["traffic_light_state/current/y"][step, slot] = -3e38
    error = _scene_error(f)
    assert error.field == "traffic_lights.xy" and f"signal slot {slot}" in str(error)


BOXES = [
    (0.0, "min_box_size"),
    (-1.3, "min_box_size"),
    (1e6, "max_box_size"),
    (50.5, "max_box_size"),
]


@pytest.mark.parametrize("field", ["length", "width"])
@pytest.mark.parametrize(("size", "limit"), BOXES)
def test_implausible_boxes_are_errors(field: str, size: float, limit: str) -> None:
    f = _features()
    slot = int(_targets(f)[1])
    _put(f, field, slot, size, step=CURRENT + 7)
    error = _scene_error(f)
    assert error.field == f"agents.{field}" and error.limit == limit
    assert f"agent slot {slot}" in str(error) and "step 17 (future)" in str(error)


@pytest.mark.parametrize("yaw", [1e30, -1e30, 26.0])
def test_implausible_yaw_is_an_error(yaw: float) -> None:
    f = _features()
    _put(f, "bbox_yaw", int(_targets(f)[0]), yaw, step=3)
    error = _scene_error(f)
    assert error.field == "agents.heading" and error.limit == "max_yaw"
    assert "step 3 (past)" in str(error)


def test_unwrapped_yaw_within_four_turns_is_fine() -> None:
    f = _features()
    _put(f, "bbox_yaw", int(_targets(f)[0]), 10.19)  # as a parked car of the real Scenario
    _put(f, "bbox_yaw", int(_targets(f)[1]), -5.2)
    _ok(f)


@pytest.mark.parametrize(("vx", "vy"), [(1e4, 0.0), (0.0, -3e38), (71.0, 71.0)])
def test_implausible_speed_is_an_error(vx: float, vy: float) -> None:
    f = _features()
    slot = _other_agent(f)
    valid = np.concatenate([f[f"state/{s}/valid"][slot] for s, _ in SEGMENTS])
    step = int(np.flatnonzero(valid)[0])
    _put(f, "velocity_x", slot, vx, step=step)
    _put(f, "velocity_y", slot, vy, step=step)
    error = _scene_error(f)
    assert error.field == "agents.velocity" and error.limit == "max_speed"
    f = _features()
    _put(f, "velocity_x", slot, 70.0, step=step)  # 99 m/s: fast, but not absurd
    _put(f, "velocity_y", slot, 70.0, step=step)
    _ok(f)


def test_invalid_states_are_not_checked() -> None:
    f = _features()
    slot = int(np.flatnonzero(f["state/id"] < 0)[0])  # a padding slot
    for field in ("x", "length", "bbox_yaw", "velocity_x"):
        _put(f, field, slot, 1e30)
    _ok(f)


def test_empty_scenario_id_is_an_error() -> None:
    f = _features()
    f["scenario/id"] = np.array([b""], dtype=object)
    error = _scene_error(f)
    assert error.field == "scenario_id" and "empty scenario_id" in str(error)


def test_too_long_scenario_id_is_an_error() -> None:
    f = _features()
    f["scenario/id"] = np.array([b"a" * 65], dtype=object)
    assert _scene_error(f).limit == "max_scenario_id_length"
    f["scenario/id"] = np.array([b"a" * 64], dtype=object)
    _ok(f)


def test_two_targets_with_one_id_are_an_error() -> None:
    f = _features()
    a, b = (int(s) for s in _targets(f)[:2])
    f["state/id"][b] = f["state/id"][a]
    error = _scene_error(f)
    assert error.field == "agents.id" and error.value == int(f["state/id"][a])
    assert f"duplicate object id {int(f['state/id'][a])}" in str(error)
    assert f"agent slot {a} (to predict" in str(error)
    assert f"agent slot {b} (to predict" in str(error)


def test_a_target_sharing_its_id_with_another_agent_is_an_error() -> None:
    f = _features()
    target, other = int(_targets(f)[0]), _other_agent(f)
    f["state/id"][other] = f["state/id"][target]
    error = _scene_error(f)
    assert error.field == "agents.id"
    assert f"agent slot {min(target, other)}" in str(error)
    assert f"agent slot {max(target, other)}" in str(error)


def test_padding_slots_may_share_their_id() -> None:
    f = _features()
    assert (f["state/id"] == -1).sum() > 1  # every padding slot has id -1
    _ok(f)


def test_negative_id_is_an_error() -> None:
    f = _features()
    f["state/id"][_other_agent(f)] = -5
    error = _scene_error(f)
    assert error.field == "agents.id" and "negative object id -5" in str(error)


# -------------------------------------------------- point 2: casts that would change values


def _parse_error(f: Features) -> FeatureValueError:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's "invalid value encountered in cast"
        with pytest.raises(FeatureValueError) as info:
            parse_scene(encode_example(f), source=SRC, index=3)
    assert info.value.source == SRC and info.value.index == 3
    return info.value


@pytest.mark.parametrize(
    ("value", "why"),
    [(1e20, "beyond the int64 range"), (2.0**63, "beyond the int64 range"),
     (-(2.0**63), "beyond the int64 range"), (1.5, "not an integer"), (math.nan, "non-finite")],
)  # fmt: skip
def test_ids_that_a_cast_would_change_are_errors(value: float, why: str) -> None:
    f = _features()
    slot = int(_targets(f)[0])
    f["state/id"][slot] = value
    error = _parse_error(f)
    assert error.feature == "state/id" and f"agent slot {slot}" in str(error) and why in str(error)


@pytest.mark.parametrize("value", [2.5, -0.5])
def test_non_integer_types_are_errors(value: float) -> None:
    f = _features()
    f["state/type"][int(_targets(f)[0])] = value
    error = _parse_error(f)
    assert error.feature == "state/type" and "not an integer" in str(error)


@pytest.mark.parametrize("value", [300.0, 1e10, -1.0, 5.0])
def test_types_outside_womds_codes_are_errors(value: float) -> None:
    f = _features()
    slot = int(_targets(f)[0])
    f["state/type"][slot] = value
    error = _scene_error(f)  # int8 in the store would make 300 -> 44, 1e10 -> 0
    assert error.field == "agents.type" and error.value == int(value)
    assert f"agent slot {slot}" in str(error)


def test_padding_slots_with_garbage_ids_become_minus_one_without_a_warning() -> None:
    f = _features()
    pad = np.flatnonzero(f["state/id"] < 0)[:3]
    f["state/id"][pad] = [1e20, 1.5, math.nan]
    f["state/type"][pad] = [300.0, 2.5, math.inf]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        scene = parse_scene(encode_example(f))
    assert scene.agents.id[pad].tolist() == [-1, -1, -1]
    assert scene.agents.type[pad].tolist() == [300, -1, -1]  # never valid: not checked
    validate_scene(scene)


def test_roadgraph_types_outside_womds_codes_are_errors() -> None:
    f = _features()
    valid = np.flatnonzero(f["roadgraph_samples/valid"][:, 0] > 0)
    rid = f["roadgraph_samples/id"][valid[0], 0]
    f["roadgraph_samples/type"][f["roadgraph_samples/id"][:, 0] == rid] = 300
    error = _scene_error(f)
    assert error.field == "roadgraph.types" and f"polyline {rid}" in str(error)


@pytest.mark.parametrize("sid", [b"abc\x00", b"ab\x07c", b"\xc2\x9fabc", b"a\nb"])
def test_scenario_ids_with_control_characters_are_errors(sid: bytes) -> None:
    f = _features()
    f["scenario/id"] = np.array([sid], dtype=object)
    scene = parse_scene(encode_example(f))
    assert scene.scenario_id == sid.decode()  # kept as given, not truncated
    error = _scene_error(f)
    assert error.field == "scenario_id" and "control character" in str(error)


# --------------------------------------------------------------- Scenario records


def _scenario(mutate: Callable[[Scenario], None] | None = None) -> bytes:
    message = Scenario.FromString(encode_scenario(make_features(SEED)))
    if mutate is not None:
        mutate(message)
    return message.SerializeToString()


def _scenario_error(raw: bytes) -> ImplausibleValueError:
    scene = parse_scenario(raw, SRC, 2)
    with pytest.raises(ImplausibleValueError) as info:
        validate_scene(scene, source=SRC, index=2)
    assert str(info.value).startswith(f"{SRC} record 2: ")
    return info.value


def test_scenario_track_ids_that_float32_changes_are_errors() -> None:
    def big_id(m: Scenario) -> None:
        m.tracks[m.sdc_track_index].id = 2**24 + 1

    with pytest.raises(FieldValueError, match=r"16777217 .* would make it 16777216") as info:
        parse_scenario(_scenario(big_id), SRC, 2)
    assert info.value.field.startswith("tracks[") and info.value.field.endswith("].id")


def test_scenario_negative_and_duplicate_ids_are_errors() -> None:
    def negative(m: Scenario) -> None:
        m.tracks[m.sdc_track_index].id = -7

    assert "negative object id -7" in str(_scenario_error(_scenario(negative)))

    def duplicate(m: Scenario) -> None:
        a, b = (m.tracks_to_predict[k].track_index for k in range(2))
        m.tracks[b].id = m.tracks[a].id

    assert _scenario_error(_scenario(duplicate)).field == "agents.id"


def test_scenario_far_state_and_nul_in_scenario_id_are_errors() -> None:
    def far(m: Scenario) -> None:
        m.tracks[m.sdc_track_index].states[CURRENT].center_x = 1e30

    assert _scenario_error(_scenario(far)).field == "agents.xy"

    def nul(m: Scenario) -> None:
        m.scenario_id = "abc\x00"

    assert _scenario_error(_scenario(nul)).field == "scenario_id"


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        out.append((n & 0x7F) | (0x80 if n > 0x7F else 0))
        n >>= 7
        if not n:
            return bytes(out)


def test_scenario_object_type_outside_the_enum_is_unset() -> None:
    """proto2 closed enum: 300 is an unknown value, as protobuf reads it; the track has
    no type, so its states are invalid (Waymo's converter), and no 300 reaches a store."""
    message = Scenario.FromString(_scenario())
    last = message.tracks[-1]
    assert len(message.tracks) - 1 not in {message.sdc_track_index} | {
        t.track_index for t in message.tracks_to_predict
    }
    last.ClearField("object_type")
    track = last.SerializeToString() + b"\x10" + _varint(300)  # object_type = 300
    del message.tracks[-1]
    raw = message.SerializeToString() + b"\x12" + _varint(len(track)) + track
    assert Scenario.FromString(raw).tracks[-1].id == last.id
    scene = parse_scenario(raw)
    slot = np.flatnonzero(scene.agents.id == last.id)
    assert slot.size == 0 or not scene.agents.valid[slot].any()
    assert 300 not in scene.agents.type
    validate_scene(scene)


# ------------------------------------------------------------------ real records


@pytest.mark.parametrize("name", REAL)
def test_real_records_pass_with_the_default_limits(name: str) -> None:
    path = SHARED_WOMD / name
    if not path.is_file():
        pytest.skip(f"real WOMD record not found at {path}")
    scene = parse_record(next(iter_records(path))[1])
    validate_scene(scene)
    a = scene.agents
    # The documented ranges, well inside the limits.
    assert np.abs(a.xy[a.valid]).max() < DEFAULT_LIMITS.max_coordinate / 10
    assert a.length[a.valid].max() < 15 and a.width[a.valid].min() > 0.4
    assert np.abs(a.heading[a.valid]).max() < 10.2 < DEFAULT_LIMITS.max_yaw


# ----------------------------------------------------------- limits are parameters


def test_a_looser_limit_lets_a_record_through() -> None:
    f = _features()
    _put(f, "x", int(_targets(f)[0]), 2e5)
    _put(f, "length", _other_agent(f), 60.0, step=0)
    assert _scene_error(f).limit == "max_coordinate"
    loose = SceneLimits(max_coordinate=1e6)
    assert _scene_error(f, loose).limit == "max_box_size"
    _ok(f, DEFAULT_LIMITS.with_overrides(["max_coordinate=1e6", "max_box_size=inf"]))


def test_limit_overrides_are_checked() -> None:
    assert DEFAULT_LIMITS.with_overrides([]) is DEFAULT_LIMITS
    assert DEFAULT_LIMITS.with_overrides(["max_scenario_id_length=80"]).max_scenario_id_length == 80
    for bad in ("max_coordinate", "max_cordinate=1", "max_yaw=fast", "max_speed=-1", "max_yaw=nan"):
        with pytest.raises(ValueError, match="scene limit"):
            DEFAULT_LIMITS.with_overrides([bad])
    with pytest.raises(ValueError, match="scene limit"):
        ConvertOptions(spec=get_preset("motioncnn"), scene_limits=["max_box=1"])
    with pytest.raises(ValueError, match="min_box_size must be below"):
        SceneLimits(min_box_size=60.0)


# ------------------------------------------------------------ through the conversion


@pytest.fixture(scope="module")
def mixed_shard(tmp_path_factory: pytest.TempPathFactory) -> str:
    """Records: good, a target at x = 1e30, two targets with one id, good."""
    far, dup = _features(), _features()
    _put(far, "x", int(_targets(far)[0]), 1e30)
    a, b = _targets(dup)[:2]
    dup["state/id"][b] = dup["state/id"][a]
    for f, sid in ((far, "far"), (dup, "dup")):
        f["scenario/id"] = np.array([sid.encode()], dtype=object)
    good = [make_features(s, scenario_id=f"good{s}") for s in (1, 2)]
    path = tmp_path_factory.mktemp("mixed") / "mixed.tfrecord"
    write_records(path, [encode_example(f) for f in (good[0], far, dup, good[1])])
    return str(path)


def _options(**kw: object) -> ConvertOptions:
    return ConvertOptions(spec=get_preset("motioncnn"), **kw)  # type: ignore[arg-type]


def test_convert_fails_the_shard_naming_record_and_field(mixed_shard: str, tmp_path) -> None:
    with pytest.raises(ShardError, match=r"mixed\.tfrecord record 1: implausible agents\.xy"):
        convert([mixed_shard], str(tmp_path / "a.zarr"), _options())


def test_convert_skips_and_counts_with_skip_bad_records(mixed_shard: str, tmp_path) -> None:
    s = convert([mixed_shard], str(tmp_path / "b.zarr"), _options(skip_bad_records=True))
    assert s.skipped["bad record (ImplausibleValueError)"] == 2
    assert any("record 2: duplicate object id" in w for w in s.warnings)
    store = open_store(str(tmp_path / "b.zarr"))
    assert {store[i]["scenario_id"] for i in range(len(store))} == {"good1", "good2"}
    assert "scene_limits" not in store.attrs["options"]  # the default: recorded as before


def test_convert_with_looser_limits_keeps_the_far_record(mixed_shard: str, tmp_path) -> None:
    options = _options(skip_bad_records=True, scene_limits=["max_coordinate=inf"])
    s = convert([mixed_shard], str(tmp_path / "c.zarr"), options)
    assert s.skipped["bad record (ImplausibleValueError)"] == 1  # the duplicate ids only
    store = open_store(str(tmp_path / "c.zarr"))
    assert "far" in {store[i]["scenario_id"] for i in range(len(store))}
    assert store.attrs["options"]["scene_limits"] == ["max_coordinate=inf"]


def test_rasterkit_convert_command(mixed_shard: str, tmp_path) -> None:
    def run(name: str, *args: str):  # type: ignore[no-untyped-def]
        return CliRunner().invoke(
            cli, ["convert", mixed_shard, str(tmp_path / name), "-j", "1", *args]
        )

    r = run("a.zarr", "-q")
    assert r.exit_code == 1
    assert "mixed.tfrecord record 1: implausible agents.xy: position (1e+30" in r.output
    r = run("b.zarr", "--skip-bad-records")
    assert r.exit_code == 0, r.output
    assert "skipped: bad record (ImplausibleValueError): 2" in r.output
    r = run("c.zarr", "--skip-bad-records", "--scene-limit", "max_coordinate=inf")
    assert r.exit_code == 0, r.output
    assert "skipped: bad record (ImplausibleValueError): 1" in r.output
    recorded = open_store(str(tmp_path / "c.zarr")).attrs["options"]
    assert recorded["scene_limits"] == ["max_coordinate=inf"]
    r = run("d.zarr", "-q", "--scene-limit", "x=1")
    assert r.exit_code != 0 and "scene limit 'x=1'" in r.output


def test_shard_loader_validates_too(mixed_shard: str, tmp_path) -> None:
    from rasterkit.shard_index import ShardIndexError
    from rasterkit.shard_samples import open_shards

    with pytest.raises(ShardIndexError, match=r"record 1: implausible agents\.xy"):
        open_shards(mixed_shard, _options(), cache_dir=tmp_path / "cache")
    samples = open_shards(mixed_shard, _options(skip_bad_records=True), cache_dir=tmp_path / "c")
    assert samples.skipped["bad record (ImplausibleValueError)"] == 2
