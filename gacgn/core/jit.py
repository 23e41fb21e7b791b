"""Compiling the planner's hot loops with numba, cached on disk where a cache can be written.

`compiled(function)` is numba.njit(nogil=True) with numba's on-disk cache: a process loads the machine code compiled by
an earlier one instead of compiling again (about 1.5 s for the observed-point test's loop). The cache lives beside
the source (`__pycache__`), or in $NUMBA_CACHE_DIR when that is set (the container image sets it, its package
folder being read-only for the server's user); where neither can be written, numba refuses to cache, and the
function is compiled in each process instead, at its first call, rather than failing to import. nogil: the loops
release the interpreter lock, so the threads of a call (its lanes, the scene encodings) run them side by side.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TypeVar

import numba

F = TypeVar("F", bound=Callable)


def compiled(function: F) -> F:
    """`function` compiled by numba in nopython mode without the interpreter lock, cached on disk where possible."""
    try:
        return numba.njit(cache=True, nogil=True)(function)
    except RuntimeError:  # "cannot cache function ...: no locator available": a read-only install, no NUMBA_CACHE_DIR
        return numba.njit(nogil=True)(function)
