"""`navgpt2 reason`: roll out episodes with the trained policy and, at every step, let the frozen LLM explain
the decision with the paper's joint prompt; measure how often the explanation agrees with the action.

The paper (Sec. 4.3, Fig. 1) shows the reasoning but notes that it is not synchronised with the policy and does
not measure their agreement; we report it per step and overall. The policy acts on the cached latents exactly as
in `navgpt2 evaluate`; the reasoning re-encodes the candidate views online with the instruction-aware Q-former
(`pipeline.vlm.reasoner`), so it needs the backbone and an image source (demo renders or real view images).
"""

from __future__ import annotations

import logging
import math
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.common.errors import InputError, check_int, check_number
from pipeline.r2r.annotations import has_ground_truth
from pipeline.r2r.candidates import view_heading_elevation
from pipeline.r2r.datadir import DataDir
from pipeline.r2r.predictions import flatten_trajectory
from pipeline.r2r.scoring import score_trajectories
from pipeline.store.latents import LatentStore
from policy.checkpoint import load_policy
from policy.config import LATENTS
from policy.env import NavEnv
from policy.rollout import rollout

log = logging.getLogger(__name__)
AGREEMENTS = ("agree", "disagree", "no commitment")
WHERE = "reason config"  # what an InputError names; `pipeline.common.config.load` names the option


@dataclass(frozen=True)
class ReasonConfig:
    checkpoint: Path  # policy checkpoint (best.safetensors)
    store: Path  # the latent store the policy was trained on
    data_dir: Path  # R2R-layout data dir
    backbone: str | None = None  # VLM preset; None = the store's backbone
    backbone_path: Path | None = None  # local HF dir of the backbone
    images: str = "demo"  # image source for the candidate views: "demo" | "mp3d:DIR" | view-image dir | .h5 | .lmdb
    num_beams: int = 5  # beam width (official generation default)
    repetition_penalty: float = 1.5  # official generation default
    max_new_tokens: int = 256  # official generation default
    length_penalty: float = 1.0  # official generation default
    out: Path | None = None  # HTML/PNG/JSONL here
    latents: str | None = None  # the rollout's: "decoupled" | "joint" (policy.joint); None = as trained

    def __post_init__(self) -> None:
        for name in ("num_beams", "max_new_tokens"):
            check_int(getattr(self, name), WHERE, name, 1)
        check_number(self.repetition_penalty, WHERE, "repetition_penalty", "a positive number", low_open=True)
        check_number(self.length_penalty, WHERE, "length_penalty", "a number", -math.inf)
        if self.latents not in (None, *LATENTS):
            raise InputError(WHERE, f"expected one of {', '.join(LATENTS)}, got {self.latents!r}", field="latents")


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
        return (
            f"step {self.step} at {self.viewpoint[:8]}  candidates [{cands}]\n"
            f"  reasoning: {self.reasoning or '(empty)'}\n"
            f"  policy: {self.action}; reasoning commits to: {self.commitment} -> {self.agreement}"
            + (f"; names the destination: {self.grounding}" if self.grounding else "")
        )


@dataclass
class ReasonReport:
    steps: list[StepRecord]
    metrics: dict[str, dict[str, float]]  # instr_id -> episode metrics (none for a split without ground truth)
    files: list[Path] = field(default_factory=list)

    @property
    def episodes(self) -> int:
        return len({s.instr_id for s in self.steps})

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
        return {
            "decision": sum(x == "decision" for x in g) / len(g),
            "anywhere": sum(x != "no" for x in g) / len(g),
            "steps": len(g),
        }

    def summary(self) -> str:
        counts = Counter(s.agreement for s in self.steps)
        lines = [
            f"{self.episodes} episodes, {len(self.steps)} steps; agreement {100 * self.agreement_rate():.1f}% "
            f"({', '.join(f'{k} {counts.get(k, 0)}' for k in AGREEMENTS)})",
            "by step: " + ", ".join(f"{k}: {100 * v:.0f}%" for k, v in self.by_step().items()),
        ]
        g = self.grounding_rates()
        if g is not None:
            lines.append(
                f"grounding: {100 * g['decision']:.1f}% of {g['steps']} steps name the chosen candidate's "
                f"destination in the decision sentence ({100 * g['anywhere']:.1f}% anywhere)"
            )
        for iid, m in list(self.metrics.items())[:5]:
            lines.append(f"{iid}: " + "  ".join(f"{k} {m[k]:.2f}" for k in ("TL", "NE", "SR", "SPL", "nDTW")))
        return "\n".join(lines)


def _episodes(data: DataDir, store: LatentStore, instr_ids: list[str] | None, split: str | None, limit: int):
    if instr_ids and split is not None:
        raise InputError("--episode/--split", "give episode ids or a split, not both")
    if instr_ids and limit:
        raise InputError("--limit", "goes with --split, not with --episode")
    if instr_ids:
        repeated = next((i for k, i in enumerate(instr_ids) if i in instr_ids[:k]), None)
        if repeated is not None:
            raise InputError("--episode", f"episode {repeated} is given twice")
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


