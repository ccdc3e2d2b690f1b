"""What reads like a store, and where a sample or a scene lies among parts.

A converted :class:`~rasterkit.store.Store` and the TFRecord shards read in place
(:class:`~rasterkit.shard_samples.ShardSamples`) both answer :class:`SampleSource`:
samples by global index, the small fields as arrays, the scenes' ground truth. Both lay
their samples out the same way, as a sequence of parts (a converted shard each) of
samples and scenes, and both index them through one :class:`PartIndex`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["PartIndex", "SampleSource"]


@runtime_checkable
class SampleSource(Protocol):
    """What training, prediction, evaluation and submission read samples from: a store
    (:class:`~rasterkit.store.Store`) or TFRecord shards read in place
    (:class:`~rasterkit.shard_samples.ShardSamples`). For the same inputs and options
    both give the same samples, fields and scenes."""

    @property
    def url(self) -> str:
        """A name for the source (store root, or the shards)."""
        ...

    @property
    def parts(self) -> list[str]:
        """Part names, in sample order (one per converted shard)."""
        ...

    @property
    def n_scenes(self) -> int:
        """Scenes over all parts."""
        ...

    @property
    def raster_shape(self) -> tuple[int, int, int]:
        """(C, H, W) of one raster."""
        ...

    @property
    def channel_names(self) -> list[str]:
        """Raster channel names, in channel order."""
        ...

    @property
    def raster_spec(self) -> dict[str, Any]:
        """The raster spec, as a store records it."""
        ...

    @property
    def attrs(self) -> dict[str, Any]:
        """The store's attributes (or what a store converted from the shards records)."""
        ...

    @property
    def sample_fields(self) -> dict[str, np.ndarray]:
        """Every small per-sample field as one array over all samples, with
        ``scenario_id``, ``part_index`` and ``global_scene_index``."""
        ...

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> dict[str, Any]: ...

    def locate(self, index: int) -> tuple[str, int]:
        """(part name, index within the part) of sample ``index``."""
        ...

    def get_raster(self, index: int, out: np.ndarray | None = None) -> np.ndarray:
        """The raster (C, H, W) uint8 of sample ``index``."""
        ...

    def get_scene(self, key: int | tuple[str, int]) -> dict[str, Any]:
        """One scene's ground truth by global index or (part, scene in the part)."""
        ...

    def get_sample_scene(self, index: int) -> dict[str, Any]:
        """The ground-truth scene of sample ``index``, with its agent slot and id."""
        ...


class PartIndex:
    """Global sample and scene indices over a sequence of parts: normalising an index
    (negative counts from the end), finding the part of a sample or a scene, and the
    per-sample fields that follow from the layout (``part_index``,
    ``global_scene_index``, ``scenario_id``).

    ``names``, ``n_samples`` and ``n_scenes`` give the parts in order; ``noun`` names
    the whole in errors ("a store of 8 samples", "8 samples").
    """

    def __init__(
        self,
        names: Sequence[str],
        n_samples: Sequence[int],
        n_scenes: Sequence[int],
        noun: str = "",
    ) -> None:
        self.names = list(names)
        self.position = {name: p for p, name in enumerate(self.names)}
        self.n_part_scenes = [int(n) for n in n_scenes]
        self.starts = np.concatenate([[0], np.cumsum(n_samples, dtype=np.int64)]).astype(np.int64)
        self.scene_starts = np.concatenate([[0], np.cumsum(n_scenes, dtype=np.int64)]).astype(
            np.int64
        )
        self.n_samples = int(self.starts[-1])
        self.n_scenes = int(self.scene_starts[-1])
        self._of = f"{noun} of " if noun else ""

    def norm(self, index: int) -> int:
        """``index`` as a non-negative sample index; IndexError out of range."""
        i = int(index)
        if i < 0:
            i += self.n_samples
        if not 0 <= i < self.n_samples:
            raise IndexError(f"sample index out of range for {self._of}{self.n_samples} samples")
        return i

    def locate(self, i: int) -> tuple[int, int]:
        """(part number, index within the part) of normalised sample index ``i``."""
        p = int(np.searchsorted(self.starts, i, side="right")) - 1
        return p, i - int(self.starts[p])

    def locate_many(self, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(part numbers, indices within the parts) of normalised sample ``indices``."""
        part_of = np.searchsorted(self.starts, indices, side="right") - 1
        return part_of, indices - self.starts[part_of]

    def locate_scene(self, key: int | tuple[str, int]) -> tuple[int, int]:
        """(part number, scene index within the part) of a global scene index or a
        ``(part name, scene index in the part)`` pair; negative indices count from the
        end. KeyError for an unknown part, IndexError out of range."""
        if isinstance(key, tuple):
            name, s = key
            if name not in self.position:
                raise KeyError(f"no part {name!r}")
            p = self.position[name]
            n = self.n_part_scenes[p]
            s = int(s) + (n if int(s) < 0 else 0)
            if not 0 <= s < n:
                raise IndexError(f"scene {key[1]} out of range for part {name!r} ({n} scenes)")
            return p, s
        g = int(key) + (self.n_scenes if int(key) < 0 else 0)
        if not 0 <= g < self.n_scenes:
            raise IndexError(f"scene index out of range for {self._of}{self.n_scenes} scenes")
        p = int(np.searchsorted(self.scene_starts, g, side="right")) - 1
        return p, g - int(self.scene_starts[p])

    def global_scene(self, p: int, s: int) -> int:
        """The global scene index of scene ``s`` of part ``p``."""
        return int(self.scene_starts[p]) + int(s)

    def part_slice(self, p: int) -> slice:
        """The global sample indices of part ``p``."""
        return slice(int(self.starts[p]), int(self.starts[p + 1]))

    def layout_fields(
        self, scene_index: np.ndarray, scenario_ids: Sequence[np.ndarray]
    ) -> dict[str, np.ndarray]:
        """``part_index``, ``global_scene_index`` and ``scenario_id`` of every sample,
        from the samples' ``scene_index`` within their parts (all parts concatenated)
        and each part's scenario ids by scene."""
        sizes = np.diff(self.starts)
        out = {"part_index": np.repeat(np.arange(len(self.names), dtype=np.int32), sizes)}
        offsets = np.repeat(self.scene_starts[:-1], sizes)
        out["global_scene_index"] = offsets + scene_index.astype(np.int64)
        ids = np.concatenate(scenario_ids) if len(scenario_ids) else np.zeros((0,), dtype="U1")
        out["scenario_id"] = ids[out["global_scene_index"]]
        return out

    def part_views(
        self, fields: Mapping[str, np.ndarray], names: Sequence[str]
    ) -> list[dict[str, np.ndarray]]:
        """Per part, views of the global arrays ``fields[name]`` for ``names`` (so that a
        part's cached fields share the global arrays' memory)."""
        return [{k: fields[k][self.part_slice(p)] for k in names} for p in range(len(self.names))]
