"""`navgpt2 reason --out`: reasoning.jsonl, one map PNG and one HTML page per episode (views, reasoning, action).

Page and map files are named after `safe_stem(instr_id)`, so that every file stays directly inside `--out`."""

from __future__ import annotations

import base64
import html
import json
import math
import re
from collections import Counter
from pathlib import Path

from pipeline.common.filenames import safe_stem
from pipeline.common.jsonio import atomic_write_bytes
from pipeline.gallery.views import png_data_uri
from pipeline.r2r.datadir import DataDir
from policy.reason import AGREEMENTS, ReasonReport, StepRecord


def _map_png(path: Path, data: DataDir, ep, pred: list[str], metrics: dict, painter) -> None:
    """The episode's top-down picture (`pipeline.gallery.maps`), the policy as its one agent."""
    from pipeline.gallery.episodes import episode_view

    view = episode_view(ep, ["policy"], [pred], [metrics])
    atomic_write_bytes(path, painter.png(view, data.graph(ep.scan)))


def _clauses(instruction: str) -> list[str]:
    return [c for c in re.split(r"(?<=[.;,!?])\s+", instruction) if c]


def write_outputs(out: Path, rep: ReasonReport, chosen_eps, preds, data: DataDir, source) -> list[Path]:
    """reasoning.jsonl (every step), and per episode a map PNG and a self-contained HTML page."""
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "reasoning.jsonl"]
    lines = "".join(json.dumps(s.__dict__) + "\n" for s in rep.steps)
    atomic_write_bytes(files[0], lines.encode())
    counts = Counter(s.agreement for s in rep.steps)
    summary = {
        "episodes": rep.episodes,
        "steps": len(rep.steps),
        "agreement": rep.agreement_rate(),
        "counts": {k: counts.get(k, 0) for k in AGREEMENTS},
        "grounding": rep.grounding_rates(),
    }
    files.append(out / "summary.json")
    atomic_write_bytes(files[-1], (json.dumps(summary, indent=2) + "\n").encode())
    from pipeline.gallery.maps import MapPainter

    pred_of = {p["instr_id"]: [v for v, _, _ in p["trajectory"]] for p in preds}
    painter = MapPainter()
    for _, ep in chosen_eps[:20]:  # pages for the first 20 episodes (a split run writes the JSONL for all)
        stem = safe_stem(ep.instr_id)
        png = out / f"{stem}_map.png"
        _map_png(png, data, ep, pred_of[ep.instr_id], rep.metrics.get(ep.instr_id, {}), painter)
        page = out / f"{stem}.html"
        atomic_write_bytes(
            page,
            _page(
                ep, [s for s in rep.steps if s.instr_id == ep.instr_id], png, source, rep.metrics.get(ep.instr_id, {})
            ).encode(),
        )
        files += [png, page]
    return files


def _page(ep, steps: list[StepRecord], png: Path, source, metrics: dict) -> str:
    clauses = _clauses(ep.instruction)
    m = "  ".join(f"{k} {metrics[k]:.2f}" for k in ("TL", "NE", "SR", "SPL", "nDTW") if k in metrics)
    parts = [
        f"<html><head><meta charset='utf-8'><title>{html.escape(ep.instr_id)}</title><style>"
        "body{font-family:sans-serif;max-width:1100px;margin:auto} .c{display:inline-block;margin:3px;text-align:center;font-size:12px}"
        " .chosen img{outline:4px solid #d62728} mark{background:#ffe08a} .agree{color:#2ca02c} .disagree{color:#d62728}"
        "</style></head><body>",
        f"<h2>{html.escape(ep.instr_id)}</h2><p>{m}</p>",
        f"<img src='data:image/png;base64,{base64.b64encode(png.read_bytes()).decode()}' width=600>",
    ]
    for s in steps:
        # which part of the instruction: the clause at the same fraction of the episode (a heuristic, said so)
        at = min(len(clauses) - 1, math.floor(len(clauses) * s.step / max(len(steps), 1))) if clauses else 0
        instr = " ".join(f"<mark>{html.escape(c)}</mark>" if i == at else html.escape(c) for i, c in enumerate(clauses))
        ix = sorted({c["view_index"] for c in s.candidates})
        batch = source.load(ep.scan, s.viewpoint, ix)
        thumbs = []
        for c in s.candidates:
            cls = "c chosen" if s.action == f"candidate {c['index']}" else "c"
            img = (
                f"<img src='{png_data_uri(batch.pixels[ix.index(c['view_index'])])}'>"
                if batch.pixels is not None
                else "<div>(features only)</div>"
            )
            thumbs.append(f"<div class='{cls}'>{img}<br>{c['index']}: {c['degrees']:+.0f}&deg; {c['direction']}</div>")
        parts.append(
            f"<h3>step {s.step}</h3><p>{instr}</p>{''.join(thumbs)}"
            f"<p><b>reasoning:</b> {html.escape(s.reasoning) or '<i>(empty)</i>'}</p>"
            f"<p>policy: {s.action}; reasoning commits to: {s.commitment} -> "
            f"<span class='{s.agreement.split()[0]}'>{s.agreement}</span></p>"
        )
    parts.append("</body></html>")
    return "\n".join(parts)
