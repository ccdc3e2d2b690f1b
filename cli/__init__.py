"""The ``rasterkit`` and ``motioncnn`` command lines (import name ``rasterkit_cli``).

The folder is ``cli/`` in the repository; it installs as the package
``rasterkit_cli`` so that it cannot collide with another distribution's ``cli``.
"""
