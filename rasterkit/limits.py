"""Plausibility limits of a scene: values no real WOMD scene has are errors, not data.

:func:`validate_scene` raises :class:`ImplausibleValueError` (naming the shard, record,
field, agent, step and value) for a scene that breaks a limit of
:class:`SceneLimits` (the judgement calls, parameters) or a fixed rule (WOMD's codes,
unique non-negative ids, a sane scenario id); the conversion calls it on every record
right after parsing and repairing. Specification (each limit, its default and why,
the fixed rules, the cost): docs/user-guide.md, "Scene limits".
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass, fields, replace

import numpy as np

from rasterkit.errors import RecordError
from rasterkit.scene import (
    AGENT_TYPE_NAMES,
    CURRENT,
    ROADGRAPH_TYPE_NAMES,
    Agents,
    Roadgraph,
    Scene,
    TrafficLights,
)

__all__ = [
    "DEFAULT_LIMITS",
    "ROADGRAPH_CODES",
    "TRAFFIC_LIGHT_STATES",
    "ImplausibleValueError",
    "SceneLimits",
    "validate_scene",
]

#: Roadgraph types Waymo's converter writes: the named ones, road line (5) and road
#: edge (14) of unknown type, driveway (20, WOMD v1.2+). Never 4, nor above 20.
ROADGRAPH_CODES: frozenset[int] = frozenset(ROADGRAPH_TYPE_NAMES) | {5, 14, 20}
#: WOMD traffic-light states (unknown, arrow/plain/flashing stop, caution, go).
TRAFFIC_LIGHT_STATES = range(9)

_ROADGRAPH_LUT = np.zeros(max(ROADGRAPH_CODES) + 1, bool)
_ROADGRAPH_LUT[sorted(ROADGRAPH_CODES)] = True
_AGENT_TYPE_MAX = max(AGENT_TYPE_NAMES)
_CONTROL = re.compile(r"[\x00-\x1f\x7f-\x9f]")


@dataclass(frozen=True)
class SceneLimits:
    """The limits :func:`validate_scene` checks (docs/user-guide.md, "Scene limits", says how
    each default was chosen). Distances in metres, angles in radians, speeds in m/s; ``inf``
    switches a maximum off.

    Attributes:
        max_coordinate: largest |x| and |y| of a valid agent state, roadgraph point
            or valid traffic-light stop point.
        min_box_size: box length and width of a valid state must be greater.
        max_box_size: box length and width of a valid state must be at most this.
        max_yaw: largest |bbox_yaw| of a valid state.
        max_speed: largest speed (norm of velocity_x/y) of a valid state.
        max_scenario_id_length: most characters of a scenario id.
    """

    max_coordinate: float = 1e5
    min_box_size: float = 0.0
    max_box_size: float = 50.0
    max_yaw: float = 8 * math.pi
    max_speed: float = 100.0
    max_scenario_id_length: int = 64

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"scene limit {f.name} must be a number, got {value!r}")
            if math.isnan(value) or (f.name != "min_box_size" and value <= 0):
                raise ValueError(f"scene limit {f.name} must be positive, got {value!r}")
        if not self.min_box_size < self.max_box_size:
            raise ValueError("scene limit min_box_size must be below max_box_size")
        n = self.max_scenario_id_length
        if math.isfinite(n) and n != int(n):
            raise ValueError("scene limit max_scenario_id_length must be a whole number")

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The limits' names, in order."""
        return tuple(f.name for f in fields(cls))

    def with_overrides(self, items: Iterable[str]) -> SceneLimits:
        """A copy with ``NAME=VALUE`` items applied (as ``--scene-limit`` gives them).

        Raises ``ValueError`` naming the item for an unknown name or a bad value."""
        changes: dict[str, float] = {}
        for item in items:
            name, sep, text = str(item).partition("=")
            name = name.strip()
            if not sep or name not in self.names():
                raise ValueError(
                    f"scene limit {item!r} is not NAME=VALUE with NAME one of "
                    + ", ".join(self.names())
                )
            try:
                value = float(text)
            except ValueError:
                raise ValueError(f"scene limit {item!r}: {text!r} is not a number") from None
            if name == "max_scenario_id_length" and math.isfinite(value) and value.is_integer():
                value = int(value)
            changes[name] = value
        return replace(self, **changes) if changes else self


#: The default limits.
DEFAULT_LIMITS = SceneLimits()


class ImplausibleValueError(RecordError):
    """A scene value outside :class:`SceneLimits` or WOMD's codes.

    ``field`` (also ``feature``, as for the parsers' errors) is the scene field, e.g.
    ``agents.length``; ``value`` the first offending value; ``limit`` the name of the
    :class:`SceneLimits` attribute that it breaks (None for a fixed rule).
    """

    def __init__(
        self,
        message: str,
        source: str | None = None,
        index: int | None = None,
        *,
        field: str | None = None,
        value: object = None,
        limit: str | None = None,
    ):
        super().__init__(message, source, index)
        self.field = field
        self.value = value
        self.limit = limit

    @property
    def feature(self) -> str | None:
        """The scene field (the name parser errors use for the same attribute)."""
        return self.field

    def at(self, source: str, index: int | None) -> ImplausibleValueError:
        """The same error, located in ``source`` at record ``index``."""
        return type(self)(
            self.reason, source, index, field=self.field, value=self.value, limit=self.limit
        )


