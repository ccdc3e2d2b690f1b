"""End-to-end conversion: determinism, resume after a kill, bad input, plugins, the CLI."""

from __future__ import annotations

import dataclasses
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from rasterkit.convert import ConvertOptions, ShardError, ShardTask, convert
from rasterkit.errors import LayerError, StoreError
from rasterkit.layers import available_layers, build_layer, register_layer
from rasterkit.presets import SpecOptions, get_preset
from rasterkit.store import UnfinalizedStoreWarning, open_store
from rasterkit.womd import corrupt_shard, write_example_dataset
from rasterkit_cli.rasterkit import main as cli

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parents[1]


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> list[str]:
    d = tmp_path_factory.mktemp("womd")
    return write_example_dataset(d, n_shards=3, scenarios_per_shard=3, seed=7)


def _options(**kw) -> ConvertOptions:
    return ConvertOptions(spec=kw.pop("spec", get_preset("motioncnn")), **kw)


def _assert_same_store(a_path, b_path) -> None:
    a, b = open_store(str(a_path)), open_store(str(b_path))
    assert len(a) == len(b) > 0
    fa, fb = a.sample_fields, b.sample_fields
    assert fa.keys() == fb.keys()
    for k in fa:
        np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)
    for i in range(len(a)):
        np.testing.assert_array_equal(a.get_raster(i), b.get_raster(i))
    for s in range(a.n_scenes):
        sa, sb = a.get_scene(s), b.get_scene(s)
        for k in sa:
            np.testing.assert_array_equal(sa[k], sb[k], err_msg=k)
    assert a.attrs["raster"] == b.attrs["raster"]
    strip = ("part",)
    src_a = [{k: v for k, v in s.items() if k not in strip} for s in a.attrs["sources"]]
    src_b = [{k: v for k, v in s.items() if k not in strip} for s in b.attrs["sources"]]
    assert src_a == src_b


def test_convert_writes_ordered_self_describing_store(shards, tmp_path):
    out = tmp_path / "s.zarr"
    summary = convert(shards, str(out), _options())
    store = open_store(str(out))
    assert len(store) == summary.samples > 0
    f = store.sample_fields
    # Ordered by source shard, record, agent slot.
    key = np.stack(
        [
            np.repeat(np.arange(len(store.parts)), [0] * 0 or _part_sizes(store)),
            f["record_index"],
            f["agent_slot"],
        ],
        axis=1,
    )
    assert (np.diff(key[:, 0] * 10**6 + key[:, 1] * 1000 + key[:, 2]) > 0).all()
    attrs = store.attrs
    assert attrs["format_version"] >= 1 and attrs["rasterkit_version"]
    assert attrs["raster"]["preset"] == "motioncnn"
    assert store.channel_names == attrs["raster"]["channel_names"]
    assert len(store.channel_names) == store[0]["raster"].shape[0] == 25
    assert [s["path"] for s in attrs["sources"]] == shards
    assert all(
        s["records"] == 3 and s["size"] == os.path.getsize(s["path"]) for s in attrs["sources"]
    )
    assert sum(s["samples"] for s in attrs["sources"]) == len(store)
    assert attrs["options"]["selection"] == "tracks_to_predict"


def _part_sizes(store) -> list[int]:
    return [p["samples"] for p in store.attrs["parts"]]


def test_selection_modes(shards, tmp_path):
    counts = {}
    for mode in ("tracks_to_predict", "all", "objects_of_interest"):
        out = tmp_path / f"{mode}.zarr"
        counts[mode] = convert(shards[:1], str(out), _options(selection=mode)).samples
    assert counts["all"] > counts["tracks_to_predict"] > 0
    assert counts["all"] >= counts["objects_of_interest"]


def test_same_store_with_one_or_two_workers(shards, tmp_path):
    convert(shards, str(tmp_path / "one.zarr"), _options(), workers=1)
    convert(shards, str(tmp_path / "two.zarr"), _options(), workers=2)
    _assert_same_store(tmp_path / "one.zarr", tmp_path / "two.zarr")


