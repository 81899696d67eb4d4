"""`navgpt2 reason`: roll out episodes with the trained policy and, at every step, let the frozen LLM explain
the decision with the paper's joint prompt; measure how often the explanation agrees with the action.

The paper (Sec. 4.3, Fig. 1) shows the reasoning but notes that it is not synchronised with the policy and does
not measure their agreement; we report it per step and overall. The policy acts on the cached latents exactly as
in `navgpt2 evaluate`; the reasoning re-encodes the candidate views online with the instruction-aware Q-former
(`pipeline.vlm.reasoner`), so it needs the backbone and an image source (demo renders or real view images).
"""

from __future__ import annotations

import base64
import html
import io
import json
import logging
import math
import re
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.r2r.candidates import view_heading_elevation
from pipeline.r2r.datadir import DataDir
from pipeline.common.errors import InputError
from pipeline.common.jsonio import atomic_write_bytes
from pipeline.store.latents import LatentStore
from policy.checkpoint import load_policy
from policy.env import NavEnv
from pipeline.r2r.scoring import score_trajectories
from pipeline.r2r.predictions import flatten_trajectory
from policy.rollout import rollout

log = logging.getLogger(__name__)
AGREEMENTS = ("agree", "disagree", "no commitment")


@dataclass(frozen=True)
class ReasonConfig:
    checkpoint: Path  # policy checkpoint (best.safetensors)
    store: Path  # the latent store the policy was trained on
    data_dir: Path  # R2R-layout data dir
    backbone: str | None = None  # VLM preset; None = the store's backbone
    backbone_path: Path | None = None  # local HF dir of the backbone
    images: str = "demo"  # image source for the candidate views: "demo" | view-image dir | .h5 | .lmdb
    num_beams: int = 5  # official generation defaults ...
    repetition_penalty: float = 1.5
    max_new_tokens: int = 256
    length_penalty: float = 1.0
    out: Path | None = None  # HTML/PNG/JSONL here


@dataclass
class StepRecord:
    instr_id: str
    step: int
    viewpoint: str
    candidates: list[dict]  # {"index", "viewpoint", "degrees", "direction"}
    reasoning: str
    commitment: str  # "candidate 2" | "direction left" | "stop" | "none"
    action: str  # "candidate i" | "stop" | "ghost <viewpoint>"
    agreement: str
    grounding: str | None = None  # demo worlds, steps to a candidate: "decision" | "elsewhere" | "no"

    def block(self) -> str:
        cands = "; ".join(f"{c['index']}: {c['degrees']:+.0f} deg {c['direction']}" for c in self.candidates)
        return (f"step {self.step} at {self.viewpoint[:8]}  candidates [{cands}]\n"
                f"  reasoning: {self.reasoning or '(empty)'}\n"
                f"  policy: {self.action}; reasoning commits to: {self.commitment} -> {self.agreement}"
                + (f"; names the destination: {self.grounding}" if self.grounding else ""))  # fmt: skip


@dataclass
class ReasonReport:
    steps: list[StepRecord]
    metrics: dict[str, dict[str, float]]  # instr_id -> episode metrics
    files: list[Path] = field(default_factory=list)

    def agreement_rate(self) -> float:
        """Share of steps where the reasoning commits to something and it is the policy's action."""
        return sum(s.agreement == "agree" for s in self.steps) / max(len(self.steps), 1)

    def by_step(self) -> dict[int, float]:
        groups = defaultdict(list)
        for s in self.steps:
            groups[s.step].append(s.agreement == "agree")
        return {k: float(np.mean(v)) for k, v in sorted(groups.items())}

    def grounding_rates(self) -> dict[str, float] | None:
        """Share of steps to a candidate whose reasoning names where it leads: in its decision sentence, anywhere."""
        g = [s.grounding for s in self.steps if s.grounding is not None]
        if not g:
            return None
        return {"decision": sum(x == "decision" for x in g) / len(g), "anywhere": sum(x != "no" for x in g) / len(g),
                "steps": len(g)}  # fmt: skip

    def summary(self) -> str:
        counts = Counter(s.agreement for s in self.steps)
        lines = [
            f"{len(self.metrics)} episodes, {len(self.steps)} steps; agreement {100 * self.agreement_rate():.1f}% "
            f"({', '.join(f'{k} {counts.get(k, 0)}' for k in AGREEMENTS)})",  # fmt: skip
            "by step: " + ", ".join(f"{k}: {100 * v:.0f}%" for k, v in self.by_step().items()),
        ]
        g = self.grounding_rates()
        if g is not None:
            lines.append(f"grounding: {100 * g['decision']:.1f}% of {g['steps']} steps name the chosen candidate's "
                         f"destination in the decision sentence ({100 * g['anywhere']:.1f}% anywhere)")  # fmt: skip
        for iid, m in list(self.metrics.items())[:5]:
            lines.append(f"{iid}: " + "  ".join(f"{k} {m[k]:.2f}" for k in ("TL", "NE", "SR", "SPL", "nDTW")))
        return "\n".join(lines)


