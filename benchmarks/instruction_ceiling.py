"""Diagnostic: how far can the demo world's instructions take a reader, with vision and without it?

The learning check "SR with vision - SR of the blind policy >= 20" is only reachable if the world's instructions
single out their paths for a reader who sees, and not for one who does not. This measures both, with the world's
own labels instead of a policy. For every episode of a demo split, every shortest path from its start to another
viewpoint is an alternative route (the reference path is one: the generator draws shortest paths); its segments
are made by the generator's own `segments` from the same start heading, and each is *read* two ways:

- `vision`: every segment as the instruction can say it: kind, room type, the named object's colour and type,
  turn word (where along the path a segment falls is not read: instructions do not count viewpoints);
- `blind`: only what a reader without views can check against the geometry: the start's turn word, each turn's
  word, and the stairs (up or down); doorways, rooms and objects cannot be told apart without seeing them.

An alternative is consistent with the instruction when its reading equals the reference's. A reader who knows
the house's graph and picks uniformly among the consistent alternatives succeeds with the share of them that end
within 3 m (graph distance) of the goal; the `ceiling` is that share averaged over the episodes, once over all
alternatives and once over those the generator could have drawn (`prior`: 4-7 viewpoints, 5-20 m). So it
bounds what the instruction's *information* allows, not what a policy exploring an unknown map reaches: an
upper bound for the blind policy (which also has no map) and a target for the vision one.

With `--predictions` (a `navgpt2 evaluate --checkpoint ... --output` predictions file of the same split), it also
says where those greedy episodes went wrong: success, stopped early on the reference path, overshot its end, or
departed from it at decision k, and what the reference path does at the node it should have gone to (its next
segment, or "straight" when that segment starts later).

And the first decision of every episode (`first_*`): how often the start's turn word ("turn left", relative to
the start heading) fits the reference's next node alone among the start's candidates, and where it does not, how
often a *label reader* picks it among the candidates sharing that word: it scores each candidate by how many of
its view's facts (the room its destination lies in, when another than the current one, or "stair"; the objects the
view shows, as `pipeline.demo.captions.DemoLabeller` labels them) the instruction names anywhere, ties split
evenly; no order, no map. It bounds nothing, but says whether the views can tell the candidates apart there.

Run: .venv/bin/python benchmarks/instruction_ceiling.py --data-dir demo [--predictions RUN/val_unseen_predictions.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.checkpoint_cli import fail  # noqa: E402

SUCCESS_M = 3.0  # R2R's success radius


def load_world(data_dir: Path) -> tuple[dict, dict]:
    """The demo houses behind a data dir (regenerated from world/stats.json, bit-exact), by scan, and its stats."""
    from pipeline.common.errors import InputError
    from pipeline.demo.world import SIZES, make_houses, read_stats

    stats = read_stats(data_dir)
    if stats is None:
        raise InputError(data_dir / "world" / "stats.json", "not a demo world: this diagnostic needs its labels")
    houses = {h.scan: h for h in make_houses(stats.seed, SIZES[stats.size])}
    return houses, {"seed": stats.seed, "size": stats.size}


def episode_ceilings(house, path: list[int], heading: float) -> dict[str, float]:
    """Per reading (and with the path prior): the share of consistent alternatives that succeed. `path` holds
    viewpoint indices of `house`."""
    from pipeline.demo.episodes import MAX_DIST_M, MAX_VPS, MIN_DIST_M, MIN_VPS
    from pipeline.demo.language import reading, segments

    start, goal = path[0], path[-1]
    ref = segments(house.world, house.scene, path, heading)
    keys = {b: reading(house.world, ref, b) for b in (False, True)}
    hits: dict[str, list[bool]] = {k: [] for k in ("vision", "vision_prior", "blind", "blind_prior")}
    for end, alt in house.paths[start].items():
        if end == start:
            continue
        segs = segments(house.world, house.scene, alt, heading)
        ok = house.length_m(house.paths[end][goal]) <= SUCCESS_M
        prior = MIN_VPS <= len(alt) <= MAX_VPS and MIN_DIST_M <= house.length_m(alt) <= MAX_DIST_M
        for blind, name in ((False, "vision"), (True, "blind")):
            if reading(house.world, segs, blind) == keys[blind]:
                hits[name].append(ok)
                if prior:
                    hits[name + "_prior"].append(ok)
    return {k: float(np.mean(v)) if v else 0.0 for k, v in hits.items()} | {
        "consistent_vision": len(hits["vision"]),
        "consistent_blind": len(hits["blind"]),
    }


def departures(house, path: list[int], traj: list[int], heading: float) -> tuple[str, int, str]:
    """(outcome, decision index of the departure or -1, what the reference does next) of one greedy episode."""
    from pipeline.demo.language import segments

    if house.length_m(house.paths[traj[-1]][path[-1]]) <= SUCCESS_M:
        return "success", -1, ""
    k = 0
    while k < min(len(path), len(traj)) and path[k] == traj[k]:
        k += 1
    if k == len(traj):
        return "stopped early on the path", -1, ""
    if k == len(path):
        return "overshot", -1, ""
    later = [s for s in segments(house.world, house.scene, path, heading) if s.step >= k]
    nxt = later[0].kind if later else "?"
    return "departed", k - 1, nxt if later and later[0].step == k else f"straight, then {nxt}"


def first_decision(labeller, ep) -> tuple[bool, float, float]:
    """(is the turn word unique at the start, label reader's expected accuracy among the candidates sharing it,
    chance there) of one episode (`pipeline.r2r.annotations.Episode`); the last two are nan when it is unique."""
    from pipeline.demo.language import turn_word, wrap
    from pipeline.r2r.candidates import viewpoint_candidates

    start, nxt = ep.path[0], ep.path[1]
    cands = viewpoint_candidates(labeller.data.graph(ep.scan), start)
    words = [turn_word(wrap(c.heading_rad - ep.heading_rad)) for c in cands]
    target = next(i for i, c in enumerate(cands) if c.viewpoint == nxt)
    same = [i for i, w in enumerate(words) if w == words[target]]
    if len(same) == 1:
        return True, float("nan"), float("nan")
    world = labeller.world(ep.scan)
    here = next(v for v in world["viewpoints"] if v["id"] == start)["room"]
    here_type = world["rooms"][here]["type"] if here is not None else None
    text = ep.instruction.lower()

    def score(c) -> int:
        leads = labeller.leads_to(ep.scan, start, c.viewpoint)
        same_room = (leads.kind, leads.room) == ("room", here_type)  # every candidate in this room leads there
        room = "stair" if leads.kind == "stairs" else "" if same_room else leads.room
        facts = [room, *labeller.objects_in_view(ep.scan, start, c.view_index)]
        return sum(f in text for f in facts if f)

    scores = np.array([score(cands[i]) for i in same])
    best = np.flatnonzero(scores == scores.max())
    return False, (1 / len(best) if same.index(target) in best else 0.0), 1 / len(same)


def departure_report(source: Path, preds, records: list[dict], houses: dict, index: dict) -> dict:
    """`departures` of every prediction (R2R leaderboard format) of one of `records`' paths, as percentages of the
    episodes scored; an InputError names the file and the record when a prediction is not of this split's world."""
    from pipeline.common.errors import InputError

    by_path = {r["path_id"]: r for r in records}
    outcome, nxt, at = Counter(), Counter(), Counter()
    if not isinstance(preds, list):
        raise InputError(source, "expected a list of predictions ({instr_id, trajectory}), as `evaluate` writes")
    for k, pr in enumerate(preds):
        try:
            r = by_path.get(int(str(pr["instr_id"]).split("_")[0]))
            if r is None:  # a path past --limit
                continue
            idx = index[r["scan"]]
            traj = [idx[x[0]] for x in pr["trajectory"]]
        except (KeyError, TypeError, ValueError, IndexError) as e:
            raise InputError(
                source,
                f"expected an instr_id of this split and a trajectory of its house's viewpoints, got {e!r}",
                record=f"prediction {k}",
            ) from None
        traj = [v for i, v in enumerate(traj) if i == 0 or v != traj[i - 1]]  # turns in place repeat a node
        o, step, what = departures(houses[r["scan"]], [idx[v] for v in r["path"]], traj, r["heading"])
        outcome[o] += 1
        if o == "departed":
            nxt[what] += 1
            at[step] += 1
    n = sum(outcome.values())

    def pct(c: Counter) -> dict:
        return {key: round(100 * v / max(n, 1), 1) for key, v in c.most_common()}

    return {
        "episodes": n,
        "outcomes_pct": pct(outcome),
        "departed_before_pct": pct(nxt),
        "departed_at_decision_pct": dict(sorted(pct(at).items())),
    }


