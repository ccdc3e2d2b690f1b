"""The rasterkit store: layout, writer and reader of converted rasters (zarr v3).

This package is the one place that knows the on-disk format (documented in
``docs/store-format.md``). A conversion produces one zarr v3 group::

    OUTPUT.zarr/
      zarr.json                 root group; attributes describe the whole store
      parts/
        zarr.json               group
        00017/                  one committed part per input shard (source index)
          zarr.json             group; attributes: complete, n_samples, n_scenes, attrs,
                                records (the layouts below), manifest (size, crc32c of
                                every other file); the commit marker (written last, or
                                renamed into place)
          raster/               (N, C, H, W) uint8, sharded, one sample per inner chunk
          samples/              (N, 866) uint8: the small per-sample fields, one packed
                                record a sample
          scenes/               (S, R) uint8: the small per-scene fields
          gt_trajectory/ gt_valid/   the scenes' ground truth, sharded
        .tmp-00018-1a2b3c4d/    a part being written (never read)

Modules, one concern each:

* :mod:`~rasterkit.store.format`: the format itself: the schema (:data:`SCHEMA`),
  the arrays of a part and the record layouts, raster codecs, part names, format
  constants, field validation and the rule that says which parts are committed.
* :mod:`~rasterkit.store.codecs`: the compressors behind one registry (zarr codec,
  encoder, decoder, decoded size of a chunk, by name).
* :mod:`~rasterkit.store.location`: where a store lives (a local directory or an
  fsspec URL) and the file operations on it.
* :mod:`~rasterkit.store.writer`: the coordinator: :func:`create_store` makes the
  root group, or resumes a store, and returns a :class:`StoreWriter`, which records
  each committed part (:meth:`StoreWriter.record_part`) and finally
  :meth:`StoreWriter.finalize`-s the store.
* :mod:`~rasterkit.store.part_writer`: the workers: :func:`write_part` (or
  :class:`PartWriter`, to stream a large part shard by shard) writes and commits one
  part given the store's URL.
* :mod:`~rasterkit.store.reader`: :func:`open_store` returns a :class:`Store`, a
  random-access sequence of sample dicts; :meth:`Store.compressed_rasters` hands
  loaders the rasters as stored (:class:`CompressedRasters`).
* :mod:`~rasterkit.store.parts`: the reader's per-part handle (small fields, ground
  truth, rasters, shard index cache, file descriptors) and batched byte-range reads.
* :mod:`~rasterkit.store.chunks`: the hand-written decoder of the zarr v3 sharded
  raster arrays, which reads one sample without zarr indexing.
* :mod:`~rasterkit.store.open_checks`: what open and a part's first read check (the
  recorded parts against one listing, each part's commit marker against the root's
  counts), raising :class:`DamagedStoreError`.
* :mod:`~rasterkit.store.verify`: the per-part manifest (size and crc32c of every
  file) and :func:`verify_store`, the full check behind ``rasterkit verify``.
* :mod:`~rasterkit.store.upgrade`: ``rasterkit upgrade``, format 1 to format 2 in
  place.
"""

from rasterkit.store.format import (
    COMPLETE_KEY,
    DEFAULT_RASTER_CODEC,
    DEFAULT_SHARD_SAMPLES,
    FORMAT_NAME,
    FORMAT_VERSION,
    N_AGENT_SLOTS,
    RASTER_CODECS,
    SCHEMA,
    TMP_PREFIX,
    FieldSpec,
    part_name,
    validate_fields,
)
from rasterkit.store.open_checks import DamagedStoreError, UnfinalizedStoreWarning
from rasterkit.store.part_writer import PartWriter, write_part
from rasterkit.store.reader import CompressedRasters, Store, open_store
from rasterkit.store.verify import VerifyReport, verify_store
from rasterkit.store.writer import DuplicateScenarioWarning, StoreWriter, create_store

__all__ = [
    "COMPLETE_KEY",
    "DEFAULT_RASTER_CODEC",
    "DEFAULT_SHARD_SAMPLES",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "N_AGENT_SLOTS",
    "RASTER_CODECS",
    "SCHEMA",
    "TMP_PREFIX",
    "CompressedRasters",
    "DamagedStoreError",
    "DuplicateScenarioWarning",
    "FieldSpec",
    "PartWriter",
    "Store",
    "StoreWriter",
    "UnfinalizedStoreWarning",
    "VerifyReport",
    "create_store",
    "open_store",
    "part_name",
    "validate_fields",
    "verify_store",
    "write_part",
]
