"""Pre-train the `tiny-random` InstructBLIP, all of it, on a demo world's candidate views, freeze it and write it as a
backbone directory (`navgpt2 pretrain-tiny`); the shipped `tiny` presets are made this way.

It stands in for the public InstructBLIP checkpoint: a randomly initialised frozen LLM produces no language, and its
latents carry only what random features keep. The model learns, with the LLM's own language-modelling loss, four
tasks:
- describe a view (Q-former text = the store's fixed view query, LLM prompt = the image slot alone, exactly the
  context in which the store's view latents are taken): "This way leads to the kitchen. I can see a red table.";
- where does this direction lead: "To the kitchen.";
- which objects are visible: "I can see a red table." / "I see no furniture.";
- text only, the demo's language of reasoning (as the public FlanT5 brings its English): the stage-1 prompt of a
  NavGPT-Instruct record with every image slot left empty, target its `llm_thought`. Which room a candidate leads
  to is in the views, which the LLM gets only through the Q-former: that stays for stage 1 to learn.
Targets come from `pipeline.demo.captions` (the renderer's own ray caster). The views and records are those of a
separate demo world (`PretrainConfig.world_seed`, generated into a temporary dir), so every house of the default
demo world, train, val_seen and val_unseen alike, is as new to the VLM as Matterport3D is to the public
InstructBLIP (pre-training on the policy's training houses would give it cleaner latents there than on unseen ones).

With `align_weight` > 0, `alignment_loss` puts view latents and instruction latents in one space, as the policy
reads them: the LLM-encoder states at a view's 32 placeholders (the store's view latent) and those of a phrase
naming one thing the view shows ("the kitchen", "the red table"), encoded in the navigation prompt exactly as an
instruction is, are pulled together against the other views and phrases of the batch (symmetric InfoNCE,
CLIP-style, several positives per row): our small counterpart of the image-text contrastive part of BLIP-2's
pre-training, which gives the public InstructBLIP its shared space.

Same data, seed and thread count -> the same weights (no dropout, fixed sample order).
"""

from __future__ import annotations

import json
import logging
import re
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.common.errors import InputError, check_int, check_number
from pipeline.common.precision import bf16_is_fast
from pipeline.demo.captions import DemoLabeller, ViewLabels
from pipeline.tuning.optim import param_groups, warmup_cosine_lr
from pipeline.vlm import prompts

log = logging.getLogger(__name__)

QUESTIONS = ("", "Where does this direction lead?", "What objects can you see?")  # task 0: describe (no question)


@dataclass(frozen=True)
class PretrainConfig:
    steps: int = 600
    batch_size: int = 32  # views per step
    text_batch_size: int = 8  # text-only reasoning records per step (0: no reasoning text)
    lr: float = 1e-3
    warmup_steps: int = 50
    weight_decay: float = 0.05
    grad_clip: float = 1.0
    seed: int = 0
    world_seed: int = 1000  # the separate demo world learnt from (the default demo world is seed 0)
    world_size: str = "default"  # its size: default | tiny
    eval_split: str = "val_unseen"  # caption accuracy measured on this split of the --eval-data-dir world
    eval_views: int = 256
    max_views: int = 0  # training views kept (0 = all; a seeded subset, for tests)
    align_weight: float = 0.0  # view-phrase alignment loss weight (0, the shipped `tiny`: captions and reasoning only)
    align_temperature: float = 0.1  # InfoNCE temperature on cosine similarities
    # autocast where bf16 is native (pipeline.common.precision); fp32 weights
    bf16: bool = field(default_factory=bf16_is_fast)

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "eval_views"):
            check_int(getattr(self, name), "pretrain config", name, 1)
        for name in ("text_batch_size", "warmup_steps", "seed", "world_seed", "max_views"):
            check_int(getattr(self, name), "pretrain config", name, 0)
        if self.world_size not in ("default", "tiny"):
            raise InputError(
                "pretrain config", f"expected default or tiny, got {self.world_size!r}", field="world_size"
            )
        for name in ("lr", "align_temperature"):
            check_number(getattr(self, name), "pretrain config", name, "a positive number", low_open=True)
        check_number(self.align_weight, "pretrain config", "align_weight", "a number >= 0")


# the options `navgpt2 pretrain-tiny` exposes, with their PretrainConfig fields
CLI_OPTIONS = (
    ("--steps", "steps"),
    ("--world-seed", "world_seed"),
    ("--seed", "seed"),
    ("--align-weight", "align_weight"),
)


