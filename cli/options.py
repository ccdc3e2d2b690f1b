"""Options the ``motioncnn`` and ``rasterkit`` commands share, and options generated
from an option dataclass.

:func:`config_options` turns every field of a dataclass declared with
:func:`rasterkit.options.option` into a click option and :func:`config_values` maps the
arguments back; the other decorators are the shared options (``-o/--out``, ``--device``,
``--workers``, ``--batch-size``). A grouped options class (the groups of
:class:`~motioncnn_model.config.TrainConfig`) is flattened here, and only here: one
option per field of every group; :func:`rasterkit.options.from_values` builds the
grouped object back. This module imports no torch: ``motioncnn --help`` stays fast.

Specification: docs/model.md, "Training" (the paragraph on how options are declared).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Collection, Mapping
from pathlib import Path
from typing import Any, TypeVar

import click

from rasterkit.options import DeclaredOption, absolute_paths, declared_options

__all__ = [
    "batch_size_option",
    "config_options",
    "config_values",
    "device_option",
    "given_on_command_line",
    "missing_required",
    "out_option",
    "workers_option",
]

F = TypeVar("F", bound=Callable[..., Any])


# ------------------------------------------------------------------ shared options


def out_option(
    help: str,
    *,
    kind: str = "file",
    required: bool = True,
) -> Callable[[F], F]:
    """``-o/--out``: where a command writes (``kind`` ``"file"`` or ``"dir"``), passed
    as a :class:`~pathlib.Path` named ``out`` (None when optional and not given)."""
    path = click.Path(dir_okay=kind != "file", file_okay=kind != "dir", path_type=Path)
    return click.option("-o", "--out", "out", required=required, type=path, help=help)


def device_option(help: str = "cpu, cuda, cuda:1, ... or auto.") -> Callable[[F], F]:
    """``--device`` (auto: CUDA when available)."""
    return click.option("--device", default="auto", show_default=True, help=help)


def workers_option(default: int) -> Callable[[F], F]:
    """``--workers`` (loader worker processes)."""
    return click.option(
        "--workers",
        type=click.IntRange(min=0),
        default=default,
        show_default=True,
        help="Loader worker processes (0: read in the main process).",
    )


def batch_size_option(default: int) -> Callable[[F], F]:
    """``--batch-size``."""
    return click.option(
        "--batch-size",
        type=click.IntRange(min=1),
        default=default,
        show_default=True,
        help="Samples per batch.",
    )


# ------------------------------------------------------- options from a config class


def config_options(
    cls: type,
    *,
    required: Collection[str] = (),
    exclude: Collection[str] = (),
    only: Collection[str] | None = None,
    shown_defaults: Mapping[str, str] | None = None,
) -> Callable[[F], F]:
    """Decorate a command with one option per declared field of ``cls`` (only those in
    ``only`` if given, but never those in ``exclude`` or declared ``cli=False``), in
    field order; the fields named in ``required`` must be given on the command line
    (other fields without a default are left for the command to check, see
    :func:`missing_required`). ``shown_defaults``: the help's ``[default: ...]`` text
    of fields whose default the command decides (e.g. a checkpoint's value)."""
    fields = [d for d in _on_command_line(cls, exclude) if only is None or d.name in only]
    shown = dict(shown_defaults or {})
    decorators = [_click_option(d, d.name in required, shown.get(d.name)) for d in fields]

    def decorate(f: F) -> F:
        for deco in reversed(decorators):
            f = deco(f)
        return f

    return decorate


def _on_command_line(cls: type, exclude: Collection[str] = ()) -> list[DeclaredOption]:
    """The declared fields of ``cls`` that the command line offers."""
    return [d for d in declared_options(cls, exclude=exclude) if d.spec.cli]


def _click_option(
    d: DeclaredOption, required: bool, shown_default: str | None = None
) -> Callable[[F], F]:
    """The click option of one declared field (``shown_default``: the help's default
    text instead of the field's default)."""
    spec = d.spec
    long = d.long_flag
    names = [spec.short, long] if spec.short else [long]
    kw: dict[str, Any] = {"help": spec.help, "metavar": spec.metavar, "required": required}
    if d.value_type is bool:
        if d.default is False:
            kw.update(is_flag=True, default=False)
        else:  # True or None (None: decided by the code, e.g. on for CUDA)
            names[-1] = f"{long}/--no-{long[2:]}"
            kw.update(default=d.default, show_default=d.default is not None)
    else:
        kw["type"] = _click_type(d)
        if d.multiple:
            kw["multiple"] = True
        elif not d.required:
            kw.update(default=d.default, show_default=d.default is not None)
    if shown_default is not None:
        kw["show_default"] = shown_default
    return click.option(*names, d.name, **kw)


def _click_type(d: DeclaredOption) -> Any:
    """The click type of a non-boolean field: a choice, a bounded number, a path."""
    spec = d.spec
    if spec.choices is not None:
        return click.Choice(list(spec.choices))
    if spec.path in ("file", "dir"):
        return click.Path(dir_okay=spec.path == "dir", file_okay=spec.path == "file")
    if spec.min is not None or spec.max is not None:
        if d.value_type is int:
            return click.IntRange(min=spec.min, max=spec.max)
        return click.FloatRange(min=spec.min, max=spec.max)
    return d.value_type


def config_values(
    cls: type, params: Mapping[str, Any], *, exclude: Collection[str] = ()
) -> dict[str, Any]:
    """The field values of the command's arguments ``params`` (one per field of ``cls``
    that :func:`config_options` made an option of): repeated options as lists, paths
    absolute (store URLs kept)."""
    values = {}
    for d in _on_command_line(cls, exclude):
        value = params[d.name]
        if d.multiple:
            value = list(value)
        if value is not None and d.spec.path == "store":
            value = absolute_paths(value)
        elif value is not None and d.spec.path in ("file", "dir"):
            value = os.path.abspath(value)
        values[d.name] = value
    return values


def missing_required(cls: type, values: Mapping[str, Any]) -> list[str]:
    """The flags of the fields of ``cls`` that have no default and no value (an empty
    list counts as none) in ``values``."""
    return [d.long_flag for d in _on_command_line(cls) if d.required and not values.get(d.name)]


def given_on_command_line(ctx: click.Context, names: Collection[str]) -> set[str]:
    """The parameters among ``names`` that were given on the command line (not
    defaults)."""
    from click.core import ParameterSource

    return {n for n in names if ctx.get_parameter_source(n) == ParameterSource.COMMANDLINE}