def validate_scene(
    scene: Scene,
    limits: SceneLimits = DEFAULT_LIMITS,
    *,
    source: str | None = None,
    index: int | None = None,
) -> None:
    """Raise :class:`ImplausibleValueError` (naming ``source``, record ``index``, the
    field, agent and value) for the first value of ``scene`` that breaks ``limits``
    or WOMD's codes (docs/user-guide.md, "Scene limits"); return None for a plausible scene."""
    error = (
        _scenario_id_error(scene.scenario_id, limits)
        or _agent_state_error(scene.agents, limits)
        or _agent_identity_error(scene.agents)
        or _roadgraph_error(scene.roadgraph, limits)
        or _traffic_light_error(scene.traffic_lights, limits)
    )
    if error is not None:
        message, field, value, limit = error
        raise ImplausibleValueError(message, source, index, field=field, value=value, limit=limit)


#: (message, field, value, limit) of an error found.
_Error = tuple[str, str, object, str | None]


def _scenario_id_error(scenario_id: str, limits: SceneLimits) -> _Error | None:
    field = "scenario_id"
    if not scenario_id:
        return "empty scenario_id", field, scenario_id, None
    if len(scenario_id) > limits.max_scenario_id_length:
        return (
            f"scenario_id of {len(scenario_id)} characters ({scenario_id[:20]!r}...), more "
            f"than max_scenario_id_length = {limits.max_scenario_id_length}",
            field,
            scenario_id,
            "max_scenario_id_length",
        )
    bad = _CONTROL.search(scenario_id)
    if bad is not None:
        return (
            f"scenario_id {scenario_id!r} holds the control character {bad.group()!r} at "
            f"position {bad.start()}",
            field,
            scenario_id,
            None,
        )
    return None


def _who(a: Agents, slot: int, *, with_id: bool = True) -> str:
    """``agent slot 3 (object id 17, to predict)``: an agent, as errors name it."""
    notes = [f"object id {int(a.id[slot])}"] if with_id else []
    notes += [
        name
        for name, flags in (("to predict", a.tracks_to_predict), ("the SDC", a.is_sdc))
        if flags[slot]
    ]
    return f"agent slot {slot}" + (f" ({', '.join(notes)})" if notes else "")


def _show(value: np.ndarray | np.generic) -> str:
    """A float32 value (or an (x, y) pair) as it is stored, shortest form."""
    if isinstance(value, np.ndarray):
        return "(" + ", ".join(str(v) for v in value) + ")"
    return str(value)


def _step(step: int) -> str:
    if step == CURRENT:
        return f"step {step} (the current step)"
    return f"step {step} ({'past' if step < CURRENT else 'future'})"


def _state_error(
    a: Agents, bad: np.ndarray, values: np.ndarray, field: str, what: str, rule: str, limit: str
) -> _Error:
    """The error of the first valid state flagged in ``bad`` (A, 91)."""
    slot, step = (int(v) for v in np.argwhere(bad)[0])
    value = values[slot, step]
    return (
        f"implausible {field}: {what} {_show(value)} at {_who(a, slot)}, {_step(step)}; "
        f"{rule} (scene limit {limit}); {int(bad.sum())} such valid state(s)",
        field,
        value.tolist(),
        limit,
    )


def _both(ok: np.ndarray) -> np.ndarray:
    """(..., 2) bool -> (...) bool, where both are true: one uint16 comparison per pair
    (numpy's reductions over a last axis of 2 cost some 20 times more)."""
    return np.ascontiguousarray(ok).view(np.uint16)[..., 0] == 0x0101


def _outside(xy: np.ndarray, m: float) -> np.ndarray:
    """Where an (..., 2) array's x or y is beyond ``m`` (or NaN)."""
    return ~_both(np.abs(xy) <= m)


def _too_fast(velocity: np.ndarray, valid: np.ndarray, max_speed: float) -> np.ndarray:
    """Valid states whose speed is above ``max_speed`` (or NaN). The norm is taken only
    where a component is above ``max_speed / sqrt(2)``: most scenes have none."""
    slow = _both(np.abs(velocity) <= max_speed / math.sqrt(2))
    check = valid & ~slow
    if check.any():
        v = velocity[check].astype(np.float64)  # no overflow for float32 values
        check[check] = ~(np.hypot(v[:, 0], v[:, 1]) <= max_speed)
    return check


