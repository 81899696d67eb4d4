"""The demo world as flat numpy arrays of primitives, and a vectorised ray caster over them.

Primitives: axis-aligned vertical wall pieces (one-sided, facing into their room, door gaps cut out), floor and
ceiling patches (planes z = a*x + b over a rectangle, one-sided; a != 0 only for the stairs), object boxes and
vertical cylinders. `cast` returns, per ray, the nearest hit distance, its flat-shaded colour and the object id
hit (-1 for walls, floors and misses). The renderer and the instruction generator's "is this object visible"
test both use it, so instructions only name what the views show.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

STAIR_TREAD_M = 0.3
FAR_M = 1e4


@dataclass(frozen=True)
class Scene:
    xwalls: np.ndarray  # [Kx, 6] float32: x, y_lo, y_hi, z_lo, z_hi, facing (sign of the inward normal)
    xwall_rgb: np.ndarray  # [Kx, 3] float32
    xwall_room: np.ndarray  # [Kx] int64 room of each primitive (also ywall_, patch_, box_, cyl_room)
    ywalls: np.ndarray  # [Ky, 6] float32: y, x_lo, x_hi, z_lo, z_hi, facing sign
    ywall_rgb: np.ndarray  # [Ky, 3]
    patches: np.ndarray  # [Kp, 8] float32: x0, y0, x1, y1, a, b, facing (+1 floor, -1 ceiling), tread x0 (nan)
    patch_rgb: np.ndarray  # [Kp, 3]
    boxes: np.ndarray  # [B, 6] float32: min xyz, max xyz
    box_rgb: np.ndarray  # [B, 3]
    box_ids: np.ndarray  # [B] int64 object ids
    cyls: np.ndarray  # [C, 5] float32: cx, cy, r, z_lo, z_hi
    cyl_rgb: np.ndarray  # [C, 3]
    cyl_ids: np.ndarray  # [C] int64
    ywall_room: np.ndarray
    patch_room: np.ndarray
    box_room: np.ndarray
    cyl_room: np.ndarray
    # object_visible's answers for this scene: the instruction generator and the stage-1 reasoning records ask
    # the same (eye, heading, object) again and again (59% of 87k calls on the default world; its build took 47 s
    # without the memo, 20 s with it)
    visible_memo: dict = field(default_factory=dict, compare=False, repr=False)

    def select(self, kx: np.ndarray, ky: np.ndarray, kp: np.ndarray, kb: np.ndarray, kc: np.ndarray) -> Scene:
        """The primitives picked by one boolean mask per group."""
        return Scene(
            xwalls=self.xwalls[kx],
            xwall_rgb=self.xwall_rgb[kx],
            xwall_room=self.xwall_room[kx],
            ywalls=self.ywalls[ky],
            ywall_rgb=self.ywall_rgb[ky],
            patches=self.patches[kp],
            patch_rgb=self.patch_rgb[kp],
            boxes=self.boxes[kb],
            box_rgb=self.box_rgb[kb],
            box_ids=self.box_ids[kb],
            cyls=self.cyls[kc],
            cyl_rgb=self.cyl_rgb[kc],
            cyl_ids=self.cyl_ids[kc],
            ywall_room=self.ywall_room[ky],
            patch_room=self.patch_room[kp],
            box_room=self.box_room[kb],
            cyl_room=self.cyl_room[kc],
        )

    def subset(self, rooms: np.ndarray, eye: np.ndarray) -> Scene:
        """Primitives of the given rooms that can face a camera at `eye` (one-sided back-face culling)."""
        kx = np.isin(self.xwall_room, rooms) & ((eye[0] - self.xwalls[:, 0]) * self.xwalls[:, 5] > 0)
        ky = np.isin(self.ywall_room, rooms) & ((eye[1] - self.ywalls[:, 0]) * self.ywalls[:, 5] > 0)
        kp = np.isin(self.patch_room, rooms)
        kb, kc = np.isin(self.box_room, rooms), np.isin(self.cyl_room, rooms)
        return self.select(kx, ky, kp, kb, kc)

    def spans(self, eye: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per group, the horizontal direction (centre, half width; radians) each primitive covers from `eye`.

        Half width is inf for primitives around the eye (its own floor and ceiling). [K] arrays per group.
        """
        ex, ey = float(eye[0]), float(eye[1])

        def arc(px: np.ndarray, py: np.ndarray, inside: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            ang = np.arctan2(px - ex, py - ey)  # [K, corners]
            rel = (ang - ang[:, :1] + np.pi) % (2 * np.pi) - np.pi
            lo, hi = rel.min(1), rel.max(1)
            return ang[:, 0] + (lo + hi) / 2, np.where(inside, np.inf, (hi - lo) / 2)

        xw, yw, p, b, c = self.xwalls, self.ywalls, self.patches, self.boxes, self.cyls
        out = [
            arc(np.stack([xw[:, 0], xw[:, 0]], 1), xw[:, 1:3], np.zeros(len(xw), bool)),
            arc(yw[:, 1:3], np.stack([yw[:, 0], yw[:, 0]], 1), np.zeros(len(yw), bool)),
        ]
        for r in (p[:, :4], b[:, [0, 1, 3, 4]]):  # [K, 4] x0, y0, x1, y1
            inside = (r[:, 0] <= ex) & (ex <= r[:, 2]) & (r[:, 1] <= ey) & (ey <= r[:, 3])
            px = np.stack([r[:, 0], r[:, 2], r[:, 0], r[:, 2]], 1)
            py = np.stack([r[:, 1], r[:, 1], r[:, 3], r[:, 3]], 1)
            out.append(arc(px, py, inside))
        dist = np.hypot(c[:, 0] - ex, c[:, 1] - ey)
        half = np.where(dist > c[:, 2], np.arcsin(np.clip(c[:, 2] / np.maximum(dist, 1e-6), 0, 1)), np.inf)
        out.append((np.arctan2(c[:, 0] - ex, c[:, 1] - ey), half))
        return out

    def in_view(self, spans: list[tuple[np.ndarray, np.ndarray]], centre_rad: float, half_rad: float) -> Scene:
        """Primitives whose horizontal arc overlaps the view's [centre - half, centre + half]."""
        masks = [np.abs((c - centre_rad + np.pi) % (2 * np.pi) - np.pi) <= h + half_rad for c, h in spans]
        return self.select(*masks)


def _split(lo: float, hi: float, gaps: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out, cur = [], lo
    for a, b in sorted(gaps):
        if a > cur:
            out.append((cur, a))
        cur = max(cur, b)
    if cur < hi:
        out.append((cur, hi))
    return out


def build_scene(world: dict) -> Scene:
    """Primitive arrays of one house (rooms, doors, objects of its world dict)."""
    xw, xrgb, yw, yrgb, pt, prgb = [], [], [], [], [], []
    xroom, yroom, proom = [], [], []
    for room in world["rooms"]:
        x0, y0, x1, y1 = room["rect"]
        zf, zc = room["floor_z"], room["ceiling_z"]
        wall = room["wall_rgb"]
        sides = {0: [], 1: [], 2: [], 3: []}  # west, east, south, north: (along lo, hi, z lo, z hi) door gaps
        for d in world["doors"]:
            if room["id"] not in d["rooms"]:
                continue
            sx0, sy0, sx1, sy1 = d["segment"]
            if sx0 == sx1:
                sides[0 if abs(sx0 - x0) < 1e-6 else 1].append((sy0, sy1, d["z"][0], d["z"][1]))
            else:
                sides[2 if abs(sy0 - y0) < 1e-6 else 3].append((sx0, sx1, d["z"][0], d["z"][1]))
        for side, gaps in sides.items():
            const = (x0, x1, y0, y1)[side]
            lo, hi = (y0, y1) if side < 2 else (x0, x1)
            facing = 1.0 if side in (0, 2) else -1.0  # normal points into the room: +axis for west/south walls
            pieces = [(a, b, zf, zc) for a, b in _split(lo, hi, [(g[0], g[1]) for g in gaps])]
            for a, b, gz0, gz1 in gaps:
                if gz1 < zc:
                    pieces.append((a, b, gz1, zc))
                if gz0 > zf:
                    pieces.append((a, b, zf, gz0))
            target, rgb, tag = (xw, xrgb, xroom) if side < 2 else (yw, yrgb, yroom)
            for a, b, za, zb in pieces:
                target.append((const, a, b, za, zb, facing))
                rgb.append(wall)
                tag.append(room["id"])
        slope = room.get("slope")
        floor = room["floor_rgb"]
        if slope is None:
            pt.append((x0, y0, x1, y1, 0.0, zf, 1.0, np.nan))
            prgb.append(floor)
        else:
            xs, xe, rise = slope["x_start"], slope["x_end"], slope["rise"]
            a = rise / (xe - xs)
            pt.append((x0, y0, xs, y1, 0.0, zf, 1.0, np.nan))
            pt.append((xs, y0, xe, y1, a, zf - a * xs, 1.0, xs))
            pt.append((xe, y0, x1, y1, 0.0, zf + rise, 1.0, np.nan))
            prgb += [floor, floor, floor]
        pt.append((x0, y0, x1, y1, 0.0, zc, -1.0, np.nan))
        prgb.append([238, 236, 228])
        proom += [room["id"]] * (len(pt) - len(proom))
    boxes, brgb, bids, cyls, crgb, cids, broom, croom = [], [], [], [], [], [], [], []
    for obj in world["objects"]:
        c, s = obj["center"], obj["size"]
        if obj["shape"] == "cylinder":
            cyls.append((c[0], c[1], min(s[0], s[1]) / 2, c[2] - s[2] / 2, c[2] + s[2] / 2))
            crgb.append(obj["rgb"])
            cids.append(obj["id"])
            croom.append(obj["room"])
        else:
            boxes.append(tuple(c[k] - s[k] / 2 for k in range(3)) + tuple(c[k] + s[k] / 2 for k in range(3)))
            brgb.append(obj["rgb"])
            bids.append(obj["id"])
            broom.append(obj["room"])

    def arr(rows: list, width: int) -> np.ndarray:
        return np.asarray(rows, dtype=np.float32).reshape(-1, width)

    def ints(rows: list) -> np.ndarray:
        return np.asarray(rows, dtype=np.int64)

    return Scene(
        xwalls=arr(xw, 6),
        xwall_rgb=arr(xrgb, 3),
        xwall_room=ints(xroom),
        ywalls=arr(yw, 6),
        ywall_rgb=arr(yrgb, 3),
        patches=arr(pt, 8),
        patch_rgb=arr(prgb, 3),
        boxes=arr(boxes, 6),
        box_rgb=arr(brgb, 3),
        box_ids=ints(bids),
        cyls=arr(cyls, 5),
        cyl_rgb=arr(crgb, 3),
        cyl_ids=ints(cids),
        ywall_room=ints(yroom),
        patch_room=ints(proom),
        box_room=ints(broom),
        cyl_room=ints(croom),
    )


def nearby_rooms(world: dict, rooms: list[int], hops: int = 5) -> np.ndarray:
    """Rooms within `hops` doorways of any of `rooms`: all that a camera there can see."""
    seen = set(rooms)
    frontier = set(rooms)
    for _ in range(hops):
        frontier = {r for d in world["doors"] if set(d["rooms"]) & frontier for r in d["rooms"]} - seen
        seen |= frontier
    return np.asarray(sorted(seen), dtype=np.int64)


def cast(scene: Scene, origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit of rays from one origin. dirs [P, 3] (any length) -> t [P], rgb [P, 3] float32, obj id [P]."""
    o = np.asarray(origin, dtype=np.float32)
    d = np.asarray(dirs, dtype=np.float32)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        inv = np.float32(1.0) / d  # [P, 3]
        best_t = np.full(d.shape[0], FAR_M, dtype=np.float32)
        best_rgb = np.zeros((d.shape[0], 3), dtype=np.float32)
        best_id = np.full(d.shape[0], -1, dtype=np.int64)

        def take(t: np.ndarray, rgb: np.ndarray, ids: np.ndarray | None = None) -> None:
            closer = t < best_t
            best_t[closer] = t[closer]
            best_rgb[closer] = rgb[closer]
            best_id[closer] = -1 if ids is None else ids[closer]

        for walls, rgbs, ax, shade in (
            (scene.xwalls, scene.xwall_rgb, 0, 0.82),
            (scene.ywalls, scene.ywall_rgb, 1, 1.0),
        ):
            if not len(walls):
                continue
            t = (walls[:, 0] - o[ax]) * inv[:, ax : ax + 1]  # [P, K]
            along = o[1 - ax] + t * d[:, 1 - ax : 2 - ax]
            z = o[2] + t * d[:, 2:3]
            ok = (t > 1e-4) & (along >= walls[:, 1]) & (along <= walls[:, 2]) & (z >= walls[:, 3]) & (z <= walls[:, 4])
            ok &= d[:, ax : ax + 1] * walls[:, 5] < 0  # only the face that looks into its room
            t = np.where(ok, t, FAR_M)
            k = t.argmin(1)
            tk = t[np.arange(len(t)), k]
            take(tk, rgbs[k] * shade)
        if len(scene.patches):
            p = scene.patches
            denom = d[:, 2:3] - p[:, 4] * d[:, 0:1]  # [P, K]
            t = (p[:, 4] * o[0] + p[:, 5] - o[2]) / denom
            x = o[0] + t * d[:, 0:1]
            y = o[1] + t * d[:, 1:2]
            ok = (t > 1e-4) & (x >= p[:, 0]) & (x <= p[:, 2]) & (y >= p[:, 1]) & (y <= p[:, 3]) & (denom * p[:, 6] < 0)
            t = np.where(ok, t, FAR_M)
            k = t.argmin(1)
            rows = np.arange(len(t))
            tk = t[rows, k]
            shade = np.where(p[k, 6] > 0, np.float32(0.9), np.float32(1.0))
            stripe_x0 = p[k, 7]
            tread = np.floor((x[rows, k] - stripe_x0) / STAIR_TREAD_M) % 2 == 1
            shade = np.where(np.isfinite(stripe_x0) & tread, np.float32(0.65), shade)
            take(tk, scene.patch_rgb[k] * shade[:, None])
        if len(scene.boxes):
            b = scene.boxes
            for ax, shade in ((0, 0.78), (1, 0.9), (2, 1.0)):
                # the one face per axis that can face the eye: min face if the eye is below it, max if above
                below, above = o[ax] < b[:, ax], o[ax] > b[:, ax + 3]
                keep = below | above
                if not keep.any():
                    continue
                bk = b[keep]
                face = np.where(below[keep], bk[:, ax], bk[:, ax + 3])
                t = (face - o[ax]) * inv[:, ax : ax + 1]  # [P, B']
                ok = t > 1e-4
                for other in (a for a in range(3) if a != ax):
                    c = o[other] + t * d[:, other : other + 1]
                    ok &= (c >= bk[:, other]) & (c <= bk[:, other + 3])
                t = np.where(ok, t, FAR_M)
                k = t.argmin(1)
                tk = t[np.arange(len(t)), k]
                take(tk, scene.box_rgb[keep][k] * shade, scene.box_ids[keep][k])
        if len(scene.cyls):
            c = scene.cyls
            ox, oy = o[0] - c[:, 0], o[1] - c[:, 1]  # [C]
            qa = d[:, 0:1] ** 2 + d[:, 1:2] ** 2  # [P, 1]
            qb = 2 * (ox * d[:, 0:1] + oy * d[:, 1:2])  # [P, C]
            qc = ox**2 + oy**2 - c[:, 2] ** 2
            disc = qb * qb - 4 * qa * qc
            ts = (-qb - np.sqrt(np.maximum(disc, 0))) / (2 * qa)
            zs = o[2] + ts * d[:, 2:3]
            side_ok = (disc >= 0) & (ts > 1e-4) & (zs >= c[:, 3]) & (zs <= c[:, 4])
            tc = (c[:, 4] - o[2]) * inv[:, 2:3]
            cx, cy = ox + tc * d[:, 0:1], oy + tc * d[:, 1:2]
            cap_ok = (tc > 1e-4) & (cx * cx + cy * cy <= c[:, 2] ** 2) & (d[:, 2:3] < 0)
            t_side = np.where(side_ok, ts, FAR_M)
            t_cap = np.where(cap_ok, tc, FAR_M)
            t = np.minimum(t_side, t_cap)
            k = t.argmin(1)
            rows = np.arange(len(t))
            on_cap = t_cap[rows, k] <= t_side[rows, k]
            hx = ox[k] + t[rows, k] * d[:, 0]
            lit = 0.75 + 0.2 * np.clip(hx / np.maximum(c[k, 2], 1e-3), -1, 1)
            shade = np.where(on_cap, np.float32(1.0), lit.astype(np.float32))
            take(t[rows, k], scene.cyl_rgb[k] * shade[:, None], scene.cyl_ids[k])
    return best_t, best_rgb, best_id


def object_visible(
    scene: Scene,
    world: dict,
    eye: np.ndarray,
    heading_rad: float,
    obj_id: int,
    half_fov_rad: float = np.radians(60),
    max_dist_m: float = 9.0,
) -> bool:
    """True when rays from `eye` to a few points of the object hit it first, within the horizontal fov.
    Memoised per scene (`Scene.visible_memo`); the scene and `world` must not change after the first call."""
    eye_arr = np.asarray(eye)
    key = (eye_arr.dtype.str, eye_arr.tobytes(), float(heading_rad), obj_id, float(half_fov_rad), float(max_dist_m))
    hit = scene.visible_memo.get(key)
    if hit is None:
        hit = scene.visible_memo[key] = _object_visible(
            scene, world, eye_arr, heading_rad, obj_id, half_fov_rad, max_dist_m
        )
    return hit


def _object_visible(
    scene: Scene, world: dict, eye: np.ndarray, heading_rad: float, obj_id: int, half_fov_rad: float, max_dist_m: float
) -> bool:
    obj = world["objects"][obj_id]
    c, s = np.asarray(obj["center"], dtype=np.float64), np.asarray(obj["size"], dtype=np.float64)
    offsets = np.array([[0, 0, 0], [0.3, 0, 0], [-0.3, 0, 0], [0, 0.3, 0], [0, -0.3, 0], [0, 0, 0.3]])
    targets = c + offsets * s
    vec = targets - eye
    dist = np.linalg.norm(vec[:, :2], axis=1)
    ang = np.arctan2(vec[:, 0], vec[:, 1]) - heading_rad
    ang = (ang + np.pi) % (2 * np.pi) - np.pi
    ok = (np.abs(ang) <= half_fov_rad) & (dist <= max_dist_m)
    if not ok.any():
        return False
    _, _, ids = cast(scene, eye, vec[ok])
    return bool((ids == obj_id).any())
