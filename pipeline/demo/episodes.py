"""R2R-like episodes of a demo house: shortest paths of 4-7 viewpoints and 5-20 m, goals chosen so the
instruction's landmarks single them out, three instructions each.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from functools import cached_property

import networkx as nx
import numpy as np

from pipeline.demo.geometry import Scene, build_scene
from pipeline.demo.language import Segment, instructions, segments
from pipeline.r2r.candidates import scan_candidates
from pipeline.r2r.connectivity import Connectivity
from pipeline.r2r.graph import NavGraph, build_graph

MIN_VPS, MAX_VPS = 4, 7
MIN_DIST_M, MAX_DIST_M = 5.0, 20.0


@dataclass(eq=False)
class House:
    """One generated house: its world dict (with viewpoints), edges, and derived graph views."""

    scan: str
    world: dict
    edges: list[tuple[int, int]]

    @cached_property
    def scene(self) -> Scene:
        return build_scene(self.world)

    @cached_property
    def positions(self) -> np.ndarray:
        return np.array([v["position"] for v in self.world["viewpoints"]], dtype=np.float64)  # [N, 3]

    @cached_property
    def graph(self) -> NavGraph:
        n = len(self.positions)
        adj = np.zeros((n, n), dtype=bool)
        for a, b in self.edges:
            adj[a, b] = adj[b, a] = True
        ids = tuple(v["id"] for v in self.world["viewpoints"])
        conn = Connectivity(self.scan, ids, self.positions, np.ones(n, bool), adj, np.full(n, 1.5))
        return build_graph(conn)

    @cached_property
    def candidates(self) -> dict:
        return scan_candidates(self.graph)

    @cached_property
    def paths(self) -> dict[int, dict[int, list[int]]]:
        return dict(nx.all_pairs_dijkstra_path(self.graph.nx_graph, weight="weight"))

    def length_m(self, path: list[int]) -> float:
        return float(
            sum(np.linalg.norm(self.positions[a] - self.positions[b]) for a, b in zip(path, path[1:], strict=False))
        )


def _goal_scores(house: House) -> np.ndarray:
    """Per viewpoint: higher when its room type or a nearby object's (colour, type) is unique in the house."""
    w = house.world
    room_count = Counter(r["type"] for r in w["rooms"])
    obj_count = Counter((o["colour"], o["type"]) for o in w["objects"])
    scores = np.ones(len(w["viewpoints"]))
    for i, vp in enumerate(w["viewpoints"]):
        if vp["stairs"]:
            scores[i] = 0.0
            continue
        if vp["room"] is not None and room_count[w["rooms"][vp["room"]]["type"]] == 1:
            scores[i] += 2.0
        for o in w["objects"]:
            near = np.linalg.norm(np.array(o["center"][:2]) - house.positions[i, :2]) < 2.3
            if near and o["room"] == vp["room"] and obj_count[(o["colour"], o["type"])] == 1:
                scores[i] += 2.0
                break
    return scores


def candidate_pairs(house: House) -> list[tuple[int, int]]:
    out = []
    for a in sorted(house.paths):
        for b in sorted(house.paths[a]):
            p = house.paths[a][b]
            if MIN_VPS <= len(p) <= MAX_VPS and MIN_DIST_M <= house.length_m(p) <= MAX_DIST_M:
                out.append((a, b))
    return out


@dataclass(frozen=True)
class PathRecord:
    path_id: int
    scan: str
    path: list[int]  # viewpoint indices
    heading_rad: float
    instructions: list[str]
    segments: list[Segment]
    distance_m: float


def _crosses_levels(house: House, path: list[int]) -> bool:
    z = house.positions[path, 2]
    return float(z.max() - z.min()) > 1.0


def _stop_tier(house: House, segs: list[Segment]) -> int:
    """0: stop next to a uniquely named object, 1: next to an object, 2: in a doorway, 3: somewhere in a room."""
    stop = segs[-1]
    if stop.kind == "stop_obj":
        o = house.world["objects"][stop.obj]
        same = sum((p["colour"], p["type"]) == (o["colour"], o["type"]) for p in house.world["objects"])
        return 0 if same == 1 else 1
    return 2 if stop.kind == "stop_door" else 3


def sample_paths(house: House, counts: list[int], rng: np.random.Generator, next_id: int) -> list[list[PathRecord]]:
    """Disjoint groups of paths (e.g. [train, val_seen]) from one house, path ids from next_id on.

    Three times as many candidates as needed are drawn (goals weighted toward unique rooms and objects, stairs paths
    up-weighted); those whose stop condition names a unique object, then any object, then a doorway, are kept.
    """
    pairs = candidate_pairs(house)
    scores = _goal_scores(house)
    weights = np.array([scores[b] * (4.0 if _crosses_levels(house, house.paths[a][b]) else 1.0) for a, b in pairs])
    need = sum(counts)
    total = min(3 * need, int((weights > 0).sum()))
    chosen = rng.choice(len(pairs), size=total, replace=False, p=weights / weights.sum()) if total else []
    drafts = []
    for rank, idx in enumerate(chosen):
        a, b = pairs[int(idx)]
        path = house.paths[a][b]
        heading = float(rng.uniform(0, 2 * math.pi))
        segs = segments(house.world, house.scene, path, heading)
        drafts.append((_stop_tier(house, segs), rank, path, heading, segs))
    drafts.sort(key=lambda d: (d[0], d[1]))
    kept = sorted(drafts[:need], key=lambda d: d[1])
    groups: list[list[PathRecord]] = []
    k = 0
    for c in counts:
        group = []
        for _, _, path, heading, segs in kept[k : k + c]:
            group.append(
                PathRecord(
                    next_id,
                    house.scan,
                    path,
                    heading,
                    instructions(house.world, segs, rng),
                    segs,
                    house.length_m(path),
                )
            )
            next_id += 1
        k += c
        groups.append(group)
    return groups


def r2r_record(house: House, rec: PathRecord, test: bool = False) -> dict:
    ids = [house.world["viewpoints"][i]["id"] for i in rec.path]
    out = {
        "scan": rec.scan,
        "path_id": rec.path_id,
        "path": ids[:1] if test else ids,
        "heading": round(rec.heading_rad, 4) % round(2 * math.pi, 4),
        "instructions": rec.instructions,
    }
    if not test:
        out["distance"] = round(rec.distance_m, 3)
    return out


def plausible_share(house: House, recs: list[PathRecord]) -> tuple[int, int]:
    """(decision points with >= 2 candidates besides the one just left, decision points) on the paths."""
    hit = total = 0
    for rec in recs:
        for k in range(len(rec.path) - 1):
            vp = house.world["viewpoints"][rec.path[k]]["id"]
            prev = house.world["viewpoints"][rec.path[k - 1]]["id"] if k else None
            n = sum(1 for c in house.candidates[vp] if c.viewpoint != prev)
            hit += n >= 2
            total += 1
    return hit, total
