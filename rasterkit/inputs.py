"""Telling converted stores from TFRecord shards: the one place that decides.

Whatever reads samples (training, prediction, evaluation, submission, the commands)
takes either; :func:`classify_inputs` says which a list of inputs is, and
:func:`open_samples` opens it as a :class:`~rasterkit.sample_index.SampleSource`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from rasterkit.womd.tfrecord import is_url

if TYPE_CHECKING:
    from rasterkit.reading import ConvertOptions
    from rasterkit.sample_index import SampleSource

__all__ = ["Inputs", "classify_inputs", "is_store", "open_samples"]


def is_store(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` (a path or fsspec URL) is a rasterkit store (a directory with a
    ``zarr.json``) rather than TFRecord shards (files, globs, directories of shards)."""
    path = os.fspath(path)
    if is_url(path):
        import fsspec

        try:
            fs, root = fsspec.core.url_to_fs(path)
            return bool(fs.isfile(root.rstrip("/") + "/zarr.json"))
        except (OSError, ValueError, ImportError):
            return False
    return os.path.isfile(os.path.join(os.path.expanduser(path), "zarr.json"))


@dataclass(frozen=True)
class Inputs:
    """Inputs sorted out by :func:`classify_inputs`: ``kind`` is ``"stores"`` (``items``
    are store paths, URLs or opened stores, in the order given) or ``"shards"``
    (``items`` are TFRecord paths, globs, directories or URLs)."""

    kind: Literal["stores", "shards"]
    items: list[Any]

    @property
    def stores(self) -> bool:
        """Whether the inputs are converted stores."""
        return self.kind == "stores"


def classify_inputs(inputs: Any) -> Inputs:
    """Whether ``inputs`` (one path, URL or opened store, or a sequence of them) are
    stores or TFRecord shards. An opened store, or a directory with a ``zarr.json``, is
    a store; anything else names shards. Nothing given, or stores mixed with shards, is
    a ValueError naming the stores."""
    from rasterkit.store import Store

    items = [inputs] if isinstance(inputs, (str, os.PathLike, Store)) else list(inputs)
    if not items:
        raise ValueError("no inputs given: name stores or TFRecord shards")
    stores = [p for p in items if isinstance(p, Store) or is_store(p)]
    if len(stores) == len(items):
        return Inputs("stores", items)
    if stores:
        shown = ", ".join(str(getattr(s, "url", s)) for s in stores)
        raise ValueError(f"give stores or TFRecord shards, not both (stores: {shown})")
    return Inputs("shards", items)


def open_samples(
    inputs: str | os.PathLike[str] | Sequence[str | os.PathLike[str]] | Inputs,
    options: ConvertOptions | None = None,
    **shard_kwargs: Any,
) -> SampleSource:
    """One store (:func:`rasterkit.store.open_store`) or the TFRecord shards of
    ``inputs`` (:func:`rasterkit.shard_samples.open_shards` with ``options`` and
    ``shard_kwargs``), whichever they are (:func:`classify_inputs`, unless ``inputs``
    is its answer already). Several stores, or stores mixed with shards, are a
    ValueError."""
    found = inputs if isinstance(inputs, Inputs) else classify_inputs(inputs)
    if not found.stores:
        from rasterkit.shard_samples import open_shards

        return open_shards(found.items, options, **shard_kwargs)
    if len(found.items) > 1:
        shown = ", ".join(str(getattr(s, "url", s)) for s in found.items)
        raise ValueError(f"give one store or TFRecord shards, not {shown}")
    from rasterkit.store import Store, open_store

    item = found.items[0]
    return item if isinstance(item, Store) else open_store(item)
