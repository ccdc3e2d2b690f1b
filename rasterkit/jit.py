"""Compiling numba kernels: with numba's disk cache where one can be written, for this
process only where none can (a read-only install, no HOME).

The one place that decides how rasterkit's compiled loops are compiled (the drawing
kernels of :mod:`rasterkit.layers.draw`, the Scenario wire decoder). numba is imported
on the first compilation: its import is slow, and most processes never compile.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["jit", "leaf"]


def jit(fn: Callable[..., Any] | None = None, *, signature: Any = None, **options: Any) -> Any:
    """``numba.njit(fn)`` with ``cache=True, nogil=True`` (and ``signature``: compiled
    here rather than at the first call), falling back to no cache; usable as a
    decorator, bare or with options."""
    if fn is None:
        return lambda f: jit(f, signature=signature, **options)
    import numba

    args = () if signature is None else (signature,)
    try:
        return numba.njit(*args, cache=True, nogil=True, **options)(fn)
    except RuntimeError as exc:  # no writable cache directory
        if "cannot cache" not in str(exc):
            raise
        return numba.njit(*args, nogil=True, **options)(fn)


def leaf(fn: Callable[..., Any]) -> Any:
    """:func:`jit` for a helper called only from compiled code: no Python wrapper (less
    to compile)."""
    return jit(fn, no_cpython_wrapper=True, no_cfunc_wrapper=True)
