"""Reader for Matterport3D connectivity files (`connectivity/{scan}_connectivity.json`).

One JSON array per scan, one object per viewpoint: `image_id`, `pose` (16 floats, row-major 4x4 camera-to-world;
the camera centre is pose[3], pose[7], pose[11], z up, metres), `included`, `unobstructed` (one bool per
viewpoint of the file), `visible`, `height`. This is the format of the public Matterport3D Simulator.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from pipeline.common.errors import InputError
from pipeline.common.jsonio import read_json


class Connectivity(NamedTuple):
    scan: str
    image_ids: tuple[str, ...]  # every viewpoint of the file, file order
    positions: np.ndarray  # [N, 3] float64 camera centres (metres)
    included: np.ndarray  # [N] bool
    unobstructed: np.ndarray  # [N, N] bool, row i = viewpoint i's own list
    heights: np.ndarray  # [N] float64 camera height above the floor (NaN where absent)
    rotations: np.ndarray | None = None  # [N, 3, 3] float64 camera-to-world rotation (the pose's 3x3 part)


def read_connectivity(path: str | Path, scan: str | None = None) -> Connectivity:
    """Parse and validate one connectivity file; every problem is an InputError naming record and field."""
    path = Path(path)
    scan = scan if scan is not None else path.name.removesuffix("_connectivity.json")
    data = read_json(path)
    if not isinstance(data, list) or not data:
        raise InputError(path, "expected a non-empty JSON array of viewpoint objects")
    n = len(data)
    ids: list[str] = []
    positions = np.zeros((n, 3), dtype=np.float64)
    included = np.zeros(n, dtype=bool)
    unobstructed = np.zeros((n, n), dtype=bool)
    heights = np.full(n, np.nan)
    rotations = np.zeros((n, 3, 3), dtype=np.float64)
    for i, item in enumerate(data):
        if not isinstance(item, dict):
            raise InputError(path, "expected an object per viewpoint", record=i)
        for field in ("image_id", "pose", "included", "unobstructed"):
            if field not in item:
                raise InputError(path, "missing field", record=i, field=field)
        image_id = item["image_id"]
        if not isinstance(image_id, str) or not image_id:
            raise InputError(path, "expected a non-empty string", record=i, field="image_id")
        ids.append(image_id)
        pose = item["pose"]
        if not isinstance(pose, list) or len(pose) != 16:
            got = len(pose) if isinstance(pose, list) else type(pose).__name__
            raise InputError(path, f"expected 16 numbers (row-major 4x4), got {got}", record=image_id, field="pose")
        if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in pose):
            raise InputError(path, "expected 16 finite numbers", record=image_id, field="pose")
        positions[i] = (pose[3], pose[7], pose[11])
        rotations[i] = np.asarray(pose, dtype=np.float64).reshape(4, 4)[:3, :3]
        if not isinstance(item["included"], bool):
            raise InputError(path, "expected true or false", record=image_id, field="included")
        included[i] = item["included"]
        for field in ("unobstructed", "visible"):
            flags = item.get(field)
            if flags is None and field == "visible":
                continue
            if not isinstance(flags, list) or len(flags) != n:
                got = len(flags) if isinstance(flags, list) else type(flags).__name__
                raise InputError(
                    path, f"expected {n} booleans (one per viewpoint), got {got}", record=image_id, field=field
                )
            if not all(isinstance(v, bool) for v in flags):
                raise InputError(path, "expected booleans", record=image_id, field=field)
        unobstructed[i] = item["unobstructed"]
        height = item.get("height")
        if height is not None:
            if not isinstance(height, (int, float)) or isinstance(height, bool) or not math.isfinite(height):
                raise InputError(path, "expected a finite number", record=image_id, field="height")
            heights[i] = height
    if len(set(ids)) != n:
        dup = next(v for v in ids if ids.count(v) > 1)
        raise InputError(path, f"duplicate image_id {dup}", field="image_id")
    return Connectivity(scan, tuple(ids), positions, included, unobstructed, heights, rotations)