def test_existing_store_needs_overwrite_or_matching_resume(shards, tmp_path):
    out = str(tmp_path / "s.zarr")
    convert(shards[:1], out, _options(limit=1))
    with pytest.raises(StoreError):
        convert(shards[:1], out, _options(limit=1))
    root = Path(out, "zarr.json").read_bytes()
    refused = [
        (shards[:1], _options(limit=1, selection="all"), "options \\(selection\\)"),
        (shards[1:2], _options(limit=1), "options \\(inputs\\)"),
        (shards[:1], _options(limit=1, spec=get_preset("motioncnn-reference")), "raster spec"),
    ]
    for inputs, options, why in refused:
        with pytest.raises(StoreError, match=why):
            convert(inputs, out, options, resume=True)
        # A refused resume leaves the finished store as it was (finalized).
        assert Path(out, "zarr.json").read_bytes() == root
    s = convert(shards[:1], out, _options(limit=1), resume=True)
    assert s.shards_resumed == 1 and s.shards_done == 0
    s = convert(shards[:1], out, _options(limit=2), overwrite=True)
    assert s.records == 2


@pytest.mark.slow
def test_kill_minus_nine_then_resume_gives_the_same_store(tmp_path):
    src = write_example_dataset(tmp_path / "in", n_shards=4, scenarios_per_shard=4, seed=3)
    convert(src, str(tmp_path / "clean.zarr"), _options())
    out = tmp_path / "killed.zarr"
    cmd = [
        sys.executable,
        "-m",
        "rasterkit_cli.rasterkit",
        "convert",
        *src,
        str(out),
        "-j",
        "1",
        "-q",
    ]
    proc = subprocess.Popen(cmd, cwd=REPO)
    # A local part appears under its name only once committed (renamed into place).
    first = out / "parts" / "00000" / "zarr.json"
    deadline = time.time() + 120
    while not first.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.02)
    assert first.exists(), "the first part was never committed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    with pytest.warns(UnfinalizedStoreWarning, match="is not finalized"):
        partial = open_store(str(out))
    assert 0 < len(partial.parts) < 4  # only complete parts are visible
    assert len(partial) > 0
    summary = convert(src, str(out), _options(), resume=True)
    assert summary.shards_resumed == len(partial.parts)
    _assert_same_store(tmp_path / "clean.zarr", out)


def test_corrupt_shard_fails_with_shard_and_record_and_keeps_others(shards, tmp_path):
    bad = corrupt_shard(shards[1], tmp_path / "bad.tfrecord", mode="payload", record=1)
    out = str(tmp_path / "s.zarr")
    with pytest.raises(ShardError) as err:
        convert([shards[0], bad], out, _options())
    assert bad in str(err.value) and "record 1" in str(err.value)
    with pytest.warns(UnfinalizedStoreWarning, match="its 1 committed part"):
        store = open_store(out)  # not finalized: the run failed
    # The good shard is committed, nothing of the bad one.
    assert len(store.parts) == 1 and [s["path"] for s in store.attrs["sources"]] == [shards[0]]


def test_bad_records_are_skipped_and_counted_when_asked(tmp_path):
    from rasterkit.womd import encode_example, make_features

    good = make_features(1, scenario_id="good")
    nan = make_features(2, scenario_id="nan")
    valid = nan["state/current/valid"].reshape(-1) > 0
    x = nan["state/current/x"].reshape(-1).copy()
    x[np.flatnonzero(valid)[0]] = np.nan
    nan["state/current/x"] = x.reshape(nan["state/current/x"].shape)
    empty_map = make_features(3, scenario_id="nomap", empty_roadgraph=True)
    path = tmp_path / "mixed.tfrecord"
    from rasterkit.womd import write_records

    write_records(path, [encode_example(f) for f in (good, nan, empty_map)])
    with pytest.raises(ShardError, match="record 1"):
        convert([str(path)], str(tmp_path / "a.zarr"), _options())
    s = convert([str(path)], str(tmp_path / "b.zarr"), _options(skip_bad_records=True))
    assert sum(v for k, v in s.skipped.items() if k.startswith("bad record")) == 1
    store = open_store(str(tmp_path / "b.zarr"))
    ids = {store[i]["scenario_id"] for i in range(len(store))}
    assert ids == {"good", "nomap"}
    nomap = [store[i] for i in range(len(store)) if store[i]["scenario_id"] == "nomap"]
    assert all((r["raster"][:3] == 0).all() for r in nomap)  # empty roadgraph: empty map
    assert store.attrs["sources"][0]["skipped"]


