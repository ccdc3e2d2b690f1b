"""Pictures go by the roles layers declare for their channels (issue #16, point 3): a
plugin channel named ``target_speed`` (a constant channel, no declared role) leaves the
colour composite as it is (the channel grid shows every channel, as before); a plugin
that declares a role is drawn in that role; a layer that cannot be built here counts
as having none."""

from __future__ import annotations

import numpy as np
import pytest

from rasterkit import viz
from rasterkit.layers import Layer, register_layer
from rasterkit.store import open_store


class _SpeedLayer(Layer):
    """A plugin layer whose channel name merely starts like the target's."""

    name = "test_target_speed"

    @property
    def channel_names(self) -> tuple[str, ...]:
        return ("target_speed",)

    def render(self, prepared, frame, out) -> None:  # type: ignore[no-untyped-def]
        out[...] = 255


class _DeclaredLayer(_SpeedLayer):
    name = "test_declared_target"

    @property
    def channel_roles(self) -> tuple[str | None, ...]:
        return ("target",)


@pytest.mark.real
def test_a_plugin_channel_without_a_role_leaves_the_composite_alone(real_store) -> None:
    register_layer(_SpeedLayer)
    register_layer(_DeclaredLayer)
    store = open_store(real_store)
    spec, names = store.raster_spec, store.channel_names
    raster = store[0]["raster"]
    assert viz.channel_roles(spec) == ["map"] * 3 + ["target"] * 11 + ["others"] * 11
    want = viz.composite(raster, names, viz.channel_roles(spec), viz.map_background(spec))
    extra = np.concatenate([raster, np.full((1, *raster.shape[1:]), 255, np.uint8)])
    for layer, red in ((_SpeedLayer, False), (_DeclaredLayer, True)):
        entry = {"layer": layer.name, "name": layer.name, "channels": ["target_speed"]}
        with_plugin = {**spec, "layers": [*spec["layers"], entry]}
        roles = viz.channel_roles(with_plugin)
        got = viz.composite(extra, [*names, "target_speed"], roles, viz.map_background(spec))
        if red:  # declared a target mask: the whole picture is tinted by it
            assert roles[-1] == "target" and not np.array_equal(got, want)
        else:
            assert roles[-1] is None and np.array_equal(got, want)
    unknown = {
        **spec,
        "layers": [*spec["layers"], {"layer": "no_such_pkg:Layer", "channels": ["x"]}],
    }
    assert viz.channel_roles(unknown)[-1] is None
