"""Offline check of an R2R leaderboard submission (`navgpt2 evaluate --check-submission FILE --split test`).

The leaderboard format (Anderson et al. 2018, the R2R test server; DUET and NavGPT-2 write it for test):
`[{"instr_id": "<path_id>_<k>", "trajectory": [[viewpoint, heading, elevation], ...]}, ...]`. A valid file has one
entry per episode of the split, no other, each trajectory starting at its episode's start viewpoint and moving
only along edges of the scan's navigation graph (or staying put), with finite headings and elevations. Nothing is
scored, so the test split (start viewpoints only) can be checked. Every problem is listed, one line per record
and kind (the first step of a kind named, with how many steps share it), in the `InputError` format.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pipeline.common.errors import InputError
from pipeline.common.jsonio import read_json
from pipeline.r2r.annotations import Episode
from pipeline.r2r.graph import NavGraph

LAYOUT = "[viewpoint, heading, elevation]"


class _Object(dict):
    """A JSON object that remembers the keys it held more than once (the last value is kept, as Python does)."""

    repeated: tuple[str, ...] = ()


def _pairs(pairs: list[tuple[str, Any]]) -> _Object:
    obj = _Object(pairs)
    if len(obj) != len(pairs):
        keys = [k for k, _ in pairs]
        obj.repeated = tuple(dict.fromkeys(k for k in keys if keys.count(k) > 1))
    return obj


def _number(x: object) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _step_problems(traj: list, ep: Episode | None, graph: NavGraph | None) -> list[tuple[str, str]]:
    """(field, what) per kind of problem in one trajectory: its first step of that kind, and how many there are."""
    found: dict[str, list] = {}  # kind -> [first field, what, count]

    def note(kind: str, k: int, what: str) -> None:
        if kind in found:
            found[kind][2] += 1
        else:
            found[kind] = [f"trajectory[{k}]", what, 1]

    vps: list[tuple[int, str]] = []
    for k, step in enumerate(traj):
        if not (isinstance(step, list) and len(step) == 3 and isinstance(step[0], str)):
            note("layout", k, f"expected {LAYOUT} (the leaderboard layout), got {str(step)[:60]}")
            continue
        for j, name in ((1, "heading"), (2, "elevation")):
            if not _number(step[j]):
                note(f"{name} type", k, f"{name} {step[j]!r} is not a number")
            elif not math.isfinite(step[j]):
                note(name, k, f"{name} {step[j]} is not a finite number")
        vps.append((k, step[0]))
    if ep is not None and vps and vps[0][0] == 0 and vps[0][1] != ep.start:
        note("start", 0, f"starts at {vps[0][1]}, the episode starts at {ep.start}")
    if graph is not None:
        known = []
        for k, vp in vps:
            if graph.has(vp):
                known.append((k, vp))
            else:
                note("viewpoint", k, f"viewpoint {vp} is not in scan {graph.scan}")
        for (_, a), (k, b) in zip(known, known[1:], strict=False):
            if a != b and not graph.is_adjacent(a, b):
                note("teleport", k, f"move {a} -> {b} is not an edge of scan {graph.scan} (a teleport)")
    out = []
    for field, what, count in found.values():
        out.append((field, what + (f" ({count} steps like this)" if count > 1 else "")))
    return out


def submission_problems(
    path: str | Path, episodes: Sequence[Episode], graphs: Callable[[str], NavGraph]
) -> list[InputError]:
    """Every problem of the submission at `path` against `episodes`, in file order, then the missing episodes in
    split order; empty for a valid file. A file that cannot be read as a JSON array raises its one InputError.
    NaN and Infinity are read (as the `json` module writes them) so that they are reported on their record."""
    path = Path(path)
    data = read_json(path, nonfinite=True, pairs_hook=_pairs)
    if not isinstance(data, list):
        raise InputError(path, "expected a JSON array of {instr_id, trajectory} objects (the leaderboard format)")
    by_id = {ep.instr_id: ep for ep in episodes}
    first_at: dict[str, int] = {}
    problems: list[InputError] = []
    for r, entry in enumerate(data):
        if not isinstance(entry, dict):
            problems.append(InputError(path, "expected an object with 'instr_id' and 'trajectory'", record=r))
            continue
        iid = entry.get("instr_id")
        rec = f"{r} (instr_id {iid})" if isinstance(iid, str) else r
        for key in getattr(entry, "repeated", ()):
            problems.append(InputError(path, "appears twice in one object (a reader keeps one)", record=rec, field=key))
        for key in ("instr_id", "trajectory"):
            if key not in entry:
                problems.append(InputError(path, "missing field", record=rec, field=key))
        ep = None
        if "instr_id" in entry and not isinstance(iid, str):
            problems.append(
                InputError(path, f"expected a string such as '7_0', got {iid!r}", record=r, field="instr_id")
            )
        elif isinstance(iid, str) and iid not in by_id:
            problems.append(
                InputError(path, "unknown instr_id (not an episode of the split)", record=rec, field="instr_id")
            )
        elif isinstance(iid, str) and iid in first_at:
            what = f"duplicate instr_id (also at record {first_at[iid]})"
            problems.append(InputError(path, what, record=rec, field="instr_id"))
            ep = by_id[iid]
        elif isinstance(iid, str):
            first_at[iid] = r
            ep = by_id[iid]
        if "trajectory" not in entry:
            continue
        traj = entry["trajectory"]
        if not isinstance(traj, list) or not traj:
            problems.append(InputError(path, f"expected a non-empty list of {LAYOUT}", record=rec, field="trajectory"))
            continue
        graph = graphs(ep.scan) if ep is not None else None
        for field, what in _step_problems(traj, ep, graph):
            problems.append(InputError(path, what, record=rec, field=field))
    for iid in by_id:
        if iid not in first_at:
            problems.append(InputError(path, "missing: no entry for this episode of the split", record=iid))
    return problems


def check_submission_job(path, data_dir, split: str, echo=print) -> str:
    """`navgpt2 evaluate --check-submission`: echo every problem (one line each) and raise one InputError
    counting them, or return the line saying the file is valid. Nothing is written."""
    from pipeline.r2r.datadir import DataDir

    data = DataDir(data_dir)
    episodes = data.episodes(split)
    problems = submission_problems(path, episodes, data.graph)
    for p in problems:
        echo(str(p))
    if problems:
        first = str(problems[0]).removeprefix(f"{path}: ")
        n = f"{len(problems)} problem{'s' * (len(problems) > 1)}"
        raise InputError(path, f"not a valid submission for split {split!r}: {n}, listed above; the first: {first}")
    return f"{path}: a valid submission for split {split!r}: {len(episodes)} episodes, each once, on the graph"
