"""Instructions from paths: the path is cut into segments (start turn, doorways, turns, stairs, objects passed,
stop condition), each realised with one of a dozen phrasings.

Objects are only named when `geometry.object_visible` says a camera on the path, looking in the direction of
travel, sees them; so every landmark of an instruction is in some view along the reference path.
"""

from __future__ import annotations

import math
import re
from typing import NamedTuple

import numpy as np

from pipeline.demo.geometry import Scene, object_visible
from pipeline.demo.phrases import JOINERS, KINDS, TURN


class Segment(NamedTuple):
    kind: str  # a key of phrases.KINDS
    step: int  # index into the path where the segment's action starts
    room: str  # room type the segment refers to ("" when none)
    obj: int  # object id named, -1 when none
    turn: str  # "straight" | "left" | "right" | "around" (start) or "left" | "right" (turn)


def heading_between(a: np.ndarray, b: np.ndarray) -> float:
    """MatterSim heading of the step a -> b: radians clockwise from +y, in [0, 2pi)."""
    return math.atan2(b[0] - a[0], b[1] - a[1]) % (2 * math.pi)


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


def travel_headings(pos: np.ndarray) -> list[float]:
    """Heading of travel at each path viewpoint: its outgoing step; the goal keeps the incoming one. pos [L, 3]."""
    out = [heading_between(pos[i], pos[i + 1]) for i in range(len(pos) - 1)]
    return out + [out[-1]]


def turn_word(rel: float) -> str:
    deg = math.degrees(rel)
    if abs(deg) < 40:
        return "straight"
    if abs(deg) > 140:
        return "around"
    return "right" if deg > 0 else "left"


def object_name(world: dict, obj_id: int) -> str:
    obj = world["objects"][obj_id]
    return f"{obj['colour']} {obj['type']}"


def _room_of(world: dict, vp: dict, prev_room: int | None) -> int:
    if vp["room"] is not None:
        return vp["room"]
    rooms = world["doors"][vp["door"]]["rooms"]
    return rooms[1] if rooms[0] == prev_room else rooms[0]


def segments(world: dict, scene: Scene, path: list[int], heading0: float) -> list[Segment]:
    """Segments of the path (viewpoint indices into world['viewpoints']) started at heading0."""
    vps = [world["viewpoints"][i] for i in path]
    rooms = world["rooms"]
    pos = np.array([v["position"] for v in vps])
    heads = travel_headings(pos)

    def seen(step: int, obj_ids: list[int]) -> list[int]:
        return [o for o in obj_ids if object_visible(scene, world, pos[step], heads[step], o)]

    def in_room(rid: int) -> list[int]:
        return [o["id"] for o in world["objects"] if o["room"] == rid]

    start_room = _room_of(world, vps[0], None)
    out = [Segment("start", 0, rooms[start_room]["type"], -1, turn_word(wrap(heads[0] - heading0)))]
    cur = start_room
    named: set[int] = set()
    for i in range(1, len(vps)):
        last = i == len(vps) - 1
        vp = vps[i]
        if vp["stairs"] and not vps[i - 1]["stairs"]:
            up = any(v["position"][2] > vps[i - 1]["position"][2] + 1.0 for v in vps[i:]) or (pos[i, 2] > pos[i - 1, 2])
            out.append(Segment("stairs_up" if up else "stairs_down", i, "stairs", -1, ""))
        if vp["room"] is None and not last:  # a doorway: the room beyond is the next viewpoint's
            nxt = _room_of(world, vps[i + 1], cur) if vps[i + 1]["room"] is None else vps[i + 1]["room"]
            if nxt != cur and rooms[nxt]["type"] != "stairs":
                objs = [o for o in seen(i, in_room(nxt)) if o not in named]
                obj = objs[0] if objs else -1
                named.add(obj)
                out.append(Segment("enter_obj" if obj >= 0 else "enter", i, rooms[nxt]["type"], obj, ""))
            cur = nxt
            continue
        if vp["room"] is not None:
            cur = vp["room"]
        if last:
            break
        rel = wrap(heads[i] - heads[i - 1])
        if abs(math.degrees(rel)) >= 55 and vp["room"] is not None and not vp["stairs"]:
            objs = [o for o in seen(i, in_room(cur)) if o not in named]
            obj = objs[0] if objs else -1
            named.add(obj)
            out.append(Segment("turn_obj" if obj >= 0 else "turn", i, rooms[cur]["type"], obj, turn_word(rel)))
        elif vp["room"] is not None and not vp["stairs"]:
            objs = [o for o in seen(i - 1, in_room(cur)) if o not in named]
            near = [o for o in objs if np.linalg.norm(np.array(world["objects"][o]["center"][:2]) - pos[i, :2]) < 2.5]
            if near:
                named.add(near[0])
                out.append(Segment("pass", i, rooms[cur]["type"], near[0], ""))
    out.append(_stop(world, scene, vps, pos, heads, cur, named))
    return out


