"""The floors of a scan: viewpoints grouped by the height of the floor under the camera.

A viewpoint's floor height is its camera centre's z minus its camera `height` above the floor (the connectivity
field; where a file lacks it, the median of the others, else 0). The levels are the densest floor heights at
least `MIN_STOREY_M` apart (each held by at least `MIN_FLOOR_VIEWPOINTS` viewpoints within `BAND_M`), so a
staircase's scattered heights and a split level a step up join the nearest storey instead of making floors of
their own; every viewpoint belongs to the level nearest its floor height.
"""

from __future__ import annotations

import numpy as np

from pipeline.r2r.graph import NavGraph

MIN_STOREY_M = 2.0  # storeys closer than this are one floor (Matterport3D storeys are ~2.5-3.5 m apart)
BAND_M = 0.5  # floor heights within this of a level count towards it
MIN_FLOOR_VIEWPOINTS = 3  # a level needs this many viewpoints within BAND_M (a staircase has fewer)


def floor_heights(graph: NavGraph) -> np.ndarray:
    """[N] float64 floor height under each viewpoint's camera (metres, z up)."""
    z = graph.positions[:, 2]
    heights = np.full(len(z), np.nan) if graph.heights is None else np.asarray(graph.heights, dtype=np.float64)
    known = heights[np.isfinite(heights)]
    fill = float(np.median(known)) if known.size else 0.0
    return z - np.where(np.isfinite(heights), heights, fill)


def floor_levels(heights_m: np.ndarray) -> np.ndarray:
    """Sorted floor levels (metres) of a set of floor heights: greedily the height with the most others within
    `BAND_M` (its level the median of those), then the next such height at least `MIN_STOREY_M` from every level
    taken, while one holds `MIN_FLOOR_VIEWPOINTS`; a non-empty set always has at least one level."""
    h = np.asarray(heights_m, dtype=np.float64)
    if h.size == 0:
        return np.zeros(0)
    near = np.abs(h[:, None] - h[None, :]) <= BAND_M  # [N, N]
    support = near.sum(axis=1)
    free = np.ones(h.size, dtype=bool)
    levels: list[float] = []
    while free.any():
        i = int(np.flatnonzero(free)[np.argmax(support[free])])  # first of the densest, in input order
        if levels and support[i] < MIN_FLOOR_VIEWPOINTS:
            break
        level = float(np.median(h[near[i]]))
        levels.append(level)
        free &= np.abs(h - level) >= MIN_STOREY_M
    return np.sort(np.asarray(levels))


def floor_of(graph: NavGraph) -> tuple[np.ndarray, np.ndarray]:
    """(levels [F] metres ascending, floor [N] int: the index into `levels` of each viewpoint's nearest level)."""
    h = floor_heights(graph)
    levels = floor_levels(h)
    if levels.size == 0:
        return levels, np.zeros(0, dtype=int)
    return levels, np.argmin(np.abs(h[:, None] - levels[None, :]), axis=1)