def recreate_command(cfg: PretrainConfig, out_dir: str | Path, eval_dir: str | Path | None) -> str:
    """The `navgpt2 pretrain-tiny` command that re-creates this backbone: every CLI option whose value differs from
    its default is named, so the recipe in navgpt2_backbone.json can be re-run as written."""
    default = PretrainConfig(bf16=cfg.bf16)
    parts = [f"navgpt2 pretrain-tiny --out {out_dir}"] + ([f"--eval-data-dir {eval_dir}"] if eval_dir else [])
    for flag, name in CLI_OPTIONS:
        value = getattr(cfg, name)
        if value != getattr(default, name):  # ints as written (1000000, not 1e+06), floats shortest (1, 0.5)
            parts.append(f"{flag} {value:g}" if isinstance(value, float) else f"{flag} {value}")
    return " ".join(parts)


def task_text(lab: ViewLabels, task: int) -> tuple[str, str, str]:
    """(Q-former text, LLM prompt, target) of one task on one view."""
    slot = prompts.view_prompt(prompts.NUM_QUERY_TOKENS)
    if task == 0:
        return prompts.VIEW_QUERY, slot, lab.caption()
    target = lab.where_text() if task == 1 else lab.objects_text()
    return QUESTIONS[task], f"{slot} {QUESTIONS[task]}", target


def render_views(labeller: DemoLabeller, labels: list[ViewLabels], vlm) -> torch.Tensor:
    """Preprocessed pixels of the labelled views (any order), float16 [n, 3, 224, 224]; rendered once per view."""
    from pipeline.store.units import make_source

    source = make_source("demo", labeller.data.root)
    rows: dict[tuple[str, str], dict[int, list[int]]] = {}
    for i, lab in enumerate(labels):
        rows.setdefault((lab.scan, lab.viewpoint), {}).setdefault(lab.view_index, []).append(i)
    out = torch.empty(len(labels), 3, 224, 224, dtype=torch.float16)
    for (scan, vp), by_view in rows.items():
        views = sorted(by_view)
        px = vlm.preprocess(list(source.load(scan, vp, views).pixels)).to(torch.float16)
        for k, v in enumerate(views):
            out[by_view[v]] = px[k]
    return out


_LEADS = re.compile(r"leads to (.*?)\.")


def caption_scores(texts: list[str], labels: list[ViewLabels]) -> dict[str, float]:
    """Generated descriptions against the labels: destination phrase exact, and object recall / precision."""
    where_ok, hit, named, truth = 0, 0, 0, 0
    for text, lab in zip(texts, labels, strict=True):
        m = _LEADS.search(text)
        where_ok += bool(m) and m.group(1) == " and ".join(lead.phrase() for lead in lab.leads)
        said = {o for o in re.findall(r"\ban? (\w+ [\w ]+?)(?= and\b|,|\.)", text.split(". ", 1)[-1])}
        hit += len(said & set(lab.objects))
        named += len(said)
        truth += len(lab.objects)
    n = max(len(texts), 1)
    return {
        "destination_acc": 100 * where_ok / n,
        "object_recall": 100 * hit / max(truth, 1),
        "object_precision": 100 * hit / max(named, 1),
    }


def pooled_view_latents(vlm, view_tokens: torch.Tensor) -> torch.Tensor:
    """Mean over the 32 placeholders of the store's view latents of these image tokens. [n, d], autograd on."""
    return vlm.view_hidden(view_tokens).mean(1)


def pooled_phrase_latents(vlm, phrases: list[str]) -> torch.Tensor:
    """Mean of the instruction latents of each phrase (encoded in the navigation prompt). [n, d], autograd on."""
    hidden, spans = vlm.instruction_hidden(phrases)
    return torch.stack([hidden[i, s + 1 : e].mean(0) for i, (s, e) in enumerate(spans)])


def info_nce(a: torch.Tensor, b: torch.Tensor, positive: torch.Tensor, temperature: float) -> torch.Tensor:
    """Symmetric InfoNCE between rows of `a` [n, d] and `b` [m, d] on cosine similarity; `positive` [n, m] bool marks
    every matching pair (each row and column has at least one), the target spreads evenly over them."""
    logits = F.normalize(a.float(), dim=-1) @ F.normalize(b.float(), dim=-1).T / temperature  # [n, m]
    pos = positive.float()
    a2b = -(F.log_softmax(logits, 1) * pos / pos.sum(1, keepdim=True)).sum(1).mean()
    b2a = -(F.log_softmax(logits, 0) * pos / pos.sum(0, keepdim=True)).sum(0).mean()
    return (a2b + b2a) / 2


