"""Give freed heap memory back to the OS between training iterations (glibc `malloc_trim`).

Why: an iteration allocates and frees a few hundred MB of activations of shapes that change with every batch
(episode lengths, map sizes). glibc keeps freed blocks in its heap, raises its mmap threshold after the first
large frees, and the heap fragments, so a run's RSS crept up by ~0.25 GB per few iterations at XL width (measured
2026-12-16: 2.63 -> 2.88 GB in 5 iterations). `malloc_trim(0)` after each iteration releases the free pages
(a few ms) and kept the between-iteration RSS flat at 2.0 GB. Trimming every iteration has a cost, though: the
next iteration page-faults its activations back in (up to ~10% of a demo-width iteration, 2026-12-16, within
the run-to-run spread), so `HeapTrimmer` trims only once the RSS has grown by `slack` bytes since its last trim.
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
    """`release_free_memory` when the RSS has grown by more than `slack` bytes since the last trim."""

    def __init__(self, slack: int = 128 << 20) -> None:
        self.slack = slack
        self.base = rss_bytes()

    def __call__(self) -> bool:
        now = rss_bytes()
        if now - self.base <= self.slack:
            return False
        release_free_memory()
        self.base = rss_bytes()
        return True