def test_scene_without_agent_to_predict_is_counted(tmp_path):
    from rasterkit.womd import encode_example, make_features, write_records

    f = make_features(5, scenario_id="none", n_tracks_to_predict=0)
    write_records(tmp_path / "x.tfrecord", [encode_example(f)])
    s = convert([str(tmp_path / "x.tfrecord")], str(tmp_path / "x.zarr"), _options())
    assert s.samples == 0 and s.skipped["scene without an agent to predict"] == 1
    assert len(open_store(str(tmp_path / "x.zarr"))) == 0


def test_custom_layer_by_module_path(shards, tmp_path):
    spec = get_preset("motioncnn").with_layers(
        ["custom_layers:SpeedLayer", "target_history"],
        {"custom_layers:SpeedLayer": {"metres_per_second_at_255": 10}},
    )
    out = tmp_path / "speed.zarr"
    convert(shards[:1], str(out), _options(spec=spec))
    store = open_store(str(out))
    assert store.channel_names[0] == "speed" and len(store.channel_names) == 12
    layer_cfg = store.attrs["raster"]["layers"][0]
    assert layer_cfg["params"] == {"metres_per_second_at_255": 10.0}
    sample = store[0]
    # The target's own current box carries its speed, scaled as configured.
    scene = store.get_sample_scene(0)
    v = scene["gt_trajectory"][sample["agent_slot"], 10, 5:7]
    expected = int(np.clip(np.hypot(*v) / 10 * 255, 1, 255))
    assert sample["raster"][0, 112, 56] == expected


@pytest.mark.parametrize("key", ["speed", "my_pkg.layers:SpeedLayer"])
def test_param_of_a_module_path_layer_by_its_name_or_path(key, tmp_path, monkeypatch):
    """``--param`` reaches a layer given as ``module:Class`` (a dotted module) by the
    name the layer declares or by the path itself."""
    pkg = tmp_path / "my_pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    source = Path(__file__).with_name("custom_layers.py").read_text()
    (pkg / "layers.py").write_text(source)
    monkeypatch.syspath_prepend(str(tmp_path))
    spec = SpecOptions(
        "motioncnn",
        "roadmap,target_history,other_agents,my_pkg.layers:SpeedLayer",
        [f"{key}.metres_per_second_at_255=10", "roadmap.stop_sign_radius=2"],
    ).spec()
    assert [ls.layer for ls in spec.layers][-1] == "my_pkg.layers:SpeedLayer"
    assert spec.layers[-1].params == {"metres_per_second_at_255": "10"}
    assert spec.layers[0].params["stop_sign_radius"] == "2"
    with pytest.raises(LayerError, match="not in the spec: speedy"):
        SpecOptions("motioncnn", None, ["speedy.metres_per_second_at_255=10"]).spec()


def test_custom_layer_by_entry_point(tmp_path, monkeypatch):
    dist = tmp_path / "site" / "speed_plugin-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: speed-plugin\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[rasterkit.layers]\nspeed = custom_layers:SpeedLayer\n")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    assert available_layers()["speed"] == "custom_layers:SpeedLayer"
    assert (
        build_layer("speed", {"metres_per_second_at_255": "5"}).params.metres_per_second_at_255
        == 5.0
    )
    result = CliRunner().invoke(cli, ["layers"])
    assert result.exit_code == 0 and "speed  (custom_layers:SpeedLayer)" in result.output


