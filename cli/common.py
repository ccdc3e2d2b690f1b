"""What every command of the ``rasterkit`` and ``motioncnn`` tools shares."""

from __future__ import annotations

from typing import Any

#: click context settings of every group and command: ``-h`` as well as ``--help``.
CONTEXT: dict[str, Any] = {"help_option_names": ["-h", "--help"], "max_content_width": 100}
