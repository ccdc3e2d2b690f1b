"""TFRecord shards read like a store: samples rasterized on demand, in any order.

:func:`open_shards` indexes the shards (:mod:`rasterkit.shard_index`) and returns
:class:`ShardSamples`, a :class:`~rasterkit.sample_index.SampleSource` of exactly the
samples ``rasterkit convert`` would write for the same inputs and options, byte for byte
and in the same order; :meth:`ShardSamples.render` is the loader's entry.

Specification: docs/model.md, "Training from TFRecord shards" ("Same samples as the
store") and "The index".
"""

from __future__ import annotations

import os
from collections import Counter, OrderedDict
from collections.abc import Callable, Sequence
from typing import IO, Any

import numpy as np

from rasterkit.errors import RasterkitError, RecordError
from rasterkit.frame import AgentFrame
from rasterkit.presets import SpecOptions
from rasterkit.rasterize import Rasterizer
from rasterkit.reading import ConvertOptions, read_scene
from rasterkit.sample_index import PartIndex
from rasterkit.samples import sample_arrays, scene_arrays
from rasterkit.scene import Scene
from rasterkit.shard_index import ShardIndex, fingerprint, index_shards
from rasterkit.store.format import N_AGENT_SLOTS, SCHEMA, SMALL_SAMPLE_FIELDS, part_name
from rasterkit.womd.formats import ShardFormat
from rasterkit.womd.tfrecord import open_source, read_record_at, resolve_inputs

__all__ = ["FrameAdjust", "ShardSamples", "open_shards"]

#: Moves the agent frames of some samples (global indices, their frames) -> new frames.
FrameAdjust = Callable[[np.ndarray, list[AgentFrame]], list[AgentFrame]]

#: The per-sample fields :meth:`ShardSamples.render` returns for moved frames.
FRAME_FIELDS = ("future_xy", "future_valid", "history_xy", "history_valid", "current_xy", "yaw")

# How samples[i] returns each small field, as Store does: integer scalars as int.
_FIELD_KINDS: tuple[tuple[str, str], ...] = tuple(
    (k, "int" if not SCHEMA[k].shape and np.dtype(SCHEMA[k].dtype).kind in "iu" else "np")
    for k in SMALL_SAMPLE_FIELDS
)