def test_register_layer_and_bad_layer_errors():
    from custom_layers import SpeedLayer

    class Renamed(SpeedLayer):
        name = "speed_in_process"

    register_layer(Renamed)
    assert build_layer("speed_in_process").channel_names == ("speed",)
    with pytest.raises(LayerError, match="unknown layer 'nope'"):
        build_layer("nope")
    with pytest.raises(LayerError, match="no parameter 'bogus'"):
        build_layer("roadmap", {"bogus": "1"})
    with pytest.raises(LayerError, match="bad value"):
        build_layer("target_history", {"n_steps": "many"})
    with pytest.raises(LayerError, match="not a rasterkit Layer"):
        build_layer("os:getcwd")
    assert build_layer("other_agents", {"min_id": "none"}).params.min_id is None


def test_cli_example_info_show(tmp_path):
    runner = CliRunner()
    out = tmp_path / "ex.zarr"
    r = runner.invoke(cli, ["convert", "--example", str(out), "-j", "1"])
    assert r.exit_code == 0, r.output
    assert "samples written" in r.output
    r = runner.invoke(cli, ["info", str(out)])
    assert r.exit_code == 0 and "vehicle" in r.output and "KB/sample" in r.output
    png = tmp_path / "s.png"
    r = runner.invoke(cli, ["show", str(out), "0", "-o", str(png)])
    assert r.exit_code == 0, r.output
    import cv2

    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] >= 448 and img.std() > 10
    r = runner.invoke(cli, ["show", str(out), "100000", "-o", str(png)])
    assert r.exit_code != 0 and "out of range" in r.output

    # The example's shards are the same files every time: its store resumes (and a
    # damaged one is repaired) like any other.
    r = runner.invoke(cli, ["convert", "--example", str(out), "-j", "1", "--resume"])
    assert r.exit_code == 0, r.output
    assert "shards: 0 converted, 2 already done (of 2)" in r.output


def test_cli_layers_params_and_errors(shards, tmp_path):
    runner = CliRunner()
    out = tmp_path / "c.zarr"
    args = ["convert", shards[0], str(out), "-j", "1", "--limit", "1", "-q"]
    r = runner.invoke(cli, [*args, "--layers", "roadmap_reference,target_history"])
    assert r.exit_code == 0, r.output
    store = open_store(str(out))
    assert store.channel_names[:3] == ["map_r", "map_g", "map_b"] and len(store.channel_names) == 14
    assert store.attrs["raster"]["layers"][0]["class"].endswith(":ReferenceRoadmapLayer")
    r = runner.invoke(cli, [*args, "--overwrite", "--param", "roadmap.style=reference"])
    assert r.exit_code == 1 and "roadmap_reference" in r.output
    r = runner.invoke(cli, [*args, "--overwrite", "--layers", "nope"])
    assert r.exit_code == 1 and "unknown layer 'nope'" in r.output
    r = runner.invoke(cli, [*args, "--overwrite", "--param", "roadmap=1"])
    assert r.exit_code == 2 and "LAYER.PARAM=VALUE" in r.output
    r = runner.invoke(
        cli, ["convert", str(tmp_path / "missing*.tfrecord"), str(tmp_path / "m.zarr")]
    )
    assert r.exit_code == 1 and "missing" in r.output
    for command in ("convert", "layers", "presets", "info", "show"):
        r = runner.invoke(cli, [command, "--help"])
        assert r.exit_code == 0 and len(r.output) > 100


