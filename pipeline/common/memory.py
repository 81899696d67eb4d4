"""Give freed heap memory back to the OS between training iterations (glibc `malloc_trim`), but only when it creeps.

Why: an iteration allocates and frees a few hundred MB of activations of shapes that change with every batch
(episode lengths, map sizes). glibc keeps freed blocks in its heap, raises its mmap threshold after the first
large frees, and the heap fragments, so a run's RSS crept up by ~0.25 GB per few iterations at XL width (measured
2026-12-16: 2.63 -> 2.88 GB in 5 iterations). `malloc_trim(0)` releases the free pages (a few ms) and kept the
between-iteration RSS flat at 2.0 GB. But every trim makes the next iteration page-fault its activations back in,
and the RSS right after a trim is the wrong baseline: the next iteration always grows back past it by a whole
iteration's activations. Measured from that baseline (the rule until 2026-12-18) the trimmer fired after every
demo iteration: 96k page faults per iteration, and in a same-batch A/B an iteration right after a trim took
1.17 s against 0.96 s (2026-12-18, AMD EPYC; the same loss to the last digit either way). So `HeapTrimmer` takes
its baseline at the first call *after* a trim, when the activations are back, and trims only when the RSS creeps
`slack` bytes above that.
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
