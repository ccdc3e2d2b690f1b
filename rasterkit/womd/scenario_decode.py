"""Running the compiled Scenario decoder on a record: its compiled modules, loaded on
first use, the per-thread arrays it fills, and protobuf for the records it cannot
read. How the decoding works and why it is compiled: docs/womd-input.md, "The
compiled Scenario decoder".
"""

from __future__ import annotations

import importlib
import threading
from dataclasses import dataclass
from types import ModuleType

import numpy as np
from google.protobuf.message import DecodeError

from rasterkit.womd.detect import UnknownFormatError, detect_format
from rasterkit.womd.scenario_errors import NotAScenarioError

__all__ = ["DecodedScenario", "decode_scenario", "decoder", "map_loops", "not_a_scenario"]
__all__ += ["run_decoder", "track_loops"]

_COMPILED: dict[str, ModuleType] = {}


def _compiled(name: str) -> ModuleType:
    """The compiled module ``rasterkit.womd.<name>``, imported on first use (numba's
    import is slow, and tf.Example conversions never need it). Threads that ask at
    once wait for one import: the import system locks each module while it loads."""
    module = _COMPILED.get(name)
    if module is None:
        module = _COMPILED[name] = importlib.import_module(f"rasterkit.womd.{name}")
    return module


def decoder() -> ModuleType:
    """The wire-format decoder (:mod:`rasterkit.womd._scenario_wire`)."""
    return _compiled("_scenario_wire")


def track_loops() -> ModuleType:
    """The agent slot loops and the columns of the tracks array
    (:mod:`rasterkit.womd._scenario_tracks`)."""
    return _compiled("_scenario_tracks")


def map_loops() -> ModuleType:
    """The roadgraph and traffic-light loops (:mod:`rasterkit.womd._scenario_map`)."""
    return _compiled("_scenario_map")


class _Scratch(threading.local):
    """Per-thread output arrays of the decoder, reused from record to record."""

    size = -1
    arrays: tuple[np.ndarray, ...] = ()


_SCRATCH = _Scratch()


def _allocate(n: int, guaranteed: bool) -> tuple[np.ndarray, ...]:
    """Decoder arrays for a record of ``n`` bytes: sized from WOMD's layouts (a track
    takes 1 kB or more, a map point 29 bytes...), or to the bound that always holds
    (every item takes two bytes or more)."""
    w = decoder()
    if guaranteed:
        rows = dict.fromkeys(("tracks", "dms", "lanes", "feats", "points", "ttp"), n // 2 + 1)
        rows["ooi"] = n + 1
    else:
        rows = dict(
            tracks=n // 512 + 64,
            dms=n // 64 + 128,
            lanes=n // 16 + 128,
            feats=n // 16 + 128,
            points=n // 16 + 256,
            ttp=n // 64 + 32,
            ooi=n // 16 + 32,
        )
    return (
        np.zeros(w.N_META, np.int64),
        np.empty((rows["tracks"], 7), np.int64),
        np.empty((rows["tracks"], 2), np.uint64),
        np.empty(2, np.uint64),
        np.empty(5, np.uint32),
        np.empty((rows["dms"], 2), np.int64),
        np.empty((rows["lanes"], 2), np.int64),
        np.empty((rows["lanes"], 2), np.uint64),
        np.empty((rows["feats"], 5), np.int64),
        np.empty((rows["points"], 3), np.uint64),
        np.empty((rows["ttp"], 2), np.int64),
        np.empty(rows["ooi"], np.int64),
    )


@dataclass
class DecodedScenario:
    """The decoder's arrays, trimmed to their counts (views into the scratch arrays:
    valid until the next record of this thread)."""

    raw: bytes
    buf: np.ndarray  # the record as uint8
    meta: np.ndarray
    tracks: np.ndarray  # (T, 7) see _scenario_tracks.T_*
    tcur: np.ndarray  # (T, 2) uint64 bits of center_x, center_y at the current step
    b64: np.ndarray  # scratch of fill_slots
    b32: np.ndarray
    dms: np.ndarray  # (D, 2) first lane state, end
    lints: np.ndarray  # (L, 2) lane id, state
    lbits: np.ndarray  # (L, 2) uint64 bits of stop_point x, y
    feats: np.ndarray  # (F, 5) id, kind, subtype (-1 unset), first point, end
    pbits: np.ndarray  # (P, 3) uint64 bits of x, y, z
    ttp: np.ndarray  # (R, 2) track_index, difficulty
    ooi: np.ndarray  # (O,) object ids

    def count(self, key: int) -> int:
        """The decoder's ``meta[key]`` (a count, or a scalar field)."""
        return int(self.meta[key])


def run_decoder(raw: bytes) -> DecodedScenario | None:
    """Decode with the compiled walker; None when it cannot read the record."""
    w = decoder()
    n = len(raw)
    buf = np.frombuffer(raw, np.uint8)
    if _SCRATCH.size < n:
        size = max(n, int(_SCRATCH.size * 1.25))
        _SCRATCH.arrays = _allocate(size, guaranteed=False)
        _SCRATCH.size = size
    arrays = _SCRATCH.arrays
    status = w.decode(buf, *arrays)
    if status == w.ERR_CAPACITY:  # denser than any WOMD record: the sure bound, once
        arrays = _allocate(n, guaranteed=True)
        status = w.decode(buf, *arrays)
    if status != 0:
        return None
    meta, tracks, tcur, b64, b32, *rest = arrays
    counts = (w.M_DMS, w.M_LANE_STATES, w.M_LANE_STATES, w.M_FEATURES, w.M_POINTS, w.M_TTP)
    trimmed = [a[: meta[k]] for a, k in zip(rest, (*counts, w.M_OOI))]
    n_tracks = meta[w.M_TRACKS]
    return DecodedScenario(raw, buf, meta, tracks[:n_tracks], tcur[:n_tracks], b64, b32, *trimmed)


def decode_scenario(raw: bytes, source: str | None, index: int | None) -> DecodedScenario:
    """The decoded record, or :class:`NotAScenarioError`. Records the compiled walker
    cannot read go to protobuf: an error there means the bytes are no Scenario; a
    message protobuf accepts is re-serialized without unknown fields and decoded."""
    if not isinstance(raw, bytes):
        raw = bytes(raw)
    decoded = run_decoder(raw)
    if decoded is not None:
        return decoded
    from rasterkit.womd.scenario_pb import Scenario

    try:
        message = Scenario.FromString(raw)
    except (DecodeError, TypeError) as exc:
        raise NotAScenarioError(not_a_scenario(raw, f"protobuf: {exc}"), source, index) from None
    message.DiscardUnknownFields()
    decoded = run_decoder(message.SerializeToString())
    if decoded is None:  # cannot happen: protobuf writes what it accepts canonically
        raise NotAScenarioError("record could not be decoded as a Scenario", source, index)
    return decoded


def not_a_scenario(raw: bytes, detail: str) -> str:
    """The reason a record is not a Scenario: that it is a tf.Example, when it is one,
    else ``detail``."""
    try:
        kind = detect_format(raw)
    except UnknownFormatError:
        kind = None
    if kind == "tf_example":
        return "record is a tf.Example, not a Scenario (a tf_example shard?)"
    return f"record is not a WOMD Scenario ({detail})"
