"""Reading and validating prediction files, in the formats VLN code writes them.

Accepted, per entry `{"instr_id": str, "trajectory": T}`:
- R2R leaderboard: T = [[viewpoint, heading, elevation], ...]
- plain viewpoint lists: T = [viewpoint, ...]
- DUET / official NavGPT-2 segment lists: T = [[start], [v1, v2], ...] (each segment the hops of one decision)
All become one flat viewpoint sequence; consecutive repeats are kept (they add 0 to TL).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

from pipeline.common.errors import InputError
from pipeline.common.jsonio import read_json
from pipeline.r2r.annotations import Episode
from pipeline.r2r.graph import NavGraph


def _is_number(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def flatten_trajectory(traj: object, path: Path, instr_id: str) -> list[str]:
    """One viewpoint sequence from any of the accepted trajectory layouts."""
    if not isinstance(traj, list) or not traj:
        raise InputError(path, "expected a non-empty list", record=instr_id, field="trajectory")
    out: list[str] = []
    for k, step in enumerate(traj):
        field = f"trajectory[{k}]"
        if isinstance(step, str):
            out.append(step)
        elif isinstance(step, list) and len(step) == 3 and isinstance(step[0], str) and all(map(_is_number, step[1:])):
            out.append(step[0])  # [viewpoint, heading, elevation]
        elif isinstance(step, list) and step and all(isinstance(v, str) for v in step):
            out.extend(step)  # a segment of hops
        else:
            raise InputError(
                path,
                "expected a viewpoint id, [viewpoint, heading, elevation] or a list of viewpoint ids",
                record=instr_id,
                field=field,
            )
    return out


def read_predictions(
    path: str | Path,
    episodes: Sequence[Episode],
    graphs: Callable[[str], NavGraph] | None = None,
    *,
    allow_partial: bool = False,
) -> tuple[dict[str, list[str]], list[str]]:
    """Validated {instr_id: viewpoint sequence} and the list of missing instr_ids (empty unless allow_partial).

    `graphs(scan) -> NavGraph` checks that every viewpoint exists and every move follows an edge.
    """
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, list):
        raise InputError(path, "expected a JSON array of {instr_id, trajectory} objects")
    by_id = {ep.instr_id: ep for ep in episodes}
    preds: dict[str, list[str]] = {}
    for r, entry in enumerate(data):
        if not isinstance(entry, dict) or "instr_id" not in entry or "trajectory" not in entry:
            raise InputError(path, "expected an object with 'instr_id' and 'trajectory'", record=r)
        iid = entry["instr_id"]
        if isinstance(iid, int) and not isinstance(iid, bool):
            iid = str(iid)
        if not isinstance(iid, str):
            raise InputError(path, "expected a string", record=r, field="instr_id")
        if iid not in by_id:
            raise InputError(path, "unknown instr_id (not in the split)", record=iid, field="instr_id")
        if iid in preds:
            raise InputError(path, "duplicate instr_id", record=iid, field="instr_id")
        vps = flatten_trajectory(entry["trajectory"], path, iid)
        ep = by_id[iid]
        if vps[0] != ep.start:
            raise InputError(
                path, f"starts at {vps[0]}, the episode starts at {ep.start}", record=iid, field="trajectory"
            )
        if graphs is not None:
            g = graphs(ep.scan)
            for k, vp in enumerate(vps):
                if not g.has(vp):
                    raise InputError(path, f"viewpoint {vp} is not in scan {ep.scan}", record=iid, field="trajectory")
                if k and vps[k - 1] != vp and not g.is_adjacent(vps[k - 1], vp):
                    raise InputError(path, f"move {vps[k - 1]} -> {vp} is not an edge", record=iid, field="trajectory")
        preds[iid] = vps
    missing = [iid for iid in by_id if iid not in preds]
    if missing and not allow_partial:
        raise InputError(
            path,
            f"{len(missing)} of {len(by_id)} episodes have no prediction (first: {missing[0]}); pass --allow-partial to score the rest",
        )
    return preds, missing