def _stop(
    world: dict, scene: Scene, vps: list[dict], pos: np.ndarray, heads: list[float], cur: int, named: set[int]
) -> Segment:
    goal, n = vps[-1], len(vps) - 1
    if goal["room"] is None:
        door_rooms = world["doors"][goal["door"]]["rooms"]
        prev = _room_of(world, vps[-2], None)
        ahead = door_rooms[1] if door_rooms[0] == prev else door_rooms[0]
        return Segment("stop_door", n, world["rooms"][ahead]["type"], -1, "")
    room = world["rooms"][goal["room"]]
    near = sorted(
        (float(np.linalg.norm(np.array(o["center"][:2]) - pos[-1, :2])), o["id"])
        for o in world["objects"]
        if o["room"] == goal["room"] and o["id"] not in named
    )
    for dist, oid in near:
        if dist < 2.3 and any(object_visible(scene, world, pos[k], heads[k], oid) for k in (n - 1, n)):
            return Segment("stop_obj", n, room["type"], oid, "")
    return Segment("stop_room", n, room["type"], -1, "")


def realise(world: dict, segs: list[Segment], rng: np.random.Generator, variant: int) -> str:
    """One instruction; `variant` 0..2 picks different phrasings and drops some optional segments."""
    parts = []
    for seg in segs:
        if seg.kind == "pass" and variant == 2:
            continue
        if seg.kind == "start" and seg.turn == "straight" and variant == 1:
            continue
        table = KINDS[seg.kind]
        template = table[(int(rng.integers(len(table))) + variant * 5) % len(table)]
        turn_opts = TURN.get(seg.turn, ("",))
        text = template.format(
            room=room_name(seg.room),
            obj=object_name(world, seg.obj) if seg.obj >= 0 else "",
            dir=seg.turn,
            turn=turn_opts[(int(rng.integers(len(turn_opts))) + variant) % len(turn_opts)],
        )
        parts.append(text)
    out = parts[0][0].upper() + parts[0][1:]
    for text in parts[1:]:
        joiner = JOINERS[int(rng.integers(len(JOINERS)))]
        out += joiner + (text[0].upper() + text[1:] if joiner.rstrip().endswith(".") else text)
    return articles(out + ".")


def articles(text: str) -> str:
    """'a orange plant' -> 'an orange plant'."""
    return re.sub(r"\b([Aa]) (?=[aeiou])", r"\1n ", text)


def room_name(rtype: str) -> str:
    return "stairwell" if rtype == "stairs" else rtype


def instructions(world: dict, segs: list[Segment], rng: np.random.Generator, n: int = 3) -> list[str]:
    """n differently worded instructions for one path."""
    out: list[str] = []
    for variant in range(n):
        text = realise(world, segs, rng, variant)
        for _ in range(5):
            if text not in out:
                break
            text = realise(world, segs, rng, variant)
        out.append(text)
    return out


def reading(world: dict, segs: list[Segment], blind: bool) -> tuple:
    """What a reader of an instruction can check of a path's segments, in order (`benchmarks/instruction_ceiling.py`).

    With vision: each segment as an instruction says it (kind, room type, the named object's colour and type, turn
    word; not its step: instructions do not count viewpoints). Blind: only what the geometry can confirm: the
    start's and each turn's word, and stairs up or down; doorways, rooms and objects need the views.
    """
    out: list[tuple] = []
    for s in segs:
        if not blind:
            out.append((s.kind, s.room, object_name(world, s.obj) if s.obj >= 0 else "", s.turn))
        elif s.kind == "start" or s.kind.startswith("turn"):
            out.append((s.kind.split("_")[0], s.turn))
        elif s.kind.startswith("stairs"):
            out.append((s.kind,))
    return tuple(out)
