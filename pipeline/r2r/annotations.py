"""Reader for R2R annotation files (`annotations/R2R_{split}.json`) and PREVALENT-style augmentation files.

R2R (Anderson et al., CVPR 2018): one record per path with `scan`, `path_id`, `path`, `heading` (radians),
`instructions` (usually 3) and `distance`; one episode per instruction, `instr_id = f"{path_id}_{k}"`. The test
split has only the start viewpoint in `path` and no `distance`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pipeline.common.errors import InputError
from pipeline.common.jsonio import read_json
from pipeline.r2r.graph import NavGraph


@dataclass(frozen=True)
class Episode:
    instr_id: str  # f"{path_id}_{k}"
    path_id: str
    scan: str
    path: tuple[str, ...]  # reference viewpoints; only the start on the test split
    heading_rad: float  # start heading
    instruction: str
    distance_m: float | None  # annotated path length (absent on test)

    @property
    def start(self) -> str:
        return self.path[0]

    @property
    def goal(self) -> str:
        return self.path[-1]


def read_episodes(
    path: str | Path, graph_of: Callable[[str], NavGraph | None], *, check_paths: bool = True
) -> list[Episode]:
    """Parse and validate an annotation file against the scans' graphs.

    `graph_of(scan)` returns the scan's graph or None for an unknown scan. Every viewpoint must be an included
    viewpoint of the graph and consecutive viewpoints must be adjacent (`check_paths`).
    """
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, list):
        raise InputError(path, "expected a JSON array of path records")
    episodes: list[Episode] = []
    seen_ids: set[str] = set()
    for r, item in enumerate(data):
        if not isinstance(item, dict):
            raise InputError(path, "expected an object", record=r)
        for f in ("scan", "path_id", "path", "heading", "instructions"):
            if f not in item:
                raise InputError(path, "missing field", record=r, field=f)
        path_id = item["path_id"]
        if isinstance(path_id, bool) or not isinstance(path_id, (int, str)) or path_id == "":
            raise InputError(path, "expected an integer or a non-empty string", record=r, field="path_id")
        pid = str(path_id)
        rec = f"{r} (path_id {pid})"
        if pid in seen_ids:
            raise InputError(path, "duplicate path_id", record=rec, field="path_id")
        seen_ids.add(pid)
        scan = item["scan"]
        if not isinstance(scan, str):
            raise InputError(path, "expected a scan id string", record=rec, field="scan")
        graph = graph_of(scan)
        if graph is None:
            raise InputError(path, f"unknown scan {scan!r} (no connectivity file)", record=rec, field="scan")
        vps = item["path"]
        if not isinstance(vps, list) or not vps or not all(isinstance(v, str) for v in vps):
            raise InputError(path, "expected a non-empty list of viewpoint ids", record=rec, field="path")
        for k, vp in enumerate(vps):
            if vp in graph.excluded:
                raise InputError(path, f"viewpoint {vp} is excluded from scan {scan}", record=rec, field=f"path[{k}]")
            if not graph.has(vp):
                raise InputError(path, f"viewpoint {vp} is not in scan {scan}", record=rec, field=f"path[{k}]")
        if check_paths:
            for k in range(len(vps) - 1):
                if vps[k] != vps[k + 1] and not graph.is_adjacent(vps[k], vps[k + 1]):
                    raise InputError(
                        path,
                        f"{vps[k]} -> {vps[k + 1]} is not an edge of scan {scan}",
                        record=rec,
                        field=f"path[{k + 1}]",
                    )
        heading = item["heading"]
        if isinstance(heading, bool) or not isinstance(heading, (int, float)) or not math.isfinite(heading):
            raise InputError(path, "expected a finite number (radians)", record=rec, field="heading")
        distance = item.get("distance")
        if distance is not None and (
            isinstance(distance, bool) or not isinstance(distance, (int, float)) or not math.isfinite(distance)
        ):
            raise InputError(path, "expected a finite number (metres)", record=rec, field="distance")
        instructions = item["instructions"]
        if not isinstance(instructions, list) or not instructions:
            raise InputError(path, "expected a non-empty list of strings", record=rec, field="instructions")
        for k, text in enumerate(instructions):
            if not isinstance(text, str) or not text.strip():
                raise InputError(path, "expected a non-empty instruction", record=rec, field=f"instructions[{k}]")
            episodes.append(
                Episode(
                    instr_id=f"{pid}_{k}",
                    path_id=pid,
                    scan=scan,
                    path=tuple(vps),
                    heading_rad=float(heading),
                    instruction=text,
                    distance_m=None if distance is None else float(distance),
                )
            )
    return episodes


def has_ground_truth(episodes: list[Episode]) -> bool:
    """Whether the episodes carry reference routes: the R2R test format holds only the start viewpoint."""
    return bool(episodes) and all(len(ep.path) >= 2 for ep in episodes)


def require_ground_truth(episodes: list[Episode], path: str | Path, use: str = "scored") -> None:
    """Refuse (one InputError) episodes that cannot be `use`d because a reference route is missing: a split in the
    R2R test format (every `path` is the start viewpoint alone), or one record whose `path` is a single viewpoint."""
    bare = [ep for ep in episodes if len(ep.path) < 2]
    if bare and len(bare) == len(episodes):
        raise InputError(
            path,
            f"has no ground truth (every 'path' is only the start viewpoint, the R2R test format); it cannot be {use}",
        )
    if bare:
        raise InputError(
            path, f"expected a route of >= 2 viewpoints to be {use}", record=f"path_id {bare[0].path_id}", field="path"
        )
