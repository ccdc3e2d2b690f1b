"""Which Scenario -> tf.Example conversion a WOMD version's records were made with:
:class:`ScenarioConversion` (the parameters of Waymo's converter), one per version
(:data:`CONVERSIONS`). The rules they parameterize: docs/womd-input.md, "Scenario
records".
"""

from __future__ import annotations

from dataclasses import dataclass

from rasterkit.womd.features import normalize_version

__all__ = ["CONVERSIONS", "DEFAULT_VERSION", "ScenarioConversion", "conversion_for"]


@dataclass(frozen=True)
class ScenarioConversion:
    """The parameters of the Scenario -> tf.Example conversion.

    The fields of Waymo's ``MotionExampleConversionConfig`` (conversion_config.proto)
    that matter to the scene, with its defaults, plus two that describe the earlier
    converter of WOMD v1.0/v1.1: ``polyline_sample_spacing=None`` copies every source
    point of a polyline instead of re-sampling it, and ``prioritize_types=False``
    keeps map features in map order instead of lanes first. As in the published
    converter, a ``polyline_sample_spacing`` <= 0 means the source spacing, and a
    ``polygon_sample_spacing`` <= 0 samples polygons by their vertices only.
    """

    max_num_agents: int = 128
    max_num_modeled_agents: int = 8
    max_traffic_lights: int = 16
    max_roadgraph_samples: int = 30000
    source_polyline_spacing: float = 0.5
    polyline_sample_spacing: float | None = 1.0
    polygon_sample_spacing: float = 1.0
    prioritize_types: bool = True


_V11 = ScenarioConversion(
    max_roadgraph_samples=20000,
    polyline_sample_spacing=None,
    polygon_sample_spacing=0.0,
    prioritize_types=False,
)
_V12 = ScenarioConversion()

#: The conversion that made each WOMD version's tf.Example records from its Scenarios.
CONVERSIONS: dict[str, ScenarioConversion] = {
    "1.0": _V11,
    "1.1": _V11,
    "1.2": _V12,
    "1.2.1": _V12,
    "1.3": _V12,
}
#: The version :func:`parse_scenario` follows when none is given: a Scenario record
#: does not say which release it belongs to, and v1.2+ is the published converter.
DEFAULT_VERSION = "1.2"


def conversion_for(version: str | None) -> ScenarioConversion:
    """The :class:`ScenarioConversion` of a WOMD version (``None``: :data:`DEFAULT_VERSION`)."""
    return CONVERSIONS[normalize_version(DEFAULT_VERSION if version is None else version)]