def _episodes(data: DataDir, store: LatentStore, instr_ids: list[str] | None, split: str | None, limit: int):
    if instr_ids:
        found = {}
        for sp in store.splits:
            for ep in data.episodes(sp):
                if ep.instr_id in instr_ids:
                    found[ep.instr_id] = (sp, ep)
        missing = [i for i in instr_ids if i not in found]
        if missing:
            raise InputError(
                store.path, f"episode {missing[0]} is in none of the store's splits ({', '.join(store.splits)})"
            )
        return [found[i] for i in instr_ids]
    if split is None:
        raise InputError("--episode/--split", "give an episode id or a split")
    store.require_split(split)
    eps = data.episodes(split)
    return [(split, ep) for ep in (eps[:limit] if limit else eps)]


def run_reason(cfg: ReasonConfig, instr_ids: list[str] | None = None, split: str | None = None, limit: int = 0,
               echo=print) -> ReasonReport:  # fmt: skip
    from pipeline.vlm import backbone as vlm_mod
    from pipeline.store.units import make_source
    from pipeline.vlm.prompts import direction_word
    from pipeline.vlm.reasoner import GenerationConfig, agreement, commitment, reason_step

    store, data = LatentStore(cfg.store), DataDir(cfg.data_dir)
    model, meta = load_policy(cfg.checkpoint, store)
    chosen_eps = _episodes(data, store, instr_ids, split, limit)
    backbone = cfg.backbone or store.manifest.get("backbone", {}).get("name", "tiny")
    vlm = vlm_mod.FrozenVLM.from_preset(backbone, cfg.backbone_path)
    source = make_source(cfg.images, cfg.data_dir)
    gen = GenerationConfig(cfg.num_beams, cfg.repetition_penalty, cfg.max_new_tokens, cfg.length_penalty)
    env = NavEnv(data, store, blind=meta.train.blind)
    labeller = None
    if (Path(cfg.data_dir) / "world").is_dir():  # a demo world: its labels say where each candidate leads
        from pipeline.demo.captions import DemoLabeller

        labeller = DemoLabeller(cfg.data_dir)
    res = rollout(model.eval(), env, [ep for _, ep in chosen_eps], "argmax", bf16=meta.train.bf16, max_steps=meta.train.max_steps,
                  geometry_ensemble=meta.train.geometry_ensemble)  # as `navgpt2 evaluate` rolls it out  # fmt: skip
    steps: list[StepRecord] = []
    seen_step: Counter = Counter()
    for s in range(len(res.log)):
        ep = chosen_eps[res.log.episode[s]][1]
        vp, view = res.log.viewpoint[s], res.log.view_index[s]
        cands, _ = env.candidates(ep.scan, vp)
        t = seen_step[ep.instr_id]
        seen_step[ep.instr_id] += 1
        if not cands:
            continue
        heading = view_heading_elevation(view)[0]
        rel = [c.heading_rad - heading for c in cands]
        ix = sorted({c.view_index for c in cands})
        batch = source.load(ep.scan, vp, ix)
        pick = [ix.index(c.view_index) for c in cands]
        views = type(batch)(None if batch.pixels is None else batch.pixels[pick],
                            None if batch.vit_features is None else batch.vit_features[pick])  # fmt: skip
        out = reason_step(vlm, ep.instruction, views, rel, gen)
        chosen = res.log.chosen[s]
        idx = _candidate_of(env, res.states[res.log.episode[s]], vp, chosen, cands)
        com = commitment(out.text, len(cands), out.rel_degrees)
        if chosen is not None and idx is None:  # a far ghost node whose first hop is not a candidate here
            agree = "no commitment" if com.kind == "none" else "disagree"
        else:
            agree = agreement(com, idx, out.rel_degrees)
        rec = StepRecord(
            instr_id=ep.instr_id, step=t, viewpoint=vp,
            candidates=[{"index": i, "viewpoint": c.viewpoint, "degrees": d, "direction": direction_word(d), "view_index": c.view_index}
                        for i, (c, d) in enumerate(zip(cands, out.rel_degrees, strict=True))],
            reasoning=out.text,
            commitment={"candidate": f"candidate {com.candidate}", "direction": f"direction {com.direction}"}.get(com.kind, com.kind),
            action="stop" if chosen is None else (f"candidate {idx}" if idx is not None else f"ghost {chosen[:8]}"),
            agreement=agree,
            grounding=None if labeller is None or idx is None else _grounding(labeller, ep.scan, vp, cands[idx].viewpoint, out.text),
        )  # fmt: skip
        steps.append(rec)
        echo(rec.block())
    preds = res.trajectories()
    trajs = {p["instr_id"]: flatten_trajectory(p["trajectory"], Path("<rollout>"), p["instr_id"]) for p in preds}
    by_split = defaultdict(list)
    for sp, ep in chosen_eps:
        by_split[sp].append(ep)
    metrics = {}
    for sp, eps in by_split.items():
        report = score_trajectories(sp, {e.instr_id: trajs[e.instr_id] for e in eps}, eps, data)
        metrics.update(report.per_episode)
    rep = ReasonReport(steps, metrics)
    if cfg.out is not None:
        rep.files = _write_outputs(cfg.out, rep, chosen_eps, preds, data, source)
    return rep


