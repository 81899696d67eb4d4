"""`navgpt2 reason --out`: reasoning.jsonl, one map PNG and one HTML page per episode (views, reasoning, action).

Page and map files are named after `safe_stem(instr_id)`, so that every file stays directly inside `--out`."""

from __future__ import annotations

import base64
import html
import io
import json
import math
import re
from collections import Counter
from pathlib import Path

import numpy as np

from pipeline.common.filenames import safe_stem
from pipeline.common.jsonio import atomic_write_bytes
from pipeline.r2r.datadir import DataDir
from policy.reason import AGREEMENTS, ReasonReport, StepRecord


def _png_b64(img: np.ndarray, width: int = 160) -> str:
    from PIL import Image

    im = Image.fromarray(img)
    im = im.resize((width, max(1, round(im.height * width / im.width))))
    buf = io.BytesIO()
    im.save(buf, format="PNG")
    return base64.b64encode(buf.getvalue()).decode()


def _map_png(path: Path, data: DataDir, ep, pred: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = data.graph(ep.scan)
    xy = g.positions[:, :2]
    fig, ax = plt.subplots(figsize=(7, 6), dpi=110)
    for a, b in g.nx_graph.edges:
        pa, pb = xy[a], xy[b]  # nx_graph nodes are viewpoint indices
        ax.plot([pa[0], pb[0]], [pa[1], pb[1]], color="0.85", lw=0.8, zorder=1)
    ax.scatter(xy[:, 0], xy[:, 1], s=8, c=g.positions[:, 2], cmap="viridis", zorder=2)
    for seq, color, lab in ((ep.path, "tab:green", "ground truth"), (pred, "tab:red", "policy")):
        if seq:
            pts = np.array([xy[g.index[v]] for v in seq])
            ax.plot(
                pts[:, 0],
                pts[:, 1],
                color=color,
                lw=2.2 if color == "tab:green" else 1.6,
                alpha=0.8,
                label=lab,
                zorder=3,
            )
    for i, v in enumerate(dict.fromkeys(pred)):
        p = xy[g.index[v]]
        ax.annotate(str(i), p, textcoords="offset points", xytext=(4, 4), fontsize=8, color="tab:red")
    s, goal = xy[g.index[ep.start]], xy[g.index[ep.path[-1]]]
    ax.scatter([s[0]], [s[1]], marker="*", s=220, c="gold", edgecolors="k", zorder=4, label="start")
    ax.scatter(
        [goal[0]], [goal[1]], marker="o", s=140, facecolors="none", edgecolors="tab:green", lw=2, zorder=4, label="goal"
    )
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{ep.instr_id} ({ep.scan})", fontsize=10)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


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
    pred_of = {p["instr_id"]: [v for v, _, _ in p["trajectory"]] for p in preds}
    for _, ep in chosen_eps[:20]:  # pages for the first 20 episodes (a split run writes the JSONL for all)
        stem = safe_stem(ep.instr_id)
        png = out / f"{stem}_map.png"
        _map_png(png, data, ep, pred_of[ep.instr_id])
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
                f"<img src='data:image/png;base64,{_png_b64(batch.pixels[ix.index(c['view_index'])])}'>"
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