def alignment_loss(
    vlm, view_tokens: torch.Tensor, labels: list[ViewLabels], rng: np.random.Generator, temperature: float
) -> torch.Tensor:
    """One phrase per view, drawn from its facts; a view matches every phrase of the batch that it shows."""
    facts = [lab.facts() for lab in labels]
    phrases = [f[rng.integers(len(f))] for f in facts]
    positive = torch.tensor([[p in f for p in phrases] for f in facts])  # [n, n], diagonal true
    return info_nce(pooled_view_latents(vlm, view_tokens), pooled_phrase_latents(vlm, phrases), positive, temperature)


@torch.inference_mode()
def fact_retrieval(vlm, pixels: torch.Tensor, labels: list[ViewLabels], batch: int = 64) -> dict[str, float]:
    """Held-out alignment: for each view, is the phrase (among every fact phrase of these views) whose latent is
    nearest to its view latent one of its facts? Percent of views; `chance` is the same for a random ranking."""
    phrases = sorted({f for lab in labels for f in lab.facts()})
    views = torch.cat([vlm.view_latents(pixels[i : i + batch].float()).mean(1) for i in range(0, len(pixels), batch)])
    text = pooled_phrase_latents(vlm, phrases)
    best = (F.normalize(views.float(), dim=-1) @ F.normalize(text.float(), dim=-1).T).argmax(1)
    hit = sum(phrases[int(j)] in lab.facts() for j, lab in zip(best, labels, strict=True))
    chance = float(np.mean([len(set(lab.facts())) / len(phrases) for lab in labels]))
    return {"fact_top1": 100 * hit / max(len(labels), 1), "chance": 100 * chance}


def _reasoning_texts(world: Path) -> list[tuple[str, str]]:
    """(stage-1 prompt with empty image slots, thought) of every NavGPT-Instruct record of the pre-training world."""
    from pipeline.r2r.navgpt_instruct import read_stage1_records

    recs = [
        r
        for name in ("NavGPT_train.json", "NavGPT_val.json")
        for r in read_stage1_records(world / "annotations" / name)
    ]
    return [
        (prompts.stage1_prompt(r.instruction, r.rel_headings_rad(), placeholder="", n_query=1), r.thought) for r in recs
    ]


def describe(vlm, pixels: torch.Tensor, batch: int = 64) -> list[str]:
    """Greedy descriptions of views (task 0), as the frozen model produces them."""
    out = []
    slot = prompts.view_prompt(vlm.num_query_tokens)
    for i in range(0, len(pixels), batch):
        px = pixels[i : i + batch].float()
        toks = vlm.image_tokens(px, prompts.VIEW_QUERY)
        out += vlm.generate_many([slot] * len(px), toks, num_beams=1, repetition_penalty=1.0, max_new_tokens=40)
    return out


