"""Viewpoints of a demo house (a grid inside each room, one per doorway, a chain up the stairs), their
`unobstructed` edges, and the Matterport3D connectivity records.

Edges join viewpoints of one room (doorway viewpoints belong to both of their rooms) at most 3.5 m apart whose
straight line clears every object footprint; a room whose viewpoints would fall apart gets its shortest missing
links added back, so every house graph is connected.
"""

from __future__ import annotations

import math

import networkx as nx
import numpy as np

from pipeline.demo.layout import LEVEL_HEIGHT_M

CAMERA_HEIGHT_M = 1.5
MAX_EDGE_M = 3.5
WALL_INSET_M = 1.45


def hex_id(rng: np.random.Generator) -> str:
    return "".join(f"{int(v):02x}" for v in rng.integers(0, 256, 16))


def _axis_points(lo: float, hi: float, rng: np.random.Generator) -> list[float]:
    span = hi - lo - 2 * WALL_INSET_M
    if span < 1.5:
        return [(lo + hi) / 2]
    n = math.ceil(span / 3.0) + 1
    return [lo + WALL_INSET_M + span * k / (n - 1) for k in range(n)]


def floor_z(room: dict, x: float) -> float:
    slope = room.get("slope")
    if slope is None:
        return room["floor_z"]
    frac = min(1.0, max(0.0, (x - slope["x_start"]) / (slope["x_end"] - slope["x_start"])))
    return room["floor_z"] + frac * slope["rise"]


def place_viewpoints(house: dict, rng: np.random.Generator) -> list[dict]:
    """Viewpoint dicts: id, room (or None), door (or None), position [x, y, z] of the camera, stairs flag."""
    vps: list[dict] = []

    def add(x: float, y: float, z_floor: float, room: int | None, door: int | None, stairs: bool) -> None:
        pos = [round(x, 3), round(y, 3), round(z_floor + CAMERA_HEIGHT_M, 3)]
        vps.append({"id": hex_id(rng), "room": room, "door": door, "position": pos, "stairs": stairs})

    for room in house["rooms"]:
        x0, y0, x1, y1 = room["rect"]
        if room["slope"] is not None:
            s = room["slope"]
            yc = next(d["segment"][1] + 0.5 for d in house["doors"] if room["id"] in d["rooms"])
            for x in (s["x_start"] + 0.8, s["x_end"] - 0.8):
                add(x, yc, floor_z(room, x), room["id"], None, True)
            continue
        for x in _axis_points(x0, x1, rng):
            for y in _axis_points(y0, y1, rng):
                jx, jy = rng.uniform(-0.15, 0.15, 2)
                add(x + jx, y + jy, room["floor_z"], room["id"], None, False)
    for d in house["doors"]:
        sx0, sy0, sx1, sy1 = d["segment"]
        add((sx0 + sx1) / 2, (sy0 + sy1) / 2, d["z"][0], None, d["id"], False)
    return vps


def _blocked(a: np.ndarray, b: np.ndarray, objects: list[dict]) -> bool:
    """Does the 2-D segment a-b cross an object's (slightly grown) footprint on the same level?"""
    for obj in objects:
        if obj.get("wall_mounted") or abs(obj["center"][2] - obj["size"][2] / 2 - (a[2] - CAMERA_HEIGHT_M)) > 1.0:
            continue
        c, s = obj["center"], obj["size"]
        lo = np.array([c[0] - s[0] / 2 - 0.15, c[1] - s[1] / 2 - 0.15])
        hi = np.array([c[0] + s[0] / 2 + 0.15, c[1] + s[1] / 2 + 0.15])
        d = b[:2] - a[:2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - a[:2]) / d, (hi - a[:2]) / d
        t1, t2 = np.nan_to_num(t1, nan=-np.inf), np.nan_to_num(t2, nan=np.inf)
        near, far = np.minimum(t1, t2).max(), np.maximum(t1, t2).min()
        if near <= far and far >= 0 and near <= 1:
            return True
    return False


def edges_of(house: dict, vps: list[dict]) -> list[tuple[int, int]]:
    """Undirected edges (i < j) between viewpoint indices."""
    pos = np.array([v["position"] for v in vps])
    members: dict[int, list[int]] = {r["id"]: [] for r in house["rooms"]}
    for i, v in enumerate(vps):
        if v["room"] is not None:
            members[v["room"]].append(i)
        else:
            for r in house["doors"][v["door"]]["rooms"]:
                members[r].append(i)
    edges: set[tuple[int, int]] = set()
    for room in house["rooms"]:
        idx = sorted(members[room["id"]])
        g = nx.Graph()
        g.add_nodes_from(idx)
        if room["slope"] is not None:  # a chain along +x: low door, stair viewpoints, high door
            chain = sorted(idx, key=lambda i: pos[i, 0])
            g.add_edges_from(zip(chain, chain[1:], strict=False))
        else:
            for a in idx:
                for b in idx:
                    if a < b and np.linalg.norm(pos[a, :2] - pos[b, :2]) <= MAX_EDGE_M:
                        both_doors = vps[a]["room"] is None and vps[b]["room"] is None
                        if not both_doors and not _blocked(pos[a], pos[b], house["objects"]):
                            g.add_edge(a, b)
            comps = sorted(sorted(c) for c in nx.connected_components(g))
            while len(comps) > 1:
                first = comps[0]
                rest = [i for c in comps[1:] for i in c]
                dist = np.linalg.norm(pos[first][:, None, :2] - pos[rest][None, :, :2], axis=-1)
                ia, ib = np.unravel_index(np.argmin(dist), dist.shape)
                g.add_edge(first[ia], rest[ib])
                comps = sorted(sorted(c) for c in nx.connected_components(g))
        edges |= {(min(a, b), max(a, b)) for a, b in g.edges}
    return sorted(edges)


def connectivity_records(vps: list[dict], edges: list[tuple[int, int]]) -> list[dict]:
    """The `{scan}_connectivity.json` records: identity rotation, camera centre in the translation column."""
    n = len(vps)
    adj = np.zeros((n, n), dtype=bool)
    for a, b in edges:
        adj[a, b] = adj[b, a] = True
    pos = np.array([v["position"] for v in vps])
    same_level = np.abs(pos[:, None, 2] - pos[None, :, 2]) < LEVEL_HEIGHT_M * 0.75
    out = []
    for i, v in enumerate(vps):
        x, y, z = v["position"]
        record = {
            "image_id": v["id"],
            "pose": [1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, y, 0.0, 0.0, 1.0, z, 0.0, 0.0, 0.0, 1.0],
            "included": True,
            "unobstructed": [bool(b) for b in adj[i]],
            "visible": [bool(b) for b in (adj[i] | same_level[i]) & (np.arange(n) != i)],
            "height": CAMERA_HEIGHT_M,
        }
        out.append(record)
    return out
