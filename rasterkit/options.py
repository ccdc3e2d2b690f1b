"""Options declared once: a dataclass field that carries its help, flag and rules.

The option classes of the project (:class:`rasterkit.reading.ConvertOptions`,
:class:`motioncnn_model.config.TrainConfig`) declare every option as a dataclass field
made by :func:`option`: the field gives the name, type and default; its :class:`Option`
metadata the rest. From that one declaration the command line makes its options
(``rasterkit_cli.options.config_options``), the option objects are stored (a store's
attributes, a run's ``config.json``), and a resume is checked (``resumable``). Adding
an option is one new field.

An option class may group its options: a field declared with :func:`group`, whose type
is itself an option class (e.g. ``TrainConfig.optim``), contributes that class's
options, each named by its own field name (names are unique across the groups) and
reached along its :attr:`DeclaredOption.path`. :func:`from_values` builds a (grouped) instance from
option values keyed by those names, which is how the command line's flat options
become one.
"""

from __future__ import annotations

import dataclasses
import os
import typing
from collections.abc import Collection, Mapping, Sequence
from dataclasses import MISSING, dataclass
from typing import Any, Literal

__all__ = [
    "DeclaredOption",
    "Option",
    "absolute_paths",
    "declared_options",
    "from_values",
    "group",
    "option",
    "option_like",
]

#: The key of the :class:`Option` in a field's metadata.
OPTION_KEY = "option"
#: The key that marks a group field in its metadata (see :func:`group`).
GROUP_KEY = "option_group"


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


def group(default_factory: Any = MISSING) -> Any:
    """A dataclass field that holds a group of options: an instance of the option class
    its type names, made by ``default_factory`` when not given (none: required)."""
    return dataclasses.field(default_factory=default_factory, metadata={GROUP_KEY: True})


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
    the field has no default (``default`` is then :data:`dataclasses.MISSING`);
    ``path``: the attributes that lead to the field from the class asked about (its
    groups, then ``name``).
    """

    name: str
    value_type: type
    multiple: bool
    optional: bool
    required: bool
    default: Any
    spec: Option
    path: tuple[str, ...]

    @property
    def long_flag(self) -> str:
        """``--flag`` on the command line."""
        return "--" + (self.spec.flag or self.name.replace("_", "-"))

    def value_of(self, obj: Any) -> Any:
        """The option's value in ``obj``, an instance of the class it was declared for."""
        for attr in self.path:
            obj = getattr(obj, attr)
        return obj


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
    """The options of the dataclass ``cls`` (but those named in ``exclude``), in field
    order, with their :class:`Option`; a group's options in its place.

    Raises :class:`TypeError` for a field declared neither with :func:`option` nor with
    :func:`group`, so that an option cannot be added without its help and rules, and for two
    options of the same name in different groups.
    """
    out = _declared(cls, (), exclude)
    names = [d.name for d in out]
    if len(set(names)) != len(names):
        twice = sorted({n for n in names if names.count(n) > 1})
        raise TypeError(f"{cls.__name__} declares options {twice} more than once")
    return tuple(out)


def _declared(cls: type, prefix: tuple[str, ...], exclude: Collection[str]) -> list[DeclaredOption]:
    """The options of ``cls`` but those in ``exclude``, reached along ``prefix``."""
    hints = typing.get_type_hints(cls)
    out: list[DeclaredOption] = []
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        if f.metadata.get(GROUP_KEY):
            out.extend(_declared(hints[f.name], (*prefix, f.name), exclude))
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
                path=(*prefix, f.name),
            )
        )
    return out


def from_values(cls: type, values: Mapping[str, Any], *, base: Any = None) -> Any:
    """An instance of the option class ``cls`` with the options named in ``values`` (by
    :attr:`DeclaredOption.name`; other keys are ignored) set to those values, the others
    as in ``base`` (an instance of ``cls``) or, without one, their defaults. Groups are
    built the same way (from ``base``'s groups with :func:`dataclasses.replace`)."""
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        inner = getattr(base, f.name) if base is not None else None
        if f.metadata.get(GROUP_KEY):
            kwargs[f.name] = from_values(hints[f.name], values, base=inner)
        elif f.name in values:
            kwargs[f.name] = values[f.name]
    if base is not None:
        return dataclasses.replace(base, **kwargs)
    return cls(**kwargs)


def absolute_paths(paths: Sequence[str]) -> list[str]:
    """Absolute local paths, URLs kept as given: the stored value of an option declared
    ``path="store"``, so that a run's options survive a change of working directory."""
    return [p if "://" in p else os.path.abspath(p) for p in paths]
