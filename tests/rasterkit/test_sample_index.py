"""One way to read samples: the part index that both the store and the shards read in
place use, the interface they both answer, and the one function that tells stores from
shards."""

from __future__ import annotations

import itertools
import shutil
from pathlib import Path

import numpy as np
import pytest

from rasterkit.inputs import classify_inputs, is_store, open_samples
from rasterkit.presets import RasterSpec
from rasterkit.reading import ConvertOptions
from rasterkit.sample_index import PartIndex, SampleSource
from rasterkit.shard_index import CACHE_ENV
from rasterkit.shard_samples import ShardSamples
from rasterkit.store import Store, open_store

SIZES = [3, 0, 5, 1]
SCENES = [2, 0, 1, 1]
NAMES = ["00000", "00001", "00002", "00003"]


@pytest.fixture(autouse=True)
def _private_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "index-cache"))


def test_samples_and_scenes_are_located_as_the_parts_laid_end_to_end() -> None:
    index = PartIndex(NAMES, SIZES, SCENES, noun="a store")
    flat = [(p, j) for p, n in enumerate(SIZES) for j in range(n)]
    flat_scenes = [(p, s) for p, n in enumerate(SCENES) for s in range(n)]
    assert index.n_samples == len(flat) and index.n_scenes == len(flat_scenes)
    for i, want in enumerate(flat):
        assert index.locate(index.norm(i)) == want
        assert index.locate(index.norm(i - len(flat))) == want
    part_of, local = index.locate_many(np.arange(len(flat)))
    assert list(zip(part_of.tolist(), local.tolist())) == flat
    for g, want in enumerate(flat_scenes):
        assert index.locate_scene(g) == want
        assert index.locate_scene(g - len(flat_scenes)) == want
        assert index.locate_scene((NAMES[want[0]], want[1])) == want
        assert index.global_scene(*want) == g
    with pytest.raises(IndexError, match="a store of 9 samples"):
        index.norm(9)
    with pytest.raises(IndexError, match="out of range"):
        index.norm(-10)
    with pytest.raises(IndexError, match="part '00001'"):
        index.locate_scene(("00001", 0))
    with pytest.raises(KeyError, match="no part"):
        index.locate_scene(("nope", 0))


def test_layout_fields_follow_each_samples_scene() -> None:
    index = PartIndex(NAMES, SIZES, SCENES)
    scene_index = np.array([0, 1, 1, 0, 0, 0, 0, 0, 0])
    ids = [np.array(["a", "b"]), np.array([], "U1"), np.array(["c"]), np.array(["d"])]
    out = index.layout_fields(scene_index, ids)
    assert out["part_index"].tolist() == [0, 0, 0, 2, 2, 2, 2, 2, 3]
    assert out["global_scene_index"].tolist() == [0, 1, 1, 2, 2, 2, 2, 2, 3]
    assert out["scenario_id"].tolist() == list("abbcccccd")
    base = np.arange(9)
    views = index.part_views({"x": base}, ["x"])
    assert [v["x"].tolist() for v in views] == [[0, 1, 2], [], [3, 4, 5, 6, 7], [8]]
    assert all(np.shares_memory(v["x"], base) for v in views if len(v["x"]))


def _options(store: Store) -> ConvertOptions:
    return ConvertOptions(
        spec=RasterSpec.from_dict(store.raster_spec), selection=store.attrs["options"]["selection"]
    )


def test_store_and_shards_answer_the_same_interface_alike(small_store: str) -> None:
    store = open_store(small_store)
    shards = open_samples(store.attrs["options"]["inputs"], _options(store))
    assert isinstance(store, SampleSource) and isinstance(shards, SampleSource)
    assert isinstance(shards, ShardSamples)
    assert len(store) == len(shards) and store.parts == shards.parts
    for i in itertools.chain(range(len(store)), [-1, -len(store)]):
        assert store.locate(i) == shards.locate(i)
        a, b = store.get_sample_scene(i), shards.get_sample_scene(i)
        assert a["scenario_id"] == b["scenario_id"] and a["scene_index"] == b["scene_index"]
        assert np.array_equal(a["gt_trajectory"], b["gt_trajectory"])
    for k in ("part_index", "global_scene_index", "scenario_id", "scene_index"):
        assert np.array_equal(store.sample_fields[k], shards.sample_fields[k])
    for g in range(store.n_scenes):
        assert store.get_scene(g)["scenario_id"] == shards.get_scene(g)["scenario_id"]


def test_inputs_are_told_apart_in_one_place(small_store: str, tmp_path: Path) -> None:
    shard_paths = open_store(small_store).attrs["options"]["inputs"]
    assert is_store(small_store) and not is_store(shard_paths[0])
    assert not is_store(tmp_path / "missing")
    found = classify_inputs(small_store)
    assert found.stores and found.items == [small_store]
    found = classify_inputs(shard_paths)
    assert found.kind == "shards" and found.items == shard_paths
    assert classify_inputs([open_store(small_store)]).stores
    with pytest.raises(ValueError, match="not both"):
        classify_inputs([small_store, shard_paths[0]])
    with pytest.raises(ValueError, match="no inputs"):
        classify_inputs([])
    copy = tmp_path / "copy.zarr"
    shutil.copytree(small_store, copy)
    with pytest.raises(ValueError, match="give one store"):
        open_samples([small_store, str(copy)])
    assert isinstance(open_samples(str(copy)), Store)
