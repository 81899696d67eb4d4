"""Floor plans of demo houses: rectangular rooms on a grid, doorways between neighbours, stairs, objects.

A house is a dict (the `world/{scan}.json` format, minus viewpoints): `rooms` with an axis-aligned `rect`
[x0, y0, x1, y1] (metres), `floor_z`, `ceiling_z`, `level` and flat `wall_rgb` / `floor_rgb`; `doors` with the
two rooms they join, the wall line they sit on and their z range; `objects` as boxes or vertical cylinders with
a colour name. Room colours are a fixed base per room type jittered per house, so "kitchen" keeps one look
across houses while unseen houses still look different. A stairwell is a room spanning both levels whose floor
rises 3 m along +x between two landings.
"""

from __future__ import annotations

import numpy as np

LEVEL_HEIGHT_M = 3.0
DOOR_WIDTH_M = 1.0
DOOR_HEIGHT_M = 2.2
STAIR_LANDING_M = 0.9

# room type -> (wall rgb, floor rgb): saturated, pairwise distinct
ROOM_BASE = {
    "bedroom": ((80, 100, 215), (150, 95, 55)),
    "bathroom": ((40, 205, 215), (235, 235, 235)),
    "kitchen": ((245, 205, 40), (110, 110, 110)),
    "living room": ((210, 70, 50), (175, 125, 70)),
    "dining room": ((150, 50, 150), (85, 55, 35)),
    "hallway": ((210, 205, 165), (50, 95, 50)),
    "office": ((60, 160, 70), (55, 55, 120)),
    "laundry room": ((245, 135, 185), (175, 180, 205)),
    "stairs": ((165, 165, 165), (215, 105, 30)),
}
COLOURS = {
    "red": (225, 25, 25),
    "blue": (25, 55, 230),
    "green": (25, 175, 45),
    "yellow": (250, 220, 20),
    "orange": (250, 125, 10),
    "purple": (130, 30, 200),
    "pink": (250, 105, 190),
    "white": (250, 250, 250),
    "black": (20, 20, 20),
    "teal": (0, 150, 150),
    "brown": (120, 70, 30),
}
# object type -> (shape, along-wall length, depth, height, z offset above floor); shape "box"|"cylinder"|"wall"
OBJECT_SPECS = {
    "bed": ("box", 2.0, 0.85, 0.7, 0.0),
    "sofa": ("box", 2.0, 0.8, 0.9, 0.0),
    "armchair": ("box", 0.9, 0.8, 0.9, 0.0),
    "table": ("box", 1.6, 0.8, 0.8, 0.0),
    "desk": ("box", 1.4, 0.7, 0.8, 0.0),
    "chair": ("box", 0.6, 0.6, 1.0, 0.0),
    "fridge": ("box", 0.9, 0.75, 1.9, 0.0),
    "stove": ("box", 0.8, 0.7, 0.9, 0.0),
    "counter": ("box", 1.8, 0.7, 0.9, 0.0),
    "bookshelf": ("box", 1.2, 0.4, 1.9, 0.0),
    "wardrobe": ("box", 1.4, 0.6, 2.0, 0.0),
    "toilet": ("box", 0.5, 0.7, 0.8, 0.0),
    "sink": ("box", 0.7, 0.5, 0.9, 0.0),
    "bathtub": ("box", 1.7, 0.8, 0.6, 0.0),
    "washing machine": ("box", 0.7, 0.7, 0.9, 0.0),
    "cabinet": ("box", 1.0, 0.5, 1.2, 0.0),
    "bench": ("box", 1.4, 0.5, 0.5, 0.0),
    "plant": ("cylinder", 0.7, 0.7, 1.3, 0.0),
    "lamp": ("cylinder", 0.45, 0.45, 1.7, 0.0),
    "painting": ("wall", 1.2, 0.05, 0.9, 1.2),
    "tv": ("wall", 1.4, 0.08, 0.8, 0.9),
    "mirror": ("wall", 0.8, 0.05, 1.1, 1.0),
}
ROOM_OBJECTS = {
    "bedroom": ("bed", "lamp", "wardrobe", "painting", "plant", "mirror"),
    "bathroom": ("toilet", "sink", "bathtub", "mirror"),
    "kitchen": ("fridge", "stove", "counter", "sink"),
    "living room": ("sofa", "tv", "armchair", "plant", "bookshelf", "lamp"),
    "dining room": ("table", "chair", "cabinet", "painting", "plant"),
    "hallway": ("plant", "painting", "bench", "mirror"),
    "office": ("desk", "chair", "bookshelf", "lamp", "painting"),
    "laundry room": ("washing machine", "cabinet", "sink"),
    "stairs": (),
}
GROUND_TYPES = (
    "living room",
    "kitchen",
    "dining room",
    "hallway",
    "bathroom",
    "office",
    "laundry room",
    "bedroom",
)
UPPER_TYPES = ("bedroom", "bathroom", "office", "bedroom", "laundry room", "hallway")