def _grounding(labeller, scan: str, vp: str, target: str, text: str) -> str:
    from pipeline.tuning.grounding import grounding

    g = grounding(text, labeller.target_words(scan, vp, target))
    return "decision" if g.decision else "elsewhere" if g.anywhere else "no"


def _candidate_of(env: NavEnv, st, vp: str, chosen: str | None, cands) -> int | None:
    """The index, in this step's candidate list, of the policy's choice (a far ghost node: its first hop)."""
    if chosen is None:
        return None
    for i, c in enumerate(cands):
        if c.viewpoint == chosen:
            return i
    try:
        first = st.gmap.path(vp, chosen)[0]
    except (ValueError, KeyError, IndexError):
        return None
    return next((i for i, c in enumerate(cands) if c.viewpoint == first), None)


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


def _write_outputs(out: Path, rep: ReasonReport, chosen_eps, preds, data: DataDir, source) -> list[Path]:
    """reasoning.jsonl (every step), and per episode a map PNG and a self-contained HTML page."""
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "reasoning.jsonl"]
    lines = "".join(json.dumps(s.__dict__) + "\n" for s in rep.steps)
    atomic_write_bytes(files[0], lines.encode())
    counts = Counter(s.agreement for s in rep.steps)
    summary = {"episodes": len(rep.metrics), "steps": len(rep.steps), "agreement": rep.agreement_rate(),
               "counts": {k: counts.get(k, 0) for k in AGREEMENTS}, "grounding": rep.grounding_rates()}  # fmt: skip
    files.append(out / "summary.json")
    atomic_write_bytes(files[-1], (json.dumps(summary, indent=2) + "\n").encode())
    pred_of = {p["instr_id"]: [v for v, _, _ in p["trajectory"]] for p in preds}
    for _, ep in chosen_eps[:20]:  # pages for the first 20 episodes (a split run writes the JSONL for all)
        png = out / f"{ep.instr_id}_map.png"
        _map_png(png, data, ep, pred_of[ep.instr_id])
        page = out / f"{ep.instr_id}.html"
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
    parts = [f"<html><head><meta charset='utf-8'><title>{html.escape(ep.instr_id)}</title><style>"
             "body{font-family:sans-serif;max-width:1100px;margin:auto} .c{display:inline-block;margin:3px;text-align:center;font-size:12px}"
             " .chosen img{outline:4px solid #d62728} mark{background:#ffe08a} .agree{color:#2ca02c} .disagree{color:#d62728}"
             "</style></head><body>",
             f"<h2>{html.escape(ep.instr_id)}</h2><p>{m}</p>",
             f"<img src='data:image/png;base64,{base64.b64encode(png.read_bytes()).decode()}' width=600>"]  # fmt: skip
    for s in steps:
        # which part of the instruction: the clause at the same fraction of the episode (a heuristic, said so)
        at = min(len(clauses) - 1, math.floor(len(clauses) * s.step / max(len(steps), 1))) if clauses else 0
        instr = " ".join(f"<mark>{html.escape(c)}</mark>" if i == at else html.escape(c) for i, c in enumerate(clauses))
        ix = sorted({c["view_index"] for c in s.candidates})
        batch = source.load(ep.scan, s.viewpoint, ix)
        thumbs = []
        for c in s.candidates:
            cls = "c chosen" if s.action == f"candidate {c['index']}" else "c"
            img = (f"<img src='data:image/png;base64,{_png_b64(batch.pixels[ix.index(c['view_index'])])}'>"
                   if batch.pixels is not None else "<div>(features only)</div>")  # fmt: skip
            thumbs.append(f"<div class='{cls}'>{img}<br>{c['index']}: {c['degrees']:+.0f}&deg; {c['direction']}</div>")
        parts.append(f"<h3>step {s.step}</h3><p>{instr}</p>{''.join(thumbs)}"
                     f"<p><b>reasoning:</b> {html.escape(s.reasoning) or '<i>(empty)</i>'}</p>"
                     f"<p>policy: {s.action}; reasoning commits to: {s.commitment} -> "
                     f"<span class='{s.agreement.split()[0]}'>{s.agreement}</span></p>")  # fmt: skip
    parts.append("</body></html>")
    return "\n".join(parts)
