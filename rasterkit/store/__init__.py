"""The rasterkit store: layout, writer and reader of converted rasters (zarr v3).

This package is the one place that knows the on-disk format. Start with
:func:`open_store` (:mod:`~rasterkit.store.reader`), :func:`create_store` and
:class:`StoreWriter` (the coordinator, :mod:`~rasterkit.store.writer`) and
:func:`write_part` / :class:`PartWriter` (the workers, :mod:`~rasterkit.store.part_writer`);
the schema is :data:`SCHEMA` (:mod:`~rasterkit.store.format`). The page below lists
every module of the package, one concern each.

Specification: docs/store-format.md, "The rasterkit store format (version 2)" (the
modules) and "Layout".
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
