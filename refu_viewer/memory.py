"""Giving freed memory back to the operating system.

glibc's allocator keeps what freed blocks it can in per-thread arenas (up to 8 per core); every render
worker and reconstruction is a thread that allocates tens of MB of tensors, so the viewer's resident size
ratchets up to the sum of each arena's high-water mark and stays there although nothing is live.
:func:`release_memory` (``malloc_trim(0)``) returns the free pages; the viewer calls it when a browser
leaves and when a reconstruction is replaced. Elsewhere than glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.lru_cache(maxsize=1)
def _libc():
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name) if name else None
    except OSError:
        return None
    return libc if libc is not None and hasattr(libc, "malloc_trim") else None


def release_memory() -> bool:
    """Return freed heap pages to the OS (glibc ``malloc_trim``); True when it released some."""
    libc = _libc()
    return bool(libc is not None and libc.malloc_trim(0))
