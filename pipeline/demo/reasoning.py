"""NavGPT-Instruct stage-1 records: at a step of a reference path, the candidates as the agent sees them and a
written thought (surroundings, where in the instruction the agent is, which way it goes and why).
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.demo.episodes import House, PathRecord
from pipeline.demo.geometry import object_visible
from pipeline.demo.language import articles, object_name, travel_headings, wrap
from pipeline.demo.phrases import KINDS
from pipeline.r2r.candidates import relative_heading


def _direction(rel_rad: float) -> str:
    deg = math.degrees(rel_rad)
    if abs(deg) <= 30:
        return "straight ahead"
    if abs(deg) >= 150:
        return "behind me"
    side = "right" if deg > 0 else "left"
    return f"to my {side}" if abs(deg) >= 60 else f"ahead to the {side}"


def _place(house: House, vi: int) -> str:
    w = house.world
    vp = w["viewpoints"][vi]
    if vp["stairs"]:
        return "on the stairs"
    if vp["room"] is not None:
        return f"in the {w['rooms'][vp['room']]['type']}"
    a, b = (w["rooms"][r]["type"] for r in w["doors"][vp["door"]]["rooms"])
    return f"in the doorway between the {a} and the {b}"


def _where_to(house: House, vi: int) -> str:
    vp = house.world["viewpoints"][vi]
    if vp["stairs"]:
        return "the stairs"
    if vp["room"] is None:
        return "a doorway"
    return f"the {house.world['rooms'][vp['room']]['type']}"


def _plain(seg_kind: str, world: dict, seg) -> str:
    template = KINDS[seg_kind][0]
    obj = object_name(world, seg.obj) if seg.obj >= 0 else ""
    return template.format(room=seg.room, obj=obj, dir=seg.turn, turn=seg.turn if seg.turn else "go on")


def stage1_record(house: House, rec: PathRecord, step: int, instruction: str) -> dict:
    """One record at `step` (0 <= step < len(path) - 1) of a path."""
    w = house.world
    vi, target = rec.path[step], rec.path[step + 1]
    pos = house.positions[rec.path]
    heads = travel_headings(pos)
    agent_heading = rec.heading_rad if step == 0 else heads[step - 1]
    vp_id = w["viewpoints"][vi]["id"]
    cands = house.candidates[vp_id]
    index = house.graph.index
    candidate = {
        c.viewpoint: {
            "viewID": int(c.view_index),
            "heading": round(math.degrees(relative_heading(c.heading_rad, agent_heading)), 2),
        }
        for c in cands
    }
    eye = house.positions[vi]
    seen = []
    for o in w["objects"]:
        h = math.atan2(o["center"][0] - eye[0], o["center"][1] - eye[1])
        if object_visible(house.scene, w, eye, h, o["id"], max_dist_m=7.0):
            seen.append(f"a {object_name(w, o['id'])} {_direction(wrap(h - agent_heading))}")
    options = []
    for c in cands:
        rel = relative_heading(c.heading_rad, agent_heading)
        options.append(f"{_where_to(house, index[c.viewpoint])} {_direction(rel)}")
    done = [s for s in rec.segments if s.step <= step]
    current = next((s for s in rec.segments if s.step > step), rec.segments[-1])
    tgt_id = w["viewpoints"][target]["id"]
    rel_t = relative_heading(next(c.heading_rad for c in cands if c.viewpoint == tgt_id), agent_heading)
    parts = [f"I am {_place(house, vi)}."]
    parts.append(("Around me I can see " + ", ".join(seen[:4]) + ".") if seen else "I see no furniture nearby.")
    parts.append("The navigable directions lead to " + "; ".join(options) + ".")
    if len(done) > 1:
        parts.append(f"I have already done the part '{_plain(done[-1].kind, w, done[-1])}'.")
    else:
        parts.append("I am at the start of the instruction.")
    parts.append(f"The next part of the instruction is '{_plain(current.kind, w, current)}'.")
    goal_hint = (
        f"the {object_name(w, current.obj)}"
        if current.obj >= 0
        else f"the {current.room}"
        if current.room
        else "my goal"
    )
    parts.append(
        f"Moving {_direction(rel_t)} toward {_where_to(house, target)} brings me closer to {goal_hint}, "
        f"so I choose the candidate at {math.degrees(rel_t):.0f} degrees."
    )
    return {
        "scan": house.scan,
        "viewpoint": vp_id,
        "instruction": instruction,
        "candidate": candidate,
        "llm_thought": articles(" ".join(parts)),
        "sample_id": f"{rec.path_id}_{step}",
    }


def stage1_records(house: House, recs: list[PathRecord], rng: np.random.Generator, per_path: int = 2) -> list[dict]:
    out = []
    for rec in recs:
        steps = sorted(rng.choice(len(rec.path) - 1, size=min(per_path, len(rec.path) - 1), replace=False).tolist())
        for step in steps:
            k = int(rng.integers(len(rec.instructions)))
            out.append(stage1_record(house, rec, int(step), rec.instructions[k]))
    return out
