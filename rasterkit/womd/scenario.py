"""Parse WOMD ``Scenario`` records (``uncompressed/scenario/`` shards) into :class:`Scene`.

:func:`parse_scenario` gives what :func:`rasterkit.womd.tf_example.parse_scene` gives
for the tf.Example that Waymo's converter makes of the same Scenario. The public API
of the Scenario reader; its parts: :mod:`~rasterkit.womd.scenario_conversion` (the
converter's parameters per WOMD version), :mod:`~rasterkit.womd.scenario_errors`,
:mod:`~rasterkit.womd.scenario_decode` (the compiled decoder, run on a record) and
:mod:`~rasterkit.womd.scenario_scene` (the scene's parts from the decoded arrays).

Specification (conversion rules, error policy, decoding): docs/womd-input.md,
"Scenario records".
"""

from __future__ import annotations

import numpy as np

from rasterkit.scene import CURRENT, N_STEPS, Scene
from rasterkit.womd.scenario_conversion import (
    CONVERSIONS,
    DEFAULT_VERSION,
    ScenarioConversion,
    conversion_for,
)
from rasterkit.womd.scenario_decode import (
    DecodedScenario,
    decode_scenario,
    decoder,
    not_a_scenario,
    track_loops,
)
from rasterkit.womd.scenario_errors import (
    FieldLengthError,
    FieldValueError,
    MissingFieldError,
    NotAScenarioError,
    ScenarioFieldError,
)
from rasterkit.womd.scenario_scene import agents, roadgraph, traffic_lights

__all__ = [
    "CONVERSIONS",
    "DEFAULT_VERSION",
    "FieldLengthError",
    "FieldValueError",
    "MissingFieldError",
    "NotAScenarioError",
    "ScenarioConversion",
    "ScenarioFieldError",
    "conversion_for",
    "parse_scenario",
    "warm_up",
]


def warm_up() -> None:
    """Compile the decoder now (or load it from numba's disk cache), rather than on
    the first record: worker processes forked afterwards inherit it."""
    parse_scenario(_warm_up_record())


def _scenario_id(d: DecodedScenario, source: str | None, index: int | None) -> str:
    w = decoder()
    start, end = d.count(w.M_SID_START), d.count(w.M_SID_END)
    if start < 0:
        raise MissingFieldError("missing field scenario_id", source, index, feature="scenario_id")
    value = d.raw[start:end]
    try:
        return value.decode("utf-8")
    except UnicodeDecodeError:
        raise FieldValueError(
            f"scenario_id {value!r} is not UTF-8", source, index, feature="scenario_id"
        ) from None


def _steps(d: DecodedScenario, source: str | None, index: int | None) -> int:
    """The number of steps of every track (91, or 11 for the testing split)."""
    w, columns = decoder(), track_loops()
    n = d.count(w.M_TIMESTAMPS)
    field = "timestamps_seconds"
    if n == 0:
        raise MissingFieldError(f"missing field {field}", source, index, feature=field)
    if n not in (N_STEPS, CURRENT + 1):
        raise FieldLengthError(
            f"{field} has {n} values, expected {N_STEPS} (or {CURRENT + 1}, history only)",
            source,
            index,
            feature=field,
        )
    counts = d.tracks[:, columns.T_STATES]
    bad = np.flatnonzero(counts != n)
    if bad.size:
        t = int(bad[0])
        raise FieldLengthError(
            f"tracks[{t}].states has {int(counts[t])} states (track id "
            f"{int(d.tracks[t, columns.T_ID])}), expected {n}, one per timestamps_seconds; "
            f"{bad.size} such track(s)",
            source,
            index,
            feature=f"tracks[{t}].states",
        )
    return n


def parse_scenario(
    raw: bytes,
    source: str | None = None,
    index: int | None = None,
    *,
    version: str | None = None,
    conversion: ScenarioConversion | None = None,
) -> Scene:
    """Decode one WOMD Scenario record straight into a :class:`Scene`.

    The scene is what :func:`~rasterkit.womd.tf_example.parse_scene` gives for the
    tf.Example Waymo's converter makes of this Scenario (docs/womd-input.md,
    "Scenario records").
    ``version`` (e.g. ``"1.1"``, ``"1.2"``; default :data:`DEFAULT_VERSION`) picks
    the conversion of that WOMD release (:data:`CONVERSIONS`); ``conversion`` gives
    one explicitly instead. ``source``/``index`` (shard and record position) are
    carried into every error. Raises the errors of that section's table.
    """
    conv = conversion if conversion is not None else conversion_for(version)
    d = decode_scenario(raw, source, index)
    w = decoder()
    n_tracks, n_features = d.count(w.M_TRACKS), d.count(w.M_FEATURES)
    if (
        n_tracks == 0
        and n_features == 0
        and d.count(w.M_SID_START) < 0
        and d.count(w.M_DMS) == 0
        and d.count(w.M_TTP) == 0
    ):
        raise NotAScenarioError(not_a_scenario(d.raw, "no Scenario field"), source, index)
    scenario_id = _scenario_id(d, source, index)
    for count, field in ((n_tracks, "tracks"), (n_features, "map_features")):
        if count == 0:
            raise MissingFieldError(f"missing field {field}", source, index, feature=field)
    _steps(d, source, index)
    return Scene(
        scenario_id=scenario_id,
        agents=agents(d, conv, source, index),
        roadgraph=roadgraph(d, conv, source, index),
        traffic_lights=traffic_lights(d, conv, source, index),
    )


def _warm_up_record() -> bytes:
    """A tiny valid Scenario (one track, one lane), for :func:`warm_up`."""
    from rasterkit.womd.scenario_pb import Scenario

    message = Scenario(scenario_id="warm-up", sdc_track_index=0)
    message.timestamps_seconds.extend([0.1 * t for t in range(N_STEPS)])
    track = message.tracks.add(id=1, object_type=1)
    for t in range(N_STEPS):
        track.states.add(center_x=t, center_y=0.0, length=4, width=2, valid=True)
    lane = message.map_features.add(id=1).lane
    for x in range(4):
        lane.polyline.add(x=float(x), y=0.0, z=0.0)
    message.dynamic_map_states.add().lane_states.add(lane=1, state=6)
    return message.SerializeToString()
