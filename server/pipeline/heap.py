"""The C heap of a process that matches strips in threads: how many malloc arenas it may use (glibc's mallopt)."""

from __future__ import annotations

import ctypes
import ctypes.util
from functools import cache
from typing import Any

M_ARENA_MAX = -8  # glibc's mallopt parameter (malloc.h)
SURFACE_ARENAS = 2


@cache
def _libc() -> Any:
    """glibc's handle, or None where the C library has no mallopt (musl, macOS)."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
    except OSError:
        return None
    return libc if libc is not None and hasattr(libc, "mallopt") else None


def limit_arenas(arenas: int = SURFACE_ARENAS) -> bool:
    """Let the process's threads share at most `arenas` malloc arenas from now on; False where not available.

    glibc gives every new thread its own arena (up to 8 per core) and does not shrink one whose free blocks
    lie between used ones: when the surface stage matches two strips at a time in threads, the grids that
    follow in other threads reuse those fragmented arenas and the stage's peak RSS rose from 2.79 to 3.07 GB
    on the full-res twin; with two arenas it is 2.69 GB (numpy's large arrays are mmapped either way, so
    the contention between threads is negligible). Arenas made before the call stay in use.
    """
    if arenas < 1:
        raise ValueError(f"arenas {arenas}: expected at least 1")
    libc = _libc()
    if libc is None:
        return False
    return bool(libc.mallopt(ctypes.c_int(M_ARENA_MAX), ctypes.c_int(arenas)))
