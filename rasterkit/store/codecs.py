"""The compressors of a store's chunks, behind one registry (:data:`CODECS`).

A :class:`Codec` says, for one compressor, everything the store needs of it: the zarr
codec that declares it in an array's ``zarr.json``, the encoder of an inner chunk
(the bytes zarr's sharding codec writes), the decoder into a caller's buffer, and
the size a chunk decodes to as its header states. The writer, the array metadata and
the direct shard decoder look a codec up here by the ``name`` of its config (the
root's ``raster_codec``, or the name in a ``zarr.json``), so a new compressor is one
entry.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numcodecs.blosc
import numcodecs.zstd
import numpy as np
from zarr.codecs import BloscCodec, ZstdCodec

__all__ = ["CODECS", "Codec", "zstd_content_size"]

Config = Mapping[str, Any]


@dataclass(frozen=True)
class Codec:
    """One compressor (see the module docstring). ``zarr`` and ``encoder`` take the
    codec's config; ``decode(src, out)`` and ``decoded_size(src)`` a chunk's bytes
    (``decoded_size`` None where the header does not say)."""

    zarr: Callable[[Config], list[Any] | None]
    encoder: Callable[[Config], Callable[[np.ndarray], bytes]]
    decode: Callable[[bytes, np.ndarray], Any]
    decoded_size: Callable[[bytes], int | None]


def zstd_content_size(frame: bytes) -> int | None:
    """The decompressed size a zstd frame header states (RFC 8878, 3.1.1.1), or None
    where the frame does not say (or is not a zstd frame: decoding then fails)."""
    if len(frame) < 6 or frame[:4] != b"\x28\xb5\x2f\xfd":
        return None
    descriptor = frame[4]
    fcs_flag, single_segment, dict_flag = descriptor >> 6, (descriptor >> 5) & 1, descriptor & 3
    size = (1 if single_segment else 0, 2, 4, 8)[fcs_flag]
    if not size:
        return None
    start = 5 + (0 if single_segment else 1) + (0, 1, 2, 4)[dict_flag]
    value = int.from_bytes(frame[start : start + size], "little")
    return value + 256 if size == 2 else value


def _copy_into(src: bytes, out: np.ndarray) -> None:
    out.reshape(-1)[:] = np.frombuffer(src, dtype=np.uint8)


def _zstd_encoder(config: Config) -> Callable[[np.ndarray], bytes]:
    zstd = numcodecs.zstd.Zstd(level=int(config.get("level", 1)), checksum=False)
    return lambda a: bytes(zstd.encode(a))


_SHUFFLES = {"noshuffle": 0, "shuffle": 1, "bitshuffle": 2}


def _blosc_zarr(config: Config) -> list[Any]:
    return [
        BloscCodec(
            cname=config.get("cname", "zstd"),
            clevel=int(config.get("clevel", 5)),
            shuffle=config.get("shuffle", "bitshuffle"),
            typesize=1,
            blocksize=int(config.get("blocksize", 0)),
        )
    ]


def _blosc_encoder(config: Config) -> Callable[[np.ndarray], bytes]:
    blosc = numcodecs.blosc.Blosc(
        cname=config.get("cname", "zstd"),
        clevel=int(config.get("clevel", 5)),
        shuffle=_SHUFFLES[config.get("shuffle", "bitshuffle")],
        blocksize=int(config.get("blocksize", 0)),
    )
    return lambda a: bytes(blosc.encode(a))


#: The compressors, by the ``name`` of their config (and of their zarr codec).
CODECS: dict[str, Codec] = {
    "zstd": Codec(
        zarr=lambda c: [ZstdCodec(level=int(c.get("level", 1)), checksum=False)],
        encoder=_zstd_encoder,
        decode=numcodecs.zstd.decompress,
        decoded_size=zstd_content_size,
    ),
    "blosc": Codec(
        zarr=_blosc_zarr,
        encoder=_blosc_encoder,
        decode=numcodecs.blosc.decompress,
        # the blosc header: version, versionlz, flags, typesize, then nbytes (uint32 LE)
        decoded_size=lambda src: int.from_bytes(src[4:8], "little"),
    ),
    "none": Codec(
        zarr=lambda c: None,
        encoder=lambda c: lambda a: a.tobytes(),
        decode=_copy_into,
        decoded_size=len,
    ),
}