class ShardSamples:
    """The samples of indexed TFRecord shards (see the module doc). Make one with
    :func:`open_shards`.

    ``samples[i]`` returns what ``store[i]`` of the converted store returns (``raster``
    and every small field, ``scenario_id``, ``part``, ``global_scene_index``, ``index``);
    part names are those the conversion gives the shards.
    """

    _FILE_CACHE = 32
    _SCENE_CACHE = 4

    def __init__(self, indexes: Sequence[ShardIndex], options: ConvertOptions) -> None:
        self.indexes = list(indexes)
        self.options = options
        self.sources = [ix.source for ix in self.indexes]
        width = max(5, len(str(len(self.sources) - 1)))
        self.parts = [part_name(k, width) for k in range(len(self.sources))]
        self._index = PartIndex(
            self.parts,
            [ix.n_samples for ix in self.indexes],
            [ix.n_scenes for ix in self.indexes],
        )
        spec = options.spec.to_dict()
        self._spec = spec
        g = options.spec.geometry
        self.raster_shape: tuple[int, int, int] = (len(spec["channel_names"]), g.height, g.width)
        self._fields: dict[str, np.ndarray] | None = None
        self._reset()

    def _reset(self) -> None:
        """Per-process state: open files, parsed scenes, the rasterizer."""
        self._pid = os.getpid()
        self._files: OrderedDict[int, IO[bytes]] = OrderedDict()
        self._scenes: OrderedDict[tuple[int, int], Scene] = OrderedDict()
        self._formats: dict[int, ShardFormat] = {}
        self._rasterizer: Rasterizer | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        for k in ("_files", "_scenes", "_formats", "_rasterizer", "_pid"):
            state.pop(k)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._reset()

    def close(self) -> None:
        """Close the open shard files (reading again re-opens them)."""
        if self._pid == os.getpid():
            for f in self._files.values():
                f.close()
        self._files.clear()

    # -- description

    @property
    def url(self) -> str:
        """A name for the inputs: the first shard, and how many there are."""
        if not self.sources:
            return "no shards"
        more = f" (+{len(self.sources) - 1} shards)" if len(self.sources) > 1 else ""
        return self.sources[0] + more

    @property
    def channel_names(self) -> list[str]:
        """Raster channel names, in channel order."""
        return list(self._spec["channel_names"])

    @property
    def raster_spec(self) -> dict[str, Any]:
        """The raster spec dict, as a store converted with it records it."""
        return dict(self._spec)

    @property
    def n_scenes(self) -> int:
        """Scenes with samples, over all shards."""
        return self._index.n_scenes

    def __len__(self) -> int:
        return self._index.n_samples

    def __repr__(self) -> str:
        return f"<rasterkit ShardSamples {self.url!r}: {len(self)} samples>"

    @property
    def skipped(self) -> dict[str, int]:
        """What the selection and the bad-record policy skipped, counted by reason."""
        total: Counter = Counter()
        for ix in self.indexes:
            total.update(ix.skipped)
        return dict(sorted(total.items()))

    @property
    def attrs(self) -> dict[str, Any]:
        """What a store converted from these shards records in its attributes: the
        raster spec, channels and shape, the conversion options and every source."""
        return {
            "format": "rasterkit.shards",
            "raster": self.raster_spec,
            "channel_names": self.channel_names,
            "raster_shape": list(self.raster_shape),
            "n_agent_slots": N_AGENT_SLOTS,
            "sources": [{**ix.source_info(), "part": p} for ix, p in zip(self.indexes, self.parts)],
            "options": {**self.options.store_options(), "inputs": list(self.sources)},
            "totals": {"parts": len(self.parts), "samples": len(self), "scenes": self.n_scenes},
        }

    # -- small fields

    @property
    def sample_fields(self) -> dict[str, np.ndarray]:
        """Every small per-sample field over all shards, plus ``scenario_id``,
        ``part_index`` and ``global_scene_index``: as ``Store.sample_fields``."""
        if self._fields is None:
            out = {
                k: np.concatenate([ix.fields[k] for ix in self.indexes])
                for k in SMALL_SAMPLE_FIELDS
            }
            ids = [ix.scenario_id for ix in self.indexes]
            out.update(self._index.layout_fields(out["scene_index"], ids))
            # The indexes' fields become views into the global arrays, not copies.
            for ix, views in zip(self.indexes, self._index.part_views(out, SMALL_SAMPLE_FIELDS)):
                ix.fields = views
            self._fields = out
        return self._fields

    def locate(self, index: int) -> tuple[str, int]:
        """(part name, index within the shard's samples) of sample ``index``."""
        k, j = self._index.locate(self._index.norm(index))
        return self.parts[k], j

    # -- records and scenes

    def _file(self, k: int) -> IO[bytes]:
        """Shard ``k`` open for reading (checked unchanged since it was indexed)."""
        if self._pid != os.getpid():  # forked: never share file objects
            self._reset()
        f = self._files.get(k)
        if f is not None:
            self._files.move_to_end(k)
            return f
        ix = self.indexes[k]
        if fingerprint(ix.source) != ix.fingerprint:
            raise RasterkitError(
                f"{ix.source} changed since it was indexed (size or modification time); "
                "open the shards again to index it anew"
            )
        f = self._files[k] = open_source(ix.source)
        while len(self._files) > self._FILE_CACHE:
            self._files.popitem(last=False)[1].close()
        return f

    def scene(self, k: int, record: int) -> Scene:
        """The parsed scene of record ``record`` of shard ``k`` (the last few are kept)."""
        key = (k, record)
        scene = self._scenes.get(key)
        if scene is not None:
            self._scenes.move_to_end(key)
            return scene
        ix = self.indexes[k]
        raw = read_record_at(self._file(k), int(ix.offsets[record]), ix.source, record)
        shard = self._formats.get(k)
        if shard is None:  # read the shard in the format its parsing pass found
            given = ix.format or self.options.input_format
            shard = ShardFormat(given, version=self.options.version, source=ix.source)
            self._formats[k] = shard
        scene = read_scene(raw, ix.source, record, self.options, Counter(), [], shard)
        if scene is None:
            raise RecordError("no longer parses, yet it did when indexed", ix.source, record)
        self._scenes[key] = scene
        while len(self._scenes) > self._SCENE_CACHE:
            self._scenes.popitem(last=False)
        return scene

    @property
    def rasterizer(self) -> Rasterizer:
        """This process's rasterizer of the spec (built on first use)."""
        if self._pid != os.getpid():
            self._reset()
        if self._rasterizer is None:
            self._rasterizer = Rasterizer(self.options.spec)
        return self._rasterizer

    # -- rasters

    def render(
        self,
        indices: Sequence[int] | np.ndarray,
        out: np.ndarray,
        adjust: FrameAdjust | None = None,
    ) -> dict[str, np.ndarray] | None:
        """Rasterize samples ``indices`` into ``out`` (N, C, H, W) uint8, in order.

        Samples of one record are drawn together: the record is read and parsed once,
        the layers prepare its scene once. ``adjust`` moves the agent frames first (it
        gets the samples' global indices and frames, returns the frames to draw from);
        then the :data:`FRAME_FIELDS` seen from the moved frames are returned, by row.
        """
        gidx = np.asarray(indices, np.int64).reshape(-1)
        if len(gidx) and (gidx.min() < 0 or gidx.max() >= len(self)):
            raise IndexError(f"sample indices out of range for {len(self)} samples")
        f = self.sample_fields
        shard = f["part_index"][gidx].astype(np.int64)
        record = f["record_index"][gidx].astype(np.int64)
        slot = f["agent_slot"][gidx]
        order = np.lexsort((record, shard))
        cuts = np.flatnonzero(np.diff(shard[order]) | np.diff(record[order])) + 1
        moved = _frame_fields(len(gidx)) if adjust is not None else None
        for rows in np.split(order, cuts) if len(order) else []:
            k, r = int(shard[rows[0]]), int(record[rows[0]])
            scene = self.scene(k, r)
            frames = self.rasterizer.frames(scene, slot[rows])
            if adjust is not None:
                frames = adjust(gidx[rows], frames)
            self.rasterizer.render(scene, frames, out, rows)
            if moved is not None:
                arrays = sample_arrays(scene, frames, out[rows])
                for name in FRAME_FIELDS:
                    moved[name][rows] = arrays[name]
        return moved

    # -- samples and scenes, as a store gives them

    def __getitem__(self, index: int) -> dict[str, Any]:
        i = self._index.norm(index)
        k, _ = self._index.locate(i)
        raster = np.empty((1, *self.raster_shape), np.uint8)
        self.render([i], raster)
        f = self.sample_fields
        out: dict[str, Any] = {"raster": raster[0]}
        for name, kind in _FIELD_KINDS:
            v = f[name][i]
            out[name] = v.item() if kind == "int" else v.copy()
        out["scenario_id"] = str(f["scenario_id"][i])
        out["part"] = self.parts[k]
        out["global_scene_index"] = int(f["global_scene_index"][i])
        out["index"] = i
        return out

    def get_raster(self, index: int, out: np.ndarray | None = None) -> np.ndarray:
        """The raster (C, H, W) uint8 of sample ``index``, into ``out`` if given."""
        if out is None:
            out = np.empty(self.raster_shape, np.uint8)
        self.render([self._index.norm(index)], out[None])
        return out

    def get_scene(self, key: int | tuple[str, int]) -> dict[str, Any]:
        """One scene's ground truth, as ``Store.get_scene`` gives it: ``scenario_id``,
        ``gt_trajectory`` (A, 91, 7), ``gt_valid``, ``gt_object_id``, ``gt_object_type``,
        ``part``, ``scene_index``; ``key`` is a global scene index or (part, scene)."""
        k, s = self._index.locate_scene(key)
        ix = self.indexes[k]
        arrays = scene_arrays(self.scene(k, int(ix.scene_record[s])))
        out: dict[str, Any] = {name: arrays[name][0] for name in arrays}
        out["scenario_id"] = str(out["scenario_id"])
        return {**out, "part": self.parts[k], "scene_index": s}

    def get_sample_scene(self, index: int) -> dict[str, Any]:
        """The ground-truth scene of sample ``index`` with its ``agent_slot`` and
        ``object_id`` added (as ``Store.get_sample_scene``)."""
        i = self._index.norm(index)
        f = self.sample_fields
        scene = self.get_scene(int(f["global_scene_index"][i]))
        scene["agent_slot"] = int(f["agent_slot"][i])
        scene["object_id"] = int(f["object_id"][i])
        return scene

    def summary_lines(self) -> list[str]:
        """What was indexed: shards, records, samples, skips, and the time the passes
        took (zero for the shards found in the cache)."""
        records = sum(ix.records for ix in self.indexes)
        seconds = sum(sum(ix.seconds.values()) for ix in self.indexes)
        cached = sum(1 for ix in self.indexes if not any(ix.seconds.values()))
        out = [
            f"{len(self.sources)} shards ({cached} indexed earlier): {len(self)} samples "
            f"from {records} records; indexing took {seconds:.1f} s"
        ]
        if self.skipped:
            out.append("skipped: " + ", ".join(f"{k}: {v}" for k, v in self.skipped.items()))
        return out