def test_cli_options_are_made_from_the_conversion_options(shards, tmp_path):
    """``convert``'s options come from ConvertOptions' fields: each flag sets its field,
    and the store records exactly what the same options give in Python."""
    flags = {d.name: d.long_flag if d.spec.cli else None for d in ConvertOptions.declared()}
    assert flags == {
        "selection": "--select",
        "limit": "--limit",
        "version": "--womd-version",
        "input_format": "--input-format",
        "skip_bad_records": "--skip-bad-records",
        "scene_limits": "--scene-limit",
        "raster_codec": "--codec",
        "shard_samples": None,  # not on the command line
    }
    runner = CliRunner()
    help_text = runner.invoke(cli, ["convert", "--help"]).output
    assert "convert [OPTIONS] INPUTS... OUTPUT.zarr" in help_text
    assert all(flag in help_text for flag in flags.values() if flag)
    assert "--shard-samples" not in help_text
    base = ["convert", shards[0], "-j", "1", "-q"]
    given = ["--select", "all", "--limit", "1", "--womd-version", "1.1", "--skip-bad-records"]
    for args, options in (
        (["--limit", "1"], _options(limit=1)),
        (
            [*given, "--codec", "zstd-1"],
            _options(
                selection="all",
                limit=1,
                version="1.1",
                skip_bad_records=True,
                raster_codec="zstd-1",
            ),
        ),
    ):
        out = tmp_path / f"o{len(args)}.zarr"
        r = runner.invoke(cli, [*base[:2], str(out), *base[2:], *args])
        assert r.exit_code == 0, r.output
        recorded = open_store(str(out)).attrs["options"]
        assert recorded == {**options.store_options(), "inputs": [shards[0]]}
        assert list(recorded) == [*options.store_options(), "inputs"]


def test_every_option_is_declared_with_its_description():
    @dataclasses.dataclass(frozen=True)
    class Extended(ConvertOptions):
        extra: int = 0  # a plain field: no help text, no flag

    with pytest.raises(TypeError, match=r"Extended\.extra is not declared with option\(\)"):
        Extended.declared()


def test_shard_task_carries_the_options_as_plain_data():
    options = _options(spec=get_preset("motioncnn-reference"), selection="all", limit=3)
    task = ShardTask("in.tfrecord", 0, "00000", "out.zarr", options.spec.to_dict(), {})
    task = dataclasses.replace(task, options=options.store_options())
    task = pickle.loads(pickle.dumps(task))
    rebuilt = task.convert_options()
    assert rebuilt.store_options() == options.store_options()
    assert rebuilt.spec.to_dict() == options.spec.to_dict()


def test_fsspec_memory_urls_in_and_out(shards):
    import fsspec

    fs = fsspec.filesystem("memory")
    fs.pipe_file("/womd-in/a.tfrecord", Path(shards[0]).read_bytes())
    fs.pipe_file("/womd-in/b.tfrecord", Path(shards[1]).read_bytes())
    s = convert(["memory://womd-in/*.tfrecord"], "memory://womd-out/s.zarr", _options(), workers=1)
    store = open_store("memory://womd-out/s.zarr")
    assert len(store) == s.samples > 0 and len(store.parts) == 2
    paths = [x["path"] for x in store.attrs["sources"]]
    assert [p.split("://")[0] for p in paths] == ["memory", "memory"]
    assert [p.rsplit("/", 2)[-2:] for p in paths] == [
        ["womd-in", "a.tfrecord"],
        ["womd-in", "b.tfrecord"],
    ]
    fs.rm("/womd-in", recursive=True)
    fs.rm("/womd-out", recursive=True)


def test_failed_authentication_is_one_clear_line(tmp_path):
    import fsspec

    calls = []

    class Denied(fsspec.AbstractFileSystem):
        protocol = "denied"

        def info(self, path, **kw):
            calls.append(path)
            raise PermissionError(f"403 Forbidden: {path}")

        ls = glob = info

    fsspec.register_implementation("denied", Denied, clobber=True)
    r = CliRunner().invoke(cli, ["convert", "denied://bucket/a.tfrecord", str(tmp_path / "o.zarr")])
    assert r.exit_code == 1
    lines = [x for x in r.output.splitlines() if x.strip()]
    assert lines == [
        "Error: cannot access denied://bucket/a.tfrecord: PermissionError: 403 Forbidden: "
        "bucket/a.tfrecord (check your credentials for denied://)"
    ]
    assert len(calls) == 1  # asked once, no retries
    assert not (tmp_path / "o.zarr").exists()
