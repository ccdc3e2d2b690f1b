"""Raster specifications: frozen config objects and the named presets.

A :class:`RasterSpec` is everything that decides what a raster looks like: the
geometry and the ordered layers with their parameters. Its dict form is stored in
every store's attributes, so a store can be checked and reproduced; layer names of
older stores are read as today's (:meth:`LayerSpec.from_dict`). :class:`SpecOptions`
is a spec as the command line names it (``--preset``, ``--layers``, ``--param``),
declared once for every command that rasterizes.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

from rasterkit.errors import LayerError
from rasterkit.frame import Geometry
from rasterkit.layers.base import Layer, build_layer, load_layer_class
from rasterkit.layers.roadmap import ReferenceRoadmapLayer, RoadmapLayer
from rasterkit.options import option

#: Layers that older stores record under another name: (name, parameter, value) as
#: stored -> today's layer name. The stored parameters are dropped with it (the
#: reference map renderer never used the semantic map's ``stop_sign_radius`` and
#: ``simplify_tolerance``, which such stores also record).
LEGACY_LAYERS: dict[tuple[str, str, str], str] = {
    (RoadmapLayer.name, "style", "reference"): ReferenceRoadmapLayer.name,
}


@dataclass(frozen=True)
class LayerSpec:
    """One layer of a spec: a registered name or ``module:Class`` path, and its parameters."""

    layer: str
    params: Mapping[str, Any] = field(default_factory=dict)

    def build(self) -> Layer:
        """Instantiate the layer."""
        return build_layer(self.layer, self.params)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> LayerSpec:
        """The layer of one entry of a stored spec's ``layers`` (``{"layer", "params", ...}``).

        Entries of older stores that name a layer differently are read as today's
        layer (see :data:`LEGACY_LAYERS`): ``{"layer": "roadmap", "params": {"style":
        "reference", ...}}`` is ``roadmap_reference`` without parameters.
        """
        layer, params = d["layer"], dict(d.get("params", {}))
        for (old, key, value), new in LEGACY_LAYERS.items():
            if layer == old and params.get(key) == value:
                return cls(new)
        return cls(layer, params)


@dataclass(frozen=True)
class RasterSpec:
    """A complete raster specification (geometry and ordered layers)."""

    name: str
    geometry: Geometry
    layers: tuple[LayerSpec, ...]

    def build_layers(self) -> list[Layer]:
        """Instantiate every layer, in order."""
        return [ls.build() for ls in self.layers]

    def to_dict(self) -> dict:
        """The JSON-able form stored in a store's attributes (includes channel names)."""
        layers = self.build_layers()
        return {
            "preset": self.name,
            "geometry": self.geometry.to_dict(),
            "layers": [
                {"layer": ls.layer, **layer.config()} for ls, layer in zip(self.layers, layers)
            ],
            "channel_names": [c for layer in layers for c in layer.channel_names],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RasterSpec:
        """Rebuild a spec from :meth:`to_dict` output (e.g. a store's attributes)."""
        g = dict(d["geometry"])
        g["image_size"] = tuple(g["image_size"])
        g["target_pixel"] = tuple(g["target_pixel"])
        layers = tuple(LayerSpec.from_dict(x) for x in d["layers"])
        return cls(name=d["preset"], geometry=Geometry(**g), layers=layers)

    def with_layers(
        self,
        names: Sequence[str] | None = None,
        params: Mapping[str, Mapping[str, Any]] | None = None,
    ) -> RasterSpec:
        """A copy with layers selected/ordered by ``names`` and parameters overridden.

        A name already in the spec keeps its preset parameters; ``params`` maps a
        layer to parameter overrides: by its name in the spec, or for a ``module:Class``
        layer also by the class's ``name`` (``speed`` for ``my_pkg.layers:SpeedLayer``).
        """
        customised = bool(names) or bool(params)
        known = {ls.layer: ls for ls in self.layers}
        chosen = [known.get(n, LayerSpec(n)) for n in names] if names else list(self.layers)
        params = dict(params or {})
        out = []
        for ls in chosen:
            extra = params.pop(ls.layer, None) or {}
            if params and ":" in ls.layer:
                extra = {**params.pop(load_layer_class(ls.layer).name, {}), **extra}
            out.append(LayerSpec(ls.layer, {**ls.params, **extra}) if extra else ls)
        if params:
            raise LayerError(f"parameters given for layers not in the spec: {', '.join(params)}")
        name = f"{self.name}+custom" if customised else self.name
        return replace(self, name=name, layers=tuple(out))


MOTIONCNN_GEOMETRY = Geometry(
    image_size=(224, 224), pixels_per_metre=1.3125, target_pixel=(56.0, 112.0), rotation="heading"
)

PRESETS: dict[str, RasterSpec] = {
    "motioncnn": RasterSpec(
        name="motioncnn",
        geometry=MOTIONCNN_GEOMETRY,
        layers=(
            LayerSpec("roadmap", {"style": "semantic"}),
            LayerSpec("target_history", {"box_size": "step", "min_id": None, "fill": "coverage"}),
            LayerSpec("other_agents", {"box_size": "step", "min_id": None, "fill": "coverage"}),
        ),
    ),
    "motioncnn-reference": RasterSpec(
        name="motioncnn-reference",
        geometry=MOTIONCNN_GEOMETRY,
        layers=(
            LayerSpec("roadmap_reference"),
            LayerSpec("target_history", {"box_size": "current", "min_id": 1, "fill": "opencv"}),
            LayerSpec("other_agents", {"box_size": "current", "min_id": 1, "fill": "opencv"}),
        ),
    ),
}
DEFAULT_PRESET = "motioncnn"


def get_preset(name: str) -> RasterSpec:
    """The preset called ``name``."""
    try:
        return PRESETS[name]
    except KeyError:
        raise LayerError(f"unknown preset {name!r} (presets: {', '.join(PRESETS)})") from None


class ParamSyntaxError(ValueError):
    """A ``--param`` value that is not ``LAYER.PARAM=VALUE``."""


def parse_layer_params(values: Sequence[str]) -> dict[str, dict[str, str]]:
    """``["roadmap.stop_sign_radius=2", ...]`` -> ``{"roadmap": {"stop_sign_radius": "2"}}``
    (values stay strings; the layer converts them). LAYER is a layer's name or its
    ``module:Class`` path (``my_pkg.layers:SpeedLayer.metres_per_second_at_255=10``).
    Raises :class:`ParamSyntaxError`."""
    out: dict[str, dict[str, str]] = {}
    for item in values:
        key, sep, value = item.partition("=")
        layer, dot, name = key.rpartition(".")  # a module:Class layer may hold dots
        if not sep or not dot or not layer or not name:
            raise ParamSyntaxError(f"{item!r}: expected LAYER.PARAM=VALUE")
        out.setdefault(layer, {})[name] = value
    return out


@dataclass(frozen=True)
class SpecOptions:
    """A raster spec as the command line names it: a preset, its layers replaced or
    reordered, their parameters overridden. Declared once here (with
    :func:`~rasterkit.options.option`): ``rasterkit convert`` makes its ``--preset``,
    ``--layers`` and ``--param`` from it, and so do the ``motioncnn`` commands that
    rasterize TFRecord shards themselves."""

    preset: str = option(DEFAULT_PRESET, help="Raster preset.", resumable=False)
    layers: str | None = option(
        None,
        help="Comma-separated layers in output order: names (see `rasterkit layers`) or "
        "module:Class paths. Default: the preset's.",
        resumable=False,
    )
    # (RUF009: option() returns a dataclasses.field; a list default is a factory.)
    params: list[str] = option(  # noqa: RUF009
        default_factory=list,
        help="Override a layer parameter, e.g. roadmap.stop_sign_radius=2 (repeatable).",
        flag="param",
        metavar="LAYER.PARAM=VALUE",
        resumable=False,
    )

    def spec(self) -> RasterSpec:
        """The :class:`RasterSpec`, its layers built once here so that a bad layer or
        parameter fails now (:class:`~rasterkit.errors.LayerError`,
        :class:`ParamSyntaxError`), not in a worker."""
        spec = get_preset(self.preset)
        if self.layers or self.params:
            names = (
                [n.strip() for n in self.layers.split(",") if n.strip()] if self.layers else None
            )
            spec = spec.with_layers(names, parse_layer_params(self.params))
        spec.build_layers()
        return spec
