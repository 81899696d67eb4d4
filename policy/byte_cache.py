"""A least-recently-used cache of numpy arrays bounded in bytes.

Why: `NavEnv` caches the unit vectors behind the view-text match features. Unbounded, at XL width (d = 2048,
float32) that is 8 KB per view (318 MB over the 38,794 R2R candidate views) and about 0.5 MB per instruction
(6.9 GB over R2R train's 14,039), against the 3 GB training-memory target. Recomputing an entry is cheap (a mean
and a norm over rows read from the store), so a bounded cache costs little when it misses.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable

import numpy as np


class ByteCache:
    """`get(key, make)` returns the cached array or stores `make()`; the least recently used entries go first once
    the arrays' total `nbytes` would pass `max_bytes` (an entry larger than the budget is returned, not kept)."""

    def __init__(self, max_bytes: int) -> None:
        if max_bytes < 0:
            raise ValueError(f"max_bytes must be >= 0, got {max_bytes}")
        self.max_bytes = max_bytes
        self.nbytes = 0
        self._items: OrderedDict[Hashable, np.ndarray] = OrderedDict()

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._items

    def lookup(self, key: Hashable) -> np.ndarray | None:
        """The cached array (now the most recently used) or None."""
        hit = self._items.get(key)
        if hit is not None:
            self._items.move_to_end(key)
        return hit

    def get(self, key: Hashable, make: Callable[[], np.ndarray]) -> np.ndarray:
        hit = self.lookup(key)
        if hit is not None:
            return hit
        value = make()
        self.put(key, value)
        return value

    def put(self, key: Hashable, value: np.ndarray) -> None:
        old = self._items.pop(key, None)
        if old is not None:
            self.nbytes -= old.nbytes
        if value.nbytes > self.max_bytes:
            return
        while self._items and self.nbytes + value.nbytes > self.max_bytes:
            self.nbytes -= self._items.popitem(last=False)[1].nbytes
        self._items[key] = value
        self.nbytes += value.nbytes
