"""Raster chunks in zarr shard files: where each lies, and decoding it.

"Shard" here is zarr's (one file of many chunks, the sharding codec); the TFRecord
shards a conversion reads are another thing. zarr indexing costs several times the
decompression when a reader wants one sample of a shard. :class:`ShardedRaster` takes a
raster array's ``zarr.json`` (the reader derives it from the root attributes:
:func:`rasterkit.store.format.raster_meta`) and knows where each sample's inner chunk
lies in its shard file and decodes it with numcodecs straight into the caller's buffer,
after checking that the chunk's header states the raster's size. It does no I/O itself:
the reader (:mod:`rasterkit.store.parts`) fetches the bytes. A layout it does not handle
raises :class:`Unsupported` (see docs/store-format.md, "Reading").
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import google_crc32c
import numpy as np

from rasterkit.errors import StoreError
from rasterkit.store.codecs import CODECS

__all__ = ["ShardedRaster", "Unsupported", "make_decoder"]


class Unsupported(StoreError):
    """A raster array whose layout or codecs the direct decoder does not handle (none
    that a rasterkit writer makes: the reader derives the layout from the root)."""


def make_decoder(
    codecs: list[Mapping[str, Any]],
) -> tuple[Callable[[bytes, np.ndarray], Any], Callable[[bytes], int | None], bool]:
    """(decode(src, out), decoded_size(src), has_crc32c) for a sharding codec's inner
    codec list; ``decoded_size`` reads the size a chunk decodes to from its header
    (None where the codec does not say), so that a chunk is never decoded into a
    buffer of another size without a word."""
    if not codecs or codecs[0].get("name") != "bytes":
        raise Unsupported("inner codecs do not start with bytes")
    rest = list(codecs[1:])
    crc = False
    if rest and rest[-1].get("name") == "crc32c":
        crc = True
        rest = rest[:-1]
    if len(rest) > 1:
        raise Unsupported("more than one bytes-to-bytes codec")
    name = rest[0].get("name") if rest else "none"
    if name not in CODECS:
        raise Unsupported(f"codec {name!r}")
    return CODECS[name].decode, CODECS[name].decoded_size, crc


class ShardedRaster:
    """The layout of one part's raster array (from its ``zarr.json``): shard keys, the
    shard index format, and the decoder of an inner chunk (one sample).

    ``prefix`` is the array's key in the store (``parts/<name>/raster``).
    """

    def __init__(self, meta: Mapping[str, Any], prefix: str):
        if meta.get("data_type") != "uint8" or len(meta.get("shape", ())) != 4:
            raise Unsupported("not a 4-d uint8 array")
        codecs = meta.get("codecs") or []
        if len(codecs) != 1 or codecs[0].get("name") != "sharding_indexed":
            raise Unsupported("not a sharded array")
        cfg = codecs[0].get("configuration") or {}
        shape = [int(v) for v in meta["shape"]]
        grid = meta.get("chunk_grid") or {}
        if grid.get("name") != "regular":
            raise Unsupported("irregular chunk grid")
        shard_shape = [int(v) for v in grid["configuration"]["chunk_shape"]]
        inner = [int(v) for v in cfg.get("chunk_shape", ())]
        if inner != [1, *shape[1:]] or shard_shape[1:] != shape[1:]:
            raise Unsupported("inner chunk is not one whole sample")
        index_codecs = [c.get("name") for c in cfg.get("index_codecs", [])]
        if index_codecs not in (["bytes"], ["bytes", "crc32c"]):
            raise Unsupported(f"index codecs {index_codecs}")
        endian = ((cfg["index_codecs"][0].get("configuration") or {}).get("endian")) or "little"
        self.index_dtype = np.dtype("<u8" if endian == "little" else ">u8")
        self.index_crc = index_codecs[-1] == "crc32c"
        self.index_at_end = cfg.get("index_location", "end") == "end"
        self.per_shard = shard_shape[0]
        self.index_size = 16 * self.per_shard + (4 if self.index_crc else 0)
        inner_codecs = list(cfg.get("codecs", []))
        self.decode, self.decoded_size, self.chunk_crc = make_decoder(inner_codecs)
        self.n = shape[0]
        self.item_shape = tuple(shape[1:])
        self.fill_value = int(meta.get("fill_value") or 0)
        self._key = _shard_key_function(meta, prefix, len(shape))

    def shard_key(self, shard: int) -> str:
        """The store key of shard file number ``shard``."""
        return self._key(shard)

    def parse_index(self, blob: bytes) -> np.ndarray:
        """The (per_shard, 2) little-endian uint64 (offset, nbytes) table of a shard
        index, its checksum verified."""
        if len(blob) != self.index_size:
            raise StoreError(
                f"shard index of {len(blob)} bytes, expected {self.index_size} (truncated shard)"
            )
        body = blob[: 16 * self.per_shard]
        if self.index_crc:
            stored = int.from_bytes(blob[-4:], "little")
            if google_crc32c.value(body) != stored:
                raise StoreError("shard index checksum mismatch (corrupt shard)")
        return np.frombuffer(body, dtype=self.index_dtype).reshape(self.per_shard, 2).astype("<u8")

    def decode_into(self, blob: bytes, out: np.ndarray) -> None:
        """Decode one inner chunk into ``out`` (one sample), its checksum verified;
        :class:`StoreError` if it does not decode."""
        if self.chunk_crc:
            if google_crc32c.value(blob[:-4]) != int.from_bytes(blob[-4:], "little"):
                raise StoreError("raster chunk checksum mismatch (corrupt shard)")
            blob = blob[:-4]
        size = self.decoded_size(blob)
        if size is not None and size != out.nbytes:
            raise StoreError(
                f"raster chunk decodes to {size} bytes where a raster of "
                f"{'x'.join(map(str, self.item_shape))} has {out.nbytes} (the root's "
                "raster_shape disagrees with the stored chunks)"
            )
        try:
            self.decode(blob, out)
        except Exception as exc:  # numcodecs says RuntimeError or ValueError
            raise StoreError(
                f"raster chunk does not decode (corrupt shard): {type(exc).__name__}: {exc}"
            ) from exc


def _shard_key_function(meta: Mapping[str, Any], prefix: str, ndim: int) -> Callable[[int], str]:
    """shard number -> store key, by the array's chunk key encoding."""
    enc = meta.get("chunk_key_encoding") or {"name": "default"}
    sep = (enc.get("configuration") or {}).get("separator")
    zeros = [0] * (ndim - 1)
    if enc.get("name") == "default":
        sep = sep or "/"
        return lambda s: prefix + "/c" + sep + sep.join(map(str, [s, *zeros]))
    if enc.get("name") == "v2":
        sep = sep or "."
        return lambda s: prefix + "/" + sep.join(map(str, [s, *zeros]))
    raise Unsupported(f"chunk key encoding {enc.get('name')!r}")
