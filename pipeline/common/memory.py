"""Give freed heap memory back to the OS between training iterations (glibc `malloc_trim`), only when the RSS creeps.

`HeapTrimmer` takes its baseline at the first call after a trim (or at the first call at all), when an iteration's
activations are resident again, and trims only when the RSS has grown more than `slack` bytes above it. Why:
activations whose shapes change with every batch fragment glibc's heap, and each trim makes the next iteration
page-fault its activations back in, so a trim is worth it only once the heap has crept.
A no-op where the C library is not glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os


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


def rss_bytes() -> int:
    """Resident set size of this process (Linux /proc; 0 elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


class HeapTrimmer:
    """`release_free_memory` when the RSS has crept more than `slack` bytes above its level at the first call after
    the last trim (or the first call at all); call it once per iteration."""

    def __init__(self, slack: int = 128 << 20) -> None:
        self.slack = slack
        self.base: int | None = None  # None: the next call takes the baseline

    def __call__(self) -> bool:
        now = rss_bytes()
        if self.base is None:
            self.base = now
            return False
        if now - self.base <= self.slack:
            return False
        release_free_memory()
        self.base = None
        return True
