"""What every command of the ``rasterkit`` and ``motioncnn`` tools shares."""

from __future__ import annotations

import warnings
from typing import Any, TextIO

import click

from rasterkit.errors import RasterkitWarning

#: click context settings of every group and command: ``-h`` as well as ``--help``.
CONTEXT: dict[str, Any] = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


#: Python's own warning printer, for the warnings that are not rasterkit's.
_python_showwarning = warnings.showwarning


def _show_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: TextIO | None = None,
    line: str | None = None,
) -> None:
    if issubclass(category, RasterkitWarning):
        click.echo(f"warning: {message}", err=True)
    else:
        _python_showwarning(message, category, filename, lineno, file, line)


def one_line_warnings() -> None:
    """Print rasterkit's own warnings as one ``warning: MESSAGE`` line on stderr, like the
    commands' other messages (Python's format adds the file and source line of the
    call); other warnings keep Python's format."""
    warnings.showwarning = _show_warning
