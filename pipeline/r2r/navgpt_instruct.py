"""NavGPT-Instruct records (the stage-1 data of NavGPT-2): reading and validation with one-line errors.

Format of the released `NavGPT_train_v1.json` / `NavGPT_val_v1.json` (and the demo world's
`annotations/NavGPT_{train,val}.json`): a JSON array of objects with `scan`, `viewpoint`, `instruction`,
`candidate` {next viewpoint: {`viewID`: 0..35, `heading`: degrees relative to the agent}} and `llm_thought`
(the reasoning to learn). The candidate order of the object is the order of the prompt's candidate list.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

from pipeline.common.errors import InputError
from pipeline.common.jsonio import read_json


class Stage1Record(NamedTuple):
    scan: str
    viewpoint: str
    instruction: str
    candidates: tuple[tuple[str, int, float], ...]  # (next viewpoint, view index, heading in degrees)
    thought: str
    sample_id: str  # the record's `sample_id`, else its index

    def rel_headings_rad(self) -> list[float]:
        return [math.radians(h) for _, _, h in self.candidates]


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def read_stage1_records(path: str | Path, known_scan=None) -> list[Stage1Record]:
    """Parse a NavGPT-Instruct file; `known_scan(scan) -> bool` refuses records of scans the data dir lacks."""
    path = Path(path)
    data = read_json(path)
    if not isinstance(data, list) or not data:
        raise InputError(path, "expected a non-empty JSON array of NavGPT-Instruct records")
    out = []
    for r, item in enumerate(data):
        if not isinstance(item, dict):
            raise InputError(path, "expected an object", record=r)
        for f in ("scan", "viewpoint", "instruction", "candidate", "llm_thought"):
            if f not in item:
                raise InputError(path, "missing field", record=r, field=f)
        for f in ("scan", "viewpoint", "instruction", "llm_thought"):
            if not isinstance(item[f], str) or not item[f].strip():
                raise InputError(path, "expected a non-empty string", record=r, field=f)
        if known_scan is not None and not known_scan(item["scan"]):
            raise InputError(path, f"unknown scan {item['scan']!r} (no connectivity file)", record=r, field="scan")
        cand = item["candidate"]
        if not isinstance(cand, dict) or not cand:
            raise InputError(
                path, "expected a non-empty object {viewpoint: {viewID, heading}}", record=r, field="candidate"
            )
        cands = []
        for vp, c in cand.items():
            where = f"candidate.{vp}"
            if not isinstance(c, dict) or "viewID" not in c or "heading" not in c:
                raise InputError(path, "expected an object with 'viewID' and 'heading'", record=r, field=where)
            v = c["viewID"]
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < 36:
                raise InputError(path, f"expected a view index 0..35, got {v!r}", record=r, field=f"{where}.viewID")
            if not _is_num(c["heading"]):
                raise InputError(path, "expected a finite number (degrees)", record=r, field=f"{where}.heading")
            cands.append((vp, v, float(c["heading"])))
        record = Stage1Record(
            scan=item["scan"],
            viewpoint=item["viewpoint"],
            instruction=item["instruction"],
            candidates=tuple(cands),
            thought=item["llm_thought"],
            sample_id=str(item.get("sample_id", r)),
        )
        out.append(record)
    return out
