"""Options declared once: a dataclass field that carries its help, flag and rules.

The option classes of the project (:class:`rasterkit.reading.ConvertOptions`,
:class:`motioncnn_model.config.TrainConfig`) declare every option as a dataclass field
made by :func:`option`: the field gives the name, type and default; its :class:`Option`
metadata the rest. From that one declaration the command line makes its options
(``rasterkit_cli.options.config_options``), the option objects are stored (a store's
attributes, a run's ``config.json``), and a resume is checked (``resumable``). Adding
an option is one new field.
"""

from __future__ import annotations

import dataclasses
import os
import typing
from collections.abc import Collection, Sequence
from dataclasses import MISSING, dataclass
from typing import Any, Literal

__all__ = [
    "DeclaredOption",
    "Option",
    "absolute_paths",
    "declared_options",
    "option",
    "option_like",
]

#: The key of the :class:`Option` in a field's metadata.
OPTION_KEY = "option"


@dataclass(frozen=True)
class Option:
    """How an option is offered and treated, beside its name, type and default.

    Attributes:
        help: the command-line help (also the field's documentation).
        resumable: whether a resumed run may change the value (``False``: the option
            defines what is produced).
        flag: the long flag without ``--`` if it is not the field name with ``-`` for
            ``_`` (a boolean that defaults to ``True`` or ``None`` also gets
            ``--no-FLAG``).
        short: a short flag, e.g. ``"-o"``.
        metavar: the value's name in the help.
        choices: the allowed values (strings).
        min, max: inclusive bounds of a number.
        path: ``"file"`` or ``"dir"``: a local path, stored absolute; ``"store"``: store
            paths or URLs, paths stored absolute.
        cli: whether the command line offers it (``False``: Python API only).
    """

    help: str
    resumable: bool
    flag: str | None = None
    short: str | None = None
    metavar: str | None = None
    choices: tuple[str, ...] | None = None
    min: float | None = None
    max: float | None = None
    path: Literal["file", "dir", "store"] | None = None
    cli: bool = True


def option(default: Any = MISSING, *, default_factory: Any = MISSING, **spec: Any) -> Any:
    """A dataclass field declared as an option: ``default`` (or ``default_factory``;
    neither: required) and the :class:`Option` arguments ``spec``."""
    if "choices" in spec and spec["choices"] is not None:
        spec["choices"] = tuple(spec["choices"])
    return dataclasses.field(
        default=default, default_factory=default_factory, metadata={OPTION_KEY: Option(**spec)}
    )


def option_like(cls: type, name: str, *, help_prefix: str = "", **changes: Any) -> Any:
    """A dataclass field declared as field ``name`` of ``cls`` is: the same default and
    :class:`Option`, with ``changes`` to the Option (e.g. ``resumable``) and
    ``help_prefix`` before its help. For a class that offers another class's option (the
    training options offer the conversion's), so that the option stays declared once."""
    (f,) = [f for f in dataclasses.fields(cls) if f.name == name]
    spec: Option = f.metadata[OPTION_KEY]
    spec = dataclasses.replace(spec, help=help_prefix + spec.help, **changes)
    return dataclasses.field(
        default=f.default, default_factory=f.default_factory, metadata={OPTION_KEY: spec}
    )


@dataclass(frozen=True)
class DeclaredOption:
    """One declared field, resolved: what a command-line generator needs.

    ``value_type`` is ``str``, ``int``, ``float`` or ``bool`` (of the items, for a list);
    ``multiple``: the field is a list; ``optional``: ``None`` is allowed; ``required``:
    the field has no default (``default`` is then :data:`dataclasses.MISSING`).
    """

    name: str
    value_type: type
    multiple: bool
    optional: bool
    required: bool
    default: Any
    spec: Option

    @property
    def long_flag(self) -> str:
        """``--flag`` on the command line."""
        return "--" + (self.spec.flag or self.name.replace("_", "-"))


def _resolve_type(hint: Any) -> tuple[type, bool, bool]:
    """``(value type, multiple, optional)`` of a field's type hint."""
    optional = False
    args = typing.get_args(hint)
    if type(None) in args:
        optional = True
        (hint,) = [a for a in args if a is not type(None)]
    if typing.get_origin(hint) is list:
        (item,) = typing.get_args(hint)
        return item, True, optional
    if hint not in (str, int, float, bool):
        raise TypeError(f"option type {hint!r} is not supported")
    return hint, False, optional


def declared_options(cls: type, *, exclude: Collection[str] = ()) -> tuple[DeclaredOption, ...]:
    """The fields of the dataclass ``cls`` (but those named in ``exclude``), in order,
    with their :class:`Option`.

    Raises :class:`TypeError` for a field declared without :func:`option`, so that an
    option cannot be added without its help and rules.
    """
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        spec = f.metadata.get(OPTION_KEY)
        if not isinstance(spec, Option):
            raise TypeError(f"{cls.__name__}.{f.name} is not declared with option()")
        value_type, multiple, optional = _resolve_type(hints[f.name])
        if f.default is not MISSING:
            default = f.default
        elif f.default_factory is not MISSING:
            default = f.default_factory()
        else:
            default = MISSING
        out.append(
            DeclaredOption(
                name=f.name,
                value_type=value_type,
                multiple=multiple,
                optional=optional,
                required=default is MISSING,
                default=default,
                spec=spec,
            )
        )
    return tuple(out)


def absolute_paths(paths: Sequence[str]) -> list[str]:
    """Absolute local paths, URLs kept as given: the stored value of an option declared
    ``path="store"``, so that a run's options survive a change of working directory."""
    return [p if "://" in p else os.path.abspath(p) for p in paths]
