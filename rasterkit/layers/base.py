"""The layer extension point: an abstract base class and a registry.

A layer draws a few named channels of the raster. It is configured by a frozen
``Params`` dataclass, prepares whatever it needs once per scene
(:meth:`Layer.prepare`), then draws each target agent's channels into a
pre-filled slice of the output (:meth:`Layer.render`). Layers never recompute the
world -> pixel transform: the :class:`~rasterkit.frame.AgentFrame` owns it.

Layers are found by name through the ``rasterkit.layers`` entry-point group
(the built-in ones are registered there too), by a ``module:Class`` path, or
through :func:`register_layer` for in-process use.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import sys
import typing
from abc import ABC, abstractmethod
from collections.abc import Mapping
from importlib.metadata import entry_points
from typing import Any, ClassVar

import numpy as np

from rasterkit.errors import LayerError
from rasterkit.frame import AgentFrame
from rasterkit.scene import Scene

ENTRY_POINT_GROUP = "rasterkit.layers"


@dataclasses.dataclass(frozen=True)
class NoParams:
    """Parameters of a layer that takes none."""


#: The roles a channel can play in a picture (:attr:`Layer.channel_roles`).
CHANNEL_ROLES = ("map", "target", "others")


class Layer(ABC):
    """Base class of every layer.

    Subclasses set ``name`` (the registry name), may set ``Params`` (a frozen
    dataclass of their parameters), and implement :attr:`channel_names` and
    :meth:`render`. ``background`` is the value each channel holds before
    :meth:`render` is called. ``channel_roles`` says what each channel shows, for
    pictures (``rasterkit show``, ``motioncnn visualize``): one of
    :data:`CHANNEL_ROLES`, or None (the default: shown in the channel grid only).
    """

    name: ClassVar[str]
    Params: ClassVar[type] = NoParams

    def __init__(self, params: Any = None, **overrides: Any) -> None:
        if params is None:
            params = self.Params()
        elif isinstance(params, Mapping):
            params = self.Params(**params)
        if overrides:
            params = dataclasses.replace(params, **overrides)
        self.params = params

    @property
    @abstractmethod
    def channel_names(self) -> tuple[str, ...]:
        """Names of the channels this layer draws, in output order."""

    @property
    def n_channels(self) -> int:
        """Number of channels this layer draws."""
        return len(self.channel_names)

    @property
    def background(self) -> tuple[int, ...]:
        """Per-channel value before drawing (0 unless a layer says otherwise)."""
        return (0,) * self.n_channels

    @property
    def channel_roles(self) -> tuple[str | None, ...]:
        """Per channel, what it shows in a picture: ``"map"`` (the base image),
        ``"target"`` or ``"others"`` (masks blended on top, oldest channel first), or
        None (its own tile in the channel grid only; the default)."""
        return (None,) * self.n_channels

    def prepare(self, scene: Scene) -> Any:
        """Per-scene work done once for all targets of ``scene``; the result goes to render."""
        return scene

    @abstractmethod
    def render(self, prepared: Any, frame: AgentFrame, out: np.ndarray) -> None:
        """Draw this layer for the target of ``frame`` into ``out`` (n_channels, H, W) uint8."""

    def config(self) -> dict:
        """A JSON-able description: name, class path, channel names and parameters."""
        return {
            "name": self.name,
            "class": f"{type(self).__module__}:{type(self).__qualname__}",
            "channels": list(self.channel_names),
            "params": _jsonable(dataclasses.asdict(self.params)),
        }

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.params})"


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


_REGISTRY: dict[str, type[Layer]] = {}


def register_layer(cls: type[Layer], name: str | None = None) -> type[Layer]:
    """Register a layer class in this process under ``name`` (default ``cls.name``).

    Usable as a decorator. In-process registrations take precedence over entry points.
    """
    _check_layer_class(cls, repr(cls))
    _REGISTRY[name or cls.name] = cls
    return cls


@functools.lru_cache(maxsize=8)
def _entry_points(search_path: tuple[str, ...]) -> tuple[Any, ...]:
    """The layer entry points installed on ``search_path`` (``sys.path``). Scanning the
    installed distributions is costly compared with a shard task's set-up, and every
    spec built from a dict resolves its layers, so the scan runs once per path."""
    return tuple(entry_points(group=ENTRY_POINT_GROUP))


def _installed_entry_points() -> tuple[Any, ...]:
    return _entry_points(tuple(sys.path))


def available_layers() -> dict[str, str]:
    """Installed layers: name -> ``module:Class`` (entry points and in-process ones)."""
    found = {ep.name: ep.value for ep in _installed_entry_points()}
    for name, cls in _REGISTRY.items():
        found[name] = f"{cls.__module__}:{cls.__qualname__}"
    return dict(sorted(found.items()))


def load_layer_class(ref: str) -> type[Layer]:
    """The layer class named ``ref``: a registered name, an entry point or ``module:Class``."""
    if ref in _REGISTRY:
        return _REGISTRY[ref]
    if ":" in ref:
        module_name, _, qualname = ref.partition(":")
        try:
            obj: Any = importlib.import_module(module_name)
            for part in qualname.split("."):
                obj = getattr(obj, part)
        except (ImportError, AttributeError) as exc:
            raise LayerError(f"cannot load layer {ref!r}: {exc}") from exc
        return _check_layer_class(obj, ref)
    matches = [ep for ep in _installed_entry_points() if ep.name == ref]
    if not matches:
        known = ", ".join(available_layers()) or "none"
        raise LayerError(
            f"unknown layer {ref!r} (installed: {known}); give a name or a module:Class path"
        )
    try:
        obj = matches[0].load()
    except Exception as exc:
        raise LayerError(f"cannot load layer {ref!r} from {matches[0].value}: {exc}") from exc
    return _check_layer_class(obj, ref)


def _check_layer_class(obj: Any, ref: str) -> type[Layer]:
    if not (isinstance(obj, type) and issubclass(obj, Layer)):
        raise LayerError(f"{ref} is not a rasterkit Layer subclass")
    if not dataclasses.is_dataclass(obj.Params):
        raise LayerError(f"{ref}.Params must be a dataclass")
    return obj


def build_layer(ref: str, params: Mapping[str, Any] | None = None) -> Layer:
    """Instantiate layer ``ref`` with ``params``; string values are converted by field type."""
    cls = load_layer_class(ref)
    params = dict(params or {})
    fields = {f.name: f for f in dataclasses.fields(cls.Params)}
    hints = typing.get_type_hints(cls.Params)
    for key, value in list(params.items()):
        if key not in fields:
            names = ", ".join(fields) or "none"
            raise LayerError(f"layer {ref!r} has no parameter {key!r} (parameters: {names})")
        if isinstance(value, str):
            params[key] = _parse_value(value, hints[key], f"{ref}.{key}")
    try:
        return cls(cls.Params(**params))
    except (TypeError, ValueError) as exc:
        raise LayerError(f"bad parameters for layer {ref!r}: {exc}") from exc


def _parse_value(text: str, hint: Any, where: str) -> Any:
    """Convert a command-line string to the parameter's declared type."""
    args = typing.get_args(hint)
    if type(None) in args and text.lower() in ("none", "null", ""):
        return None
    base = next((a for a in args if a is not type(None)), hint) if args else hint
    origin = typing.get_origin(base)
    try:
        if base is bool:
            if text.lower() in ("1", "true", "yes", "on"):
                return True
            if text.lower() in ("0", "false", "no", "off"):
                return False
            raise ValueError(text)
        if base in (int, float, str):
            return base(text)
        if origin is tuple:
            item = typing.get_args(base)[0]
            return tuple(item(v) for v in text.split(","))
        if origin is typing.Literal:
            if text not in typing.get_args(base):
                raise ValueError(f"{text!r} not in {typing.get_args(base)}")
            return text
    except ValueError as exc:
        raise LayerError(f"bad value for {where}: {exc}") from exc
    return text