def pretrain_tiny(
    cfg: PretrainConfig, out_dir: str | Path, eval_dir: str | Path | None = None, base: str = "tiny-random", echo=print
) -> dict:
    """Pre-train `base` on a separate demo world (`cfg.world_seed`); score captions of `eval_dir`'s
    `cfg.eval_split` views before and after; write the frozen result to `out_dir` (a backbone dir). `out_dir` must
    be new, empty or an earlier output, apart from `eval_dir` (`check_out_dir`), else InputError up front."""
    import tempfile

    from pipeline.demo import generate_world
    from pipeline.vlm.backbone import FrozenVLM
    from pipeline.vlm.backbone_dir import PRETRAIN_FILE, check_out_dir

    out_dir = Path(out_dir)
    check_out_dir(out_dir, PRETRAIN_FILE, [eval_dir])
    if eval_dir is not None and not (Path(eval_dir) / "world").is_dir():
        raise InputError(Path(eval_dir) / "world", "not a demo world (captions are scored on demo-world views)")
    t0 = time.perf_counter()
    vlm = FrozenVLM.from_preset(base)
    rng = np.random.default_rng(cfg.seed)
    with tempfile.TemporaryDirectory(prefix="navgpt2-pretrain-world-") as tmp:
        world = Path(tmp) / "world"
        generate_world(world, seed=cfg.world_seed, size=cfg.world_size)
        labeller = DemoLabeller(world)
        labels = [
            lab
            for scan in labeller.data.scans()
            for vp in labeller.data.graph(scan).viewpoints
            for lab in labeller.view_labels(scan, vp)
        ]
        if cfg.max_views:
            labels = [
                labels[i] for i in sorted(rng.choice(len(labels), size=min(cfg.max_views, len(labels)), replace=False))
            ]
        thoughts = _reasoning_texts(world) if cfg.text_batch_size else []
        pixels = render_views(labeller, labels, vlm)
    held, held_px = [], None
    if eval_dir is not None:
        held_lab = DemoLabeller(eval_dir)
        held = held_lab.split_labels(cfg.eval_split)
        held = [held[i] for i in sorted(rng.choice(len(held), size=min(cfg.eval_views, len(held)), replace=False))]
        held_px = render_views(held_lab, held, vlm)
    t_data = time.perf_counter() - t0
    echo(
        f"{len(labels)} views and {len(thoughts)} reasoning texts of the world of seed {cfg.world_seed}; "
        f"{len(held)} held-out views; prepared in {t_data:.0f} s"
    )
    before = {**caption_scores(describe(vlm, held_px), held), **fact_retrieval(vlm, held_px, held)} if held else None

    model = vlm.model
    torch.manual_seed(cfg.seed)
    model.train().requires_grad_(True)
    opt = torch.optim.AdamW(param_groups(model.named_parameters(), cfg.weight_decay), lr=cfg.lr, betas=(0.9, 0.999))
    t1, losses, align = time.perf_counter(), [], []
    for step in range(cfg.steps):
        for g in opt.param_groups:
            g["lr"] = warmup_cosine_lr(step, cfg.steps, cfg.lr, cfg.warmup_steps)
        idx = rng.integers(len(labels), size=cfg.batch_size)
        tasks = rng.integers(len(QUESTIONS), size=cfg.batch_size)
        qtext, prompt, target = zip(
            *(task_text(labels[i], int(t)) for i, t in zip(idx, tasks, strict=True)), strict=True
        )
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
            px = pixels[torch.as_tensor(idx)].float()
            feats = vlm.vit_forward(px) if cfg.align_weight else None  # one ViT pass for both Q-former texts
            toks = vlm.encode_images(px, list(qtext), vit_features=feats)  # given features win over pixels
            loss = vlm.lm_loss(prompt, toks, target)
            if feats is not None:
                view_toks = vlm.encode_images(None, prompts.VIEW_QUERY, vit_features=feats)
                a = alignment_loss(vlm, view_toks, [labels[i] for i in idx], rng, cfg.align_temperature)
                loss = loss + cfg.align_weight * a
                align.append(a.item())
            if thoughts:
                pick = rng.integers(len(thoughts), size=cfg.text_batch_size)
                loss = loss + vlm.lm_loss([thoughts[i][0] for i in pick], None, [thoughts[i][1] for i in pick])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        opt.step()
        losses.append(loss.item())
        if (step + 1) % 100 == 0 or step + 1 == cfg.steps:
            rate = (step + 1) * cfg.batch_size / (time.perf_counter() - t1)
            a_txt = f" (alignment {np.mean(align[-100:]):.3f})" if align else ""
            echo(f"step {step + 1}/{cfg.steps}  loss {np.mean(losses[-100:]):.3f}{a_txt}  {rate:.0f} samples/s")
    t_train = time.perf_counter() - t1
    model.eval().requires_grad_(False)
    tail = max(1, min(100, cfg.steps // 4))  # steps the final losses average over
    after = {**caption_scores(describe(vlm, held_px), held), **fact_retrieval(vlm, held_px, held)} if held else None
    summary = {
        "recipe": asdict(cfg),
        "base": base,
        "data": {
            "world": f"demo world, seed {cfg.world_seed}, size {cfg.world_size}",
            "train_views": len(labels),
            "reasoning_texts": len(thoughts),
            "held_out": f"{len(held)} views of {eval_dir} {cfg.eval_split}",
        },
        "first_loss": losses[0],
        "first_alignment_loss": align[0] if align else None,
        "final_alignment_loss": float(np.mean(align[-tail:])) if align else None,
        "final_loss": float(np.mean(losses[-tail:])),
        "held_out_before": before,
        "held_out_after": after,
        "seconds": {"render": round(t_data, 1), "train": round(t_train, 1)},
        "threads": torch.get_num_threads(),
        "command": recreate_command(cfg, out_dir, eval_dir),
    }
    vlm.save(out_dir, extra={"pretrain": summary})
    echo(json.dumps({"held_out_before": before, "held_out_after": after}))
    return summary