def main() -> None:
    from pipeline.common.errors import InputError
    from pipeline.demo.captions import DemoLabeller

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", type=Path, default=REPO / "demo")
    p.add_argument("--split", default="val_unseen")
    p.add_argument("--predictions", type=Path, help="greedy predictions of this split (`evaluate --output`)")
    p.add_argument("--limit", type=int, default=0, help="first N paths (0: all)")
    args = p.parse_args()
    if args.limit < 0:
        fail(f"--limit expects >= 0, got {args.limit}")
    t0 = time.perf_counter()
    try:
        houses, world = load_world(args.data_dir)
        ann = args.data_dir / "annotations" / f"R2R_{args.split}.json"
        if not ann.is_file():
            raise InputError(ann, "missing: no such split in this data dir")
        records = json.loads(ann.read_text())[: args.limit or None]
        preds = json.loads(args.predictions.read_text()) if args.predictions else []
    except (InputError, OSError, json.JSONDecodeError) as e:
        fail(e)
    index = {scan: {v["id"]: i for i, v in enumerate(h.world["viewpoints"])} for scan, h in houses.items()}
    per_path = []
    for r in records:
        house, idx = houses[r["scan"]], index[r["scan"]]
        per_path.append(episode_ceilings(house, [idx[v] for v in r["path"]], r["heading"]))
    out = {"data_dir": str(args.data_dir), **world, "split": args.split, "paths": len(per_path)}
    for key in per_path[0] if per_path else []:
        scale = 1 if key.startswith("consistent") else 100
        out[key] = round(scale * float(np.mean([c[key] for c in per_path])), 1)
    labeller = DemoLabeller(args.data_dir)
    kept = {r["path_id"] for r in records}
    firsts = np.array(
        [first_decision(labeller, ep) for ep in labeller.data.episodes(args.split) if int(ep.path_id) in kept],
        dtype=np.float64,
    )
    if len(firsts):
        ambiguous = firsts[firsts[:, 0] == 0]
        out |= {
            "first_turn_word_unique_pct": round(100 * float(firsts[:, 0].mean()), 1),
            "first_label_reader_pct": round(100 * float(np.mean(ambiguous[:, 1])), 1) if len(ambiguous) else None,
            "first_label_chance_pct": round(100 * float(np.mean(ambiguous[:, 2])), 1) if len(ambiguous) else None,
        }
    if args.predictions:
        try:
            out |= departure_report(args.predictions, preds, records, houses, index)
        except InputError as e:
            fail(e)
    print(json.dumps({**out, "seconds": round(time.perf_counter() - t0, 1)}))


if __name__ == "__main__":
    main()