def run_reason(
    cfg: ReasonConfig, instr_ids: list[str] | None = None, split: str | None = None, limit: int = 0, echo=print
) -> ReasonReport:
    if limit < 0:
        raise InputError("--limit", f"expected >= 0, got {limit}")
    if cfg.out is not None:  # its own earlier pages may be rewritten; nothing else, and never an input's files
        from pipeline.vlm.backbone_dir import check_out_dir

        check_out_dir(cfg.out, "reasoning.jsonl", [cfg.store, cfg.data_dir])
    from pipeline.store.units import make_source
    from pipeline.vlm import backbone as vlm_mod
    from pipeline.vlm.prompts import direction_word
    from pipeline.vlm.reasoner import GenerationConfig, agreement, commitment, reason_step

    store, data = LatentStore(cfg.store), DataDir(cfg.data_dir)
    model, meta = load_policy(cfg.checkpoint, store)
    chosen_eps = _episodes(data, store, instr_ids, split, limit)
    backbone = cfg.backbone or store.manifest.get("backbone", {}).get("name", "tiny")
    joint = None
    if (cfg.latents or meta.train.latents) == "joint":  # the store's frozen VLM and images, checked
        from policy.joint import JointEncoder

        joint = JointEncoder.open(store, cfg.data_dir, cfg.images, cfg.backbone_path)
    if joint is not None and cfg.backbone is None:
        vlm = joint.vlm  # the same model: load it once
    else:
        vlm = vlm_mod.FrozenVLM.from_preset(backbone, cfg.backbone_path)
    source = joint.source if joint is not None else make_source(cfg.images, cfg.data_dir)
    gen = GenerationConfig(cfg.num_beams, cfg.repetition_penalty, cfg.max_new_tokens, cfg.length_penalty)
    env = NavEnv(data, store, blind=meta.train.blind, joint=joint)
    labeller = None
    if (Path(cfg.data_dir) / "world").is_dir():  # a demo world: its labels say where each candidate leads
        from pipeline.demo.captions import DemoLabeller

        labeller = DemoLabeller(cfg.data_dir)
    episodes = [ep for _, ep in chosen_eps]
    train = meta.train  # rolled out as `navgpt2 evaluate` rolls it out
    res = rollout(model.eval(), env, episodes, "argmax", bf16=train.bf16, max_steps=train.max_steps)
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
        views = type(batch)(
            None if batch.pixels is None else batch.pixels[pick],
            None if batch.vit_features is None else batch.vit_features[pick],
        )
        out = reason_step(vlm, ep.instruction, views, rel, gen)
        chosen = res.log.chosen[s]
        idx = _candidate_of(env, res.states[res.log.episode[s]], vp, chosen, cands)
        com = commitment(out.text, len(cands), out.rel_degrees)
        if chosen is not None and idx is None:  # a far ghost node whose first hop is not a candidate here
            agree = "no commitment" if com.kind == "none" else "disagree"
        else:
            agree = agreement(com, idx, out.rel_degrees)
        rec = StepRecord(
            instr_id=ep.instr_id,
            step=t,
            viewpoint=vp,
            candidates=[
                {
                    "index": i,
                    "viewpoint": c.viewpoint,
                    "degrees": d,
                    "direction": direction_word(d),
                    "view_index": c.view_index,
                }
                for i, (c, d) in enumerate(zip(cands, out.rel_degrees, strict=True))
            ],
            reasoning=out.text,
            commitment={"candidate": f"candidate {com.candidate}", "direction": f"direction {com.direction}"}.get(
                com.kind, com.kind
            ),
            action="stop" if chosen is None else (f"candidate {idx}" if idx is not None else f"ghost {chosen[:8]}"),
            agreement=agree,
            grounding=None
            if labeller is None or idx is None
            else _grounding(labeller, ep.scan, vp, cands[idx].viewpoint, out.text),
        )
        steps.append(rec)
        echo(rec.block())
    preds = res.trajectories()
    trajs = {p["instr_id"]: flatten_trajectory(p["trajectory"], Path("<rollout>"), p["instr_id"]) for p in preds}
    by_split = defaultdict(list)
    for sp, ep in chosen_eps:
        by_split[sp].append(ep)
    metrics = {}
    for sp, eps in by_split.items():
        if not has_ground_truth(eps):  # R2R test: the steps are explained, there is no route to score
            continue
        report = score_trajectories(sp, {e.instr_id: trajs[e.instr_id] for e in eps}, eps, data)
        metrics.update(report.per_episode)
    rep = ReasonReport(steps, metrics)
    if cfg.out is not None:
        from policy.reason_pages import write_outputs

        rep.files = write_outputs(cfg.out, rep, chosen_eps, preds, data, source)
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