def _jitter(rgb: tuple[int, int, int], rng: np.random.Generator, amount: int = 18) -> list[int]:
    return [int(np.clip(c + rng.integers(-amount, amount + 1), 0, 255)) for c in rgb]


def _room_types(n: int, first: tuple[str, ...], pool: tuple[str, ...], rng: np.random.Generator) -> list[str]:
    types = list(first[:n]) + [pool[int(rng.integers(len(pool)))] for _ in range(n - len(first))]
    return [types[i] for i in rng.permutation(n)]


def _spanning_doors(cells: list[tuple[int, int]], rng: np.random.Generator, extra_p: float) -> list[tuple[int, int]]:
    """Cell-index pairs to join: a random spanning tree over grid adjacency plus a few extra loops."""
    idx = {c: i for i, c in enumerate(cells)}
    pairs = sorted((idx[a], idx[b]) for a in cells for b in ((a[0] + 1, a[1]), (a[0], a[1] + 1)) if b in idx)
    order = [pairs[i] for i in rng.permutation(len(pairs))]
    parent = list(range(len(cells)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    chosen = []
    for a, b in order:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
            chosen.append((a, b))
        elif rng.random() < extra_p:
            chosen.append((a, b))
    return sorted(chosen)


def _door_between(ra: dict, rb: dict, rng: np.random.Generator, z: tuple[float, float]) -> dict:
    """A doorway in the wall shared by two grid-adjacent rooms, at least 1.5 m from the wall's ends."""
    ax0, ay0, ax1, ay1 = ra["rect"]
    bx0, by0, bx1, by1 = rb["rect"]
    if abs(ax1 - bx0) < 1e-6 or abs(bx1 - ax0) < 1e-6:  # shared wall at constant x
        x = ax1 if abs(ax1 - bx0) < 1e-6 else ax0
        lo, hi = max(ay0, by0), min(ay1, by1)
        c = float(rng.uniform(lo + 1.5, hi - 1.5)) if hi - lo > 3.0 else (lo + hi) / 2
        seg = [x, c - DOOR_WIDTH_M / 2, x, c + DOOR_WIDTH_M / 2]
    else:
        y = ay1 if abs(ay1 - by0) < 1e-6 else ay0
        lo, hi = max(ax0, bx0), min(ax1, bx1)
        c = float(rng.uniform(lo + 1.5, hi - 1.5)) if hi - lo > 3.0 else (lo + hi) / 2
        seg = [c - DOOR_WIDTH_M / 2, y, c + DOOR_WIDTH_M / 2, y]
    return {"rooms": sorted([ra["id"], rb["id"]]), "segment": [round(v, 3) for v in seg], "z": [z[0], z[1]]}


def make_house(rng: np.random.Generator, two_floors: bool, n_rows: int = 2, n_cols: int = 3) -> dict:
    """Rooms, doors and stairs of one house on an n_rows x n_cols grid (objects are added by `furnish`)."""
    if n_cols < 3 or n_rows < 1:
        raise ValueError(f"need at least 1 x 3 cells, got {n_rows} x {n_cols}")
    widths = rng.uniform(4.0, 6.0, n_cols).round(2)
    heights = rng.uniform(4.0, 6.0, n_rows).round(2)
    stair = (int(rng.integers(n_rows)), int(rng.integers(1, n_cols - 1))) if two_floors else None
    if stair is not None:
        widths[stair[1]] = max(widths[stair[1]], 5.0)
    xs, ys = np.concatenate([[0.0], np.cumsum(widths)]), np.concatenate([[0.0], np.cumsum(heights)])
    rooms: list[dict] = []
    doors: list[dict] = []
    levels = (0, 1) if two_floors else (0,)
    cell_room: dict[tuple[int, int, int], int] = {}
    for level in levels:
        cells = [(r, c) for r in range(n_rows) for c in range(n_cols) if (r, c) != stair]
        first = ("living room", "kitchen", "hallway", "bathroom", "bedroom") if level == 0 else ("bedroom", "bathroom")
        types = _room_types(len(cells), first, GROUND_TYPES if level == 0 else UPPER_TYPES, rng)
        for (r, c), rtype in zip(cells, types, strict=True):
            cell_room[(level, r, c)] = len(rooms)
            rooms.append(_room(len(rooms), rtype, level, [xs[c], ys[r], xs[c + 1], ys[r + 1]], rng))
        z0 = level * LEVEL_HEIGHT_M
        for a, b in _spanning_doors(cells, rng, extra_p=0.3):
            ra, rb = rooms[cell_room[(level, *cells[a])]], rooms[cell_room[(level, *cells[b])]]
            doors.append(_door_between(ra, rb, rng, (z0, z0 + DOOR_HEIGHT_M)))
    if stair is not None:
        r, c = stair
        room = _room(len(rooms), "stairs", 0, [xs[c], ys[r], xs[c + 1], ys[r + 1]], rng)
        room["ceiling_z"] = 2 * LEVEL_HEIGHT_M
        x0, x1 = room["rect"][0], room["rect"][2]
        room["slope"] = {
            "x_start": round(x0 + STAIR_LANDING_M, 3),
            "x_end": round(x1 - STAIR_LANDING_M, 3),
            "rise": LEVEL_HEIGHT_M,
        }
        rooms.append(room)
        yc = round(float(rng.uniform(ys[r] + 1.5, ys[r + 1] - 1.5)), 3)
        low, high = cell_room[(0, r, c - 1)], cell_room[(1, r, c + 1)]
        half = DOOR_WIDTH_M / 2
        lower_z, upper_z = [0.0, DOOR_HEIGHT_M], [LEVEL_HEIGHT_M, LEVEL_HEIGHT_M + DOOR_HEIGHT_M]
        doors.append({"rooms": sorted([low, room["id"]]), "segment": [x0, yc - half, x0, yc + half], "z": lower_z})
        doors.append({"rooms": sorted([high, room["id"]]), "segment": [x1, yc - half, x1, yc + half], "z": upper_z})
    for i, d in enumerate(doors):
        d["id"] = i
    return {"rooms": rooms, "doors": doors, "levels": len(levels)}


def _room(rid: int, rtype: str, level: int, rect: list[float], rng: np.random.Generator) -> dict:
    wall, floor = ROOM_BASE[rtype]
    z = level * LEVEL_HEIGHT_M
    return {
        "id": rid,
        "type": rtype,
        "level": level,
        "rect": [round(float(v), 3) for v in rect],
        "floor_z": z,
        "ceiling_z": z + LEVEL_HEIGHT_M,
        "wall_rgb": _jitter(wall, rng),
        "floor_rgb": _jitter(floor, rng),
        "slope": None,
    }


def _colour_for(room: dict, rng: np.random.Generator) -> str:
    """A named colour far enough from the room's wall and floor colours to stand out."""
    names = sorted(COLOURS)
    for _ in range(50):
        name = names[int(rng.integers(len(names)))]
        rgb = np.array(COLOURS[name])
        if min(np.abs(rgb - room["wall_rgb"]).sum(), np.abs(rgb - room["floor_rgb"]).sum()) > 200:
            return name
    return name


def furnish(house: dict, rng: np.random.Generator) -> None:
    """Put 1-3 objects of the room's type pool against each room's walls, clear of doorways."""
    objects: list[dict] = []
    for room in house["rooms"]:
        pool = ROOM_OBJECTS[room["type"]]
        if not pool:
            continue
        n = int(rng.integers(1, min(3, len(pool)) + 1))
        kinds = [pool[i] for i in rng.permutation(len(pool))[:n]]
        taken: list[tuple[int, float, float]] = []  # (side, lo, hi) along-wall intervals
        footprints: list[list[float]] = []  # [x0, y0, x1, y1] of placed objects
        for side, (lo, hi) in _door_intervals(house, room):
            taken.append((side, lo - 0.4, hi + 0.4))
        for kind in kinds:
            obj = _place(room, kind, taken, footprints, rng)
            if obj is not None:
                obj["colour"] = _colour_for(room, rng)
                obj["rgb"] = list(COLOURS[obj["colour"]])
                obj["id"] = len(objects)
                objects.append(obj)
    house["objects"] = objects


def _door_intervals(house: dict, room: dict) -> list[tuple[int, tuple[float, float]]]:
    """(side, (lo, hi)) of the room's doorways; sides 0..3 = west, east, south, north walls."""
    x0, y0, x1, y1 = room["rect"]
    out = []
    for d in house["doors"]:
        if room["id"] not in d["rooms"]:
            continue
        sx0, sy0, sx1, sy1 = d["segment"]
        if sx0 == sx1:
            out.append((0 if abs(sx0 - x0) < 1e-6 else 1, (sy0, sy1)))
        else:
            out.append((2 if abs(sy0 - y0) < 1e-6 else 3, (sx0, sx1)))
    return out


def _place(room: dict, kind: str, taken: list, footprints: list, rng: np.random.Generator) -> dict | None:
    shape, length, depth, height, z_off = OBJECT_SPECS[kind]
    x0, y0, x1, y1 = room["rect"]
    for _ in range(30):
        side = int(rng.integers(4))
        span = (y0, y1) if side < 2 else (x0, x1)
        lo_lim, hi_lim = span[0] + 0.2, span[1] - 0.2 - length
        if hi_lim <= lo_lim:
            continue
        lo = float(rng.uniform(lo_lim, hi_lim))
        hi = lo + length
        if any(s == side and lo < b and hi > a for s, a, b in taken):
            continue
        gap = 0.02 if shape == "wall" else 0.15
        inward = [x0 + gap, x1 - gap - depth, y0 + gap, y1 - gap - depth][side]
        box = [inward, lo, inward + depth, hi] if side < 2 else [lo, inward, hi, inward + depth]
        if any(
            box[0] < b[2] + 0.1 and box[2] > b[0] - 0.1 and box[1] < b[3] + 0.1 and box[3] > b[1] - 0.1
            for b in footprints
        ):
            continue
        taken.append((side, lo, hi))
        footprints.append(box)
        z0 = room["floor_z"] + z_off
        return {
            "type": kind,
            "room": room["id"],
            "shape": "cylinder" if shape == "cylinder" else "box",
            "center": [
                round((box[0] + box[2]) / 2, 3),
                round((box[1] + box[3]) / 2, 3),
                round(z0 + height / 2, 3),
            ],
            "size": [round(box[2] - box[0], 3), round(box[3] - box[1], 3), height],
            "wall_mounted": shape == "wall",
        }
    return None