def _agent_state_error(a: Agents, limits: SceneLimits) -> _Error | None:
    """Coordinates, boxes, yaw and speed of the valid states."""
    valid = a.valid
    m = limits.max_coordinate
    bad = valid & _outside(a.xy, m)
    if bad.any():
        rule = f"|x| and |y| must be <= {m:g} m"
        return _state_error(a, bad, a.xy, "agents.xy", "position", rule, "max_coordinate")
    lo, hi = limits.min_box_size, limits.max_box_size
    for field, values in (("agents.length", a.length), ("agents.width", a.width)):
        bad = valid & ~((values > lo) & (values <= hi))
        if bad.any():
            rule = f"sizes must be > {lo:g} m and <= {hi:g} m"
            limit = "min_box_size" if values[bad][0] <= lo else "max_box_size"
            return _state_error(a, bad, values, field, field[7:], rule, limit)
    bad = valid & ~(np.abs(a.heading) <= limits.max_yaw)
    if bad.any():
        rule = f"|yaw| must be <= {limits.max_yaw:g} rad"
        return _state_error(a, bad, a.heading, "agents.heading", "bbox_yaw", rule, "max_yaw")
    bad = _too_fast(a.velocity, valid, limits.max_speed)
    if bad.any():
        rule = f"the speed must be <= {limits.max_speed:g} m/s"
        return _state_error(a, bad, a.velocity, "agents.velocity", "velocity", rule, "max_speed")
    return None


def _agent_identity_error(a: Agents) -> _Error | None:
    """Ids (non-negative, unique) and types (WOMD codes) of agents with a valid state."""
    live = a.valid.any(axis=1)
    bad = live & (a.id < 0)
    if bad.any():
        slot = int(np.flatnonzero(bad)[0])
        return (
            f"negative object id {int(a.id[slot])} at {_who(a, slot)}: WOMD ids are "
            "non-negative integers",
            "agents.id",
            int(a.id[slot]),
            None,
        )
    ids = np.sort(a.id[live])
    same = ids[1:] == ids[:-1]
    if same.any():
        dup = int(ids[1:][same][0])
        slots = np.flatnonzero(live & (a.id == dup)).tolist()
        return (
            f"duplicate object id {dup}: "
            + " and ".join(_who(a, s, with_id=False) for s in slots)
            + " share it; predictions, metrics and submissions key on the id",
            "agents.id",
            dup,
            None,
        )
    bad = live & ~((a.type >= 0) & (a.type <= _AGENT_TYPE_MAX))
    if bad.any():
        slot = int(np.flatnonzero(bad)[0])
        return (
            f"agent type {int(a.type[slot])} at {_who(a, slot)} is not a WOMD agent type "
            f"({', '.join(f'{k} {v}' for k, v in AGENT_TYPE_NAMES.items())})",
            "agents.type",
            int(a.type[slot]),
            None,
        )
    return None


def _roadgraph_error(rg: Roadgraph, limits: SceneLimits) -> _Error | None:
    """Roadgraph points within ``max_coordinate``; polyline types in WOMD's codes."""
    if len(rg) == 0:
        return None
    m = limits.max_coordinate
    if not np.abs(rg.xy).max() <= m:  # one pass when every point is near (NaN: slow path)
        far = _outside(rg.xy, m)
        k = int(np.flatnonzero(far)[0])
        line = int(np.searchsorted(rg.offsets, k, side="right")) - 1
        point = rg.xy[k]
        return (
            f"implausible roadgraph.xy: point {_show(point)} of polyline {int(rg.ids[line])}; "
            f"|x| and |y| must be <= {m:g} m (scene limit max_coordinate); "
            f"{int(far.sum())} such point(s)",
            "roadgraph.xy",
            point.tolist(),
            "max_coordinate",
        )
    types = rg.types
    inside = (types >= 0) & (types < _ROADGRAPH_LUT.size)
    bad = ~(inside & _ROADGRAPH_LUT[np.where(inside, types, 0)])
    if bad.any():
        line = int(np.flatnonzero(bad)[0])
        return (
            f"roadgraph type {int(types[line])} of polyline {int(rg.ids[line])} is not a "
            f"WOMD roadgraph type ({', '.join(str(c) for c in sorted(ROADGRAPH_CODES))})",
            "roadgraph.types",
            int(types[line]),
            None,
        )
    return None


def _traffic_light_error(tl: TrafficLights, limits: SceneLimits) -> _Error | None:
    """Valid signals: stop points within ``max_coordinate``, states in WOMD's codes."""
    valid = tl.valid
    if not valid.any():
        return None
    m = limits.max_coordinate
    checks = (
        ("traffic_lights.xy", _outside(tl.xy, m), tl.xy, "max_coordinate"),
        (
            "traffic_lights.state",
            (tl.state < TRAFFIC_LIGHT_STATES.start) | (tl.state >= TRAFFIC_LIGHT_STATES.stop),
            tl.state,
            None,
        ),
    )
    for field, wrong, values, limit in checks:
        bad = valid & wrong
        if bad.any():
            step, slot = (int(v) for v in np.argwhere(bad)[0])
            value = values[step, slot]
            rule = (
                f"|x| and |y| must be <= {m:g} m (scene limit max_coordinate)"
                if limit
                else "WOMD signal states are 0..8"
            )
            return (
                f"implausible {field}: {_show(value)} at {_step(step)}, signal slot {slot} "
                f"(lane {int(tl.lane_id[step, slot])}); {rule}; {int(bad.sum())} such valid "
                "state(s)",
                field,
                value.tolist(),
                limit,
            )
    return None
