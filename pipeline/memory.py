"""Give freed heap memory back to the OS between training iterations (glibc `malloc_trim`).

Why: an iteration allocates and frees a few hundred MB of activations of shapes that change with every batch
(episode lengths, map sizes). glibc keeps freed blocks in its heap, raises its mmap threshold after the first
large frees, and the heap fragments, so a run's RSS crept up by ~0.25 GB per few iterations at XL width (measured
2026-12-16: 2.63 -> 2.88 GB in 5 iterations). `malloc_trim(0)` after each iteration releases the free pages
(a few ms) and kept the between-iteration RSS flat at 2.0 GB. A no-op where the C library is not glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools


@functools.cache
def _trim():
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        return libc.malloc_trim
    except (OSError, AttributeError):  # musl, macOS, Windows: nothing to call
        return None


def release_free_memory() -> bool:
    """Return free heap pages to the OS; True if glibc did release some."""
    trim = _trim()
    return bool(trim(0)) if trim is not None else False
