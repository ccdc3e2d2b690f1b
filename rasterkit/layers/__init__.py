"""Raster layers: the extension point (:class:`Layer`) and the built-in layers."""

from rasterkit.layers.agents import AgentBoxParams, OtherAgentsLayer, TargetHistoryLayer
from rasterkit.layers.base import (
    CHANNEL_ROLES,
    ENTRY_POINT_GROUP,
    Layer,
    NoParams,
    available_layers,
    build_layer,
    load_layer_class,
    register_layer,
)
from rasterkit.layers.roadmap import ReferenceRoadmapLayer, RoadmapLayer, RoadmapParams

__all__ = [
    "CHANNEL_ROLES",
    "ENTRY_POINT_GROUP",
    "AgentBoxParams",
    "Layer",
    "NoParams",
    "OtherAgentsLayer",
    "ReferenceRoadmapLayer",
    "RoadmapLayer",
    "RoadmapParams",
    "TargetHistoryLayer",
    "available_layers",
    "build_layer",
    "load_layer_class",
    "register_layer",
]