def _frame_fields(n: int) -> dict[str, np.ndarray]:
    """Empty arrays of :data:`FRAME_FIELDS` for ``n`` samples."""
    return {
        k: np.empty((n, *(int(s) for s in SCHEMA[k].shape)), SCHEMA[k].dtype) for k in FRAME_FIELDS
    }


def open_shards(
    inputs: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    options: ConvertOptions | None = None,
    *,
    cache_dir: str | os.PathLike[str] | None = None,
    workers: int = 1,
    on_shard: Callable[[ShardIndex], None] | None = None,
) -> ShardSamples:
    """Index the TFRecord shards of ``inputs`` (paths, globs, directories, fsspec URLs,
    as ``rasterkit convert`` takes them) for ``options`` (default: the default preset
    and selection) and return their samples.

    Indexes are cached (:func:`rasterkit.shard_index.cache_root`, or ``cache_dir``);
    shards not indexed yet are parsed on up to ``workers`` processes. Raises
    :class:`~rasterkit.shard_index.ShardIndexError` naming every shard (and record) that
    the conversion would fail on.
    """
    if options is None:
        options = ConvertOptions(spec=SpecOptions().spec())
    sources = resolve_inputs(inputs)
    indexes = index_shards(
        sources, options, cache_dir=cache_dir, workers=workers, on_shard=on_shard
    )
    return ShardSamples(indexes, options)
