"""Repairs of the known defects of real WOMD data, made before the plausibility check.

Some values that :mod:`rasterkit.limits` would refuse are known labelling defects of
the real data with one unambiguous reading (a negative box size); :func:`repair_scene`
repairs those and says what it did, and the check then runs on the repaired scene.
Specification (each defect, its repair and how it is reported): docs/user-guide.md,
"Known defects of the data".
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from rasterkit.limits import SceneLimits
from rasterkit.samples import select_agents
from rasterkit.scene import Scene

__all__ = ["CORRUPT", "Repair", "repair_scene"]

#: A magnitude at or above which a value is corruption, never a defect to repair.
CORRUPT = 1e6

NEGATIVE_LENGTH = "negative box length (abs)"
NEGATIVE_WIDTH = "negative box width (abs)"
DROPPED = "implausible state of a non-target agent (dropped)"


@dataclass(frozen=True)
class Repair:
    """One kind of repair in one record: ``states`` valid states changed, of the agents
    ``object_ids``."""

    kind: str
    states: int
    object_ids: tuple[int, ...]

    def to_dict(self, record: int) -> dict[str, object]:
        """The JSON form recorded in a shard's provenance."""
        return {
            "record": record,
            "kind": self.kind,
            "states": self.states,
            "object_ids": list(self.object_ids),
        }


def repair_scene(
    scene: Scene, limits: SceneLimits, selection: str = "tracks_to_predict"
) -> tuple[Scene, list[Repair]]:
    """``scene`` with its known defects repaired (docs/user-guide.md, "Known
    defects of the data"), and the repairs;
    the scene itself where there is nothing to repair. ``selection`` says which agents
    are samples (their implausible states are not dropped: they stay errors)."""
    a = scene.agents
    valid = a.valid
    repairs: list[Repair] = []
    length, width = a.length, a.width
    for name, values, kind in (
        ("length", length, NEGATIVE_LENGTH),
        ("width", width, NEGATIVE_WIDTH),
    ):
        negative = valid & (values < 0)
        if negative.any():
            fixed = np.where(negative, -values, values)
            if name == "length":
                length = fixed
            else:
                width = fixed
            repairs.append(_repair(kind, negative, a.id))
    target = np.zeros(len(a), bool)
    target[select_agents(scene, selection).agents] = True
    drop = (
        valid & ~target[:, None] & _implausible(a.xy, length, width, a.heading, a.velocity, limits)
    )
    new_valid = valid
    if drop.any():
        new_valid = valid & ~drop
        repairs.append(_repair(DROPPED, drop, a.id))
    if not repairs:
        return scene, []
    agents = dataclasses.replace(a, length=length, width=width, valid=new_valid)
    return dataclasses.replace(scene, agents=agents), repairs


def _implausible(
    xy: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    heading: np.ndarray,
    velocity: np.ndarray,
    limits: SceneLimits,
) -> np.ndarray:
    """(A, 91): states with a value the check refuses that is a defect, not corruption:
    a box, yaw or speed outside the limits; never where a value is :data:`CORRUPT` or
    more, nor a position beyond the limit (corruption, left to the check). The
    parsers refuse non-finite values at valid states before this runs."""
    lo, hi = limits.min_box_size, limits.max_box_size
    with np.errstate(over="ignore"):
        box = ~((length > lo) & (length <= hi) & (width > lo) & (width <= hi))
        yaw = ~(np.abs(heading) <= limits.max_yaw)
        v = velocity.astype(np.float64)
        speed = ~(np.hypot(v[..., 0], v[..., 1]) <= limits.max_speed)
        values = np.concatenate(
            [xy, length[..., None], width[..., None], heading[..., None], velocity], axis=-1
        )
        corrupt = (np.abs(values) >= CORRUPT).any(axis=-1)
        far = (np.abs(xy) > limits.max_coordinate).any(axis=-1)
    return (box | yaw | speed) & ~corrupt & ~far


def _repair(kind: str, states: np.ndarray, ids: np.ndarray) -> Repair:
    """A repair of ``kind`` of the (A, 91) ``states``."""
    agents = np.flatnonzero(states.any(axis=1))
    return Repair(kind, int(states.sum()), tuple(int(ids[k]) for k in agents))
