"""Stage 1 of NavGPT-2 (paper Sec. 3.3): visual instruction tuning of the Q-former on navigational reasoning.

With the ViT and the LLM frozen, the query tokens, the Q-former (its text embeddings included), `ln_vision`
(HF: `vision_model.post_layernorm`) and the projection learn, with the frozen LLM's own language-modelling loss,
to make the LLM write the step-wise reasoning `llm_thought` of NavGPT-Instruct records. Input per record: the
stage-1 prompt (the navigation prompt without `[INST]` markers or blank lines, official
`r2r_navgpt_ft_*.yaml`) with the candidate views' Q-former outputs spliced in; the Q-former's text is the
instruction (official `BlipPromptProcessor`).

Official hyper-parameters are the defaults (`manifests/tune_official.json`): AdamW (0.9, 0.999), weight decay 0.05
on weights, lr 1e-5 warmed up linearly from 1e-8 over 1,000 steps then cosine to 0, batch 8, 20 epochs, best
epoch by validation BLEU-4 (sacrebleu). We add a grounding score to the choice when the data dir is a demo world
(its labels say what each candidate leads to). The output is a directory with a reference to the base backbone,
the tuned tensors and a manifest: `extract --backbone DIR` and `reason --backbone DIR` load it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pipeline.common.errors import InputError, check_bool, check_int, check_number
from pipeline.common.precision import bf16_is_fast
from pipeline.r2r.datadir import DataDir
from pipeline.r2r.navgpt_instruct import Stage1Record, read_stage1_records
from pipeline.tuning.optim import param_groups, warmup_cosine_lr
from pipeline.vlm import prompts

log = logging.getLogger(__name__)
TRAIN_FILES = ("NavGPT_train_v1.json", "NavGPT_train.json")  # released name first, then the demo world's
VAL_FILES = ("NavGPT_val_v1.json", "NavGPT_val.json")
WHERE = "tune config"  # what an InputError names; `pipeline.common.config.load` names the file or --set


@dataclass(frozen=True)
class Stage1Config:
    epochs: int = 20  # official
    lr: float = 1e-5  # official init_lr
    warmup_steps: int = 1_000  # official
    warmup_start_lr: float = 1e-8  # official warmup_lr
    weight_decay: float = 0.05  # official
    batch_size: int = 8  # official (effective: micro_batch x accumulation)
    micro_batch: int = 8  # records per forward pass; batch_size must be a multiple
    train_limit: int = 0  # records of the train file used (0 = all; by seed)
    val_limit: int = 0  # validation records generated per epoch (0 = all)
    val_beams: int = 1  # greedy validation decoding (official evaluates with its generation defaults)
    val_max_new_tokens: int = 256  # validation generation length (official generation default)
    val_repetition_penalty: float = 1.5  # official generation default; a 1k-token BPE (tiny) reads better at 1.0
    grounding_weight: float = 1.0  # selection score = BLEU-4 + weight * decision grounding (%), when available
    seed: int = 0  # seeds the train_limit sample and torch's RNG
    bf16: bool = field(default_factory=bf16_is_fast)  # autocast where bf16 is native (pipeline.common.precision)

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "micro_batch", "val_beams", "val_max_new_tokens"):
            check_int(getattr(self, name), WHERE, name, 1)
        for name in ("warmup_steps", "train_limit", "val_limit", "seed"):
            check_int(getattr(self, name), WHERE, name, 0)
        if self.batch_size % self.micro_batch:
            raise InputError(
                WHERE,
                f"batch_size {self.batch_size} is not a multiple of micro_batch {self.micro_batch}",
                field="batch_size",
            )
        check_number(self.lr, WHERE, "lr", "a positive number", low_open=True)
        for name in ("warmup_start_lr", "weight_decay", "grounding_weight", "val_repetition_penalty"):
            check_number(getattr(self, name), WHERE, name, "a non-negative number")
        check_bool(self.bf16, WHERE, "bf16")


def find_records_file(data_dir: Path, names: tuple[str, ...]) -> Path:
    for name in names:
        if (data_dir / "annotations" / name).is_file():
            return data_dir / "annotations" / name
    raise InputError(data_dir / "annotations" / names[-1], f"no NavGPT-Instruct file (looked for {', '.join(names)})")


class ViewFeatures:
    """Frozen ViT features (before `ln_vision`) of candidate views, computed once per view from the image source.
    Pixel sources (renders, image dirs) run the frozen ViT once and keep the result in memory (bf16); feature
    files are read as they are."""

    def __init__(self, vlm, source) -> None:
        self.vlm, self.source, self.cache = vlm, source, {}

    def get(self, scan: str, viewpoint: str, views: list[int]) -> torch.Tensor:
        want = sorted(set(views))
        missing = [v for v in want if (scan, viewpoint, v) not in self.cache]
        if missing:
            batch = self.source.load(scan, viewpoint, missing)
            if batch.vit_features is not None:
                feats = torch.as_tensor(np.asarray(batch.vit_features))
            else:
                feats = self.vlm.vit_features(self.vlm.preprocess(list(batch.pixels)))
            for v, f in zip(missing, feats, strict=True):
                self.cache[(scan, viewpoint, v)] = f.to(torch.bfloat16)
        return torch.stack([self.cache[(scan, viewpoint, v)] for v in views])


def record_inputs(rec: Stage1Record, feats: ViewFeatures, n_query: int) -> tuple[str, torch.Tensor]:
    """(stage-1 prompt, ViT features of its candidates in prompt order)."""
    prompt = prompts.stage1_prompt(rec.instruction, rec.rel_headings_rad(), n_query=n_query)
    return prompt, feats.get(rec.scan, rec.viewpoint, [v for _, v, _ in rec.candidates])


def batch_loss(vlm, recs: list[Stage1Record], feats: ViewFeatures) -> torch.Tensor:
    ps, fs, qtexts = [], [], []
    for rec in recs:
        p, f = record_inputs(rec, feats, vlm.num_query_tokens)
        ps.append(p)
        fs.append(f)
        qtexts += [rec.instruction] * len(f)
    tokens = vlm.encode_images(None, qtexts, vit_features=torch.cat(fs).float())
    return vlm.lm_loss(ps, tokens, [r.thought for r in recs])


def generate(
    vlm, recs: list[Stage1Record], feats: ViewFeatures, beams: int, max_new: int, penalty: float = 1.5, batch: int = 16
) -> list[str]:
    out = []
    for i in range(0, len(recs), batch):
        chunk = recs[i : i + batch]
        ps, fs, qtexts = [], [], []
        for rec in chunk:
            p, f = record_inputs(rec, feats, vlm.num_query_tokens)
            ps.append(p)
            fs.append(f)
            qtexts += [rec.instruction] * len(f)
        tokens = vlm.image_tokens(None, qtexts, vit_features=torch.cat(fs).float())
        out += vlm.generate_many(ps, tokens, num_beams=beams, repetition_penalty=penalty, max_new_tokens=max_new)
    return out


def bleu4(hyps: list[str], refs: list[str]) -> float:
    """Corpus BLEU-4 (sacrebleu, its default 13a tokenisation), 0..100."""
    import sacrebleu

    return float(sacrebleu.corpus_bleu(hyps, [refs]).score)


def record_targets(data: DataDir, recs: list[Stage1Record]) -> list[str | None]:
    """The next viewpoint of each record when its `sample_id` is `{path_id}_{step}` of a path in the data dir's
    annotations (the demo world's records), else None."""
    paths = {}
    for split in data.splits():
        for ep in data.episodes(split):
            paths.setdefault(ep.path_id, ep.path)
    out = []
    for rec in recs:
        pid, _, step = rec.sample_id.rpartition("_")
        path = paths.get(pid)
        ok = path is not None and step.isdigit() and int(step) + 1 < len(path) and path[int(step)] == rec.viewpoint
        out.append(path[int(step) + 1] if ok else None)
    return out


def grounding_scores(
    data_dir: Path, recs: list[Stage1Record], texts: list[str], targets: list[str | None]
) -> dict | None:
    """Decision / anywhere grounding (%) of texts against where each record's agent goes, on demo worlds."""
    if not (data_dir / "world").is_dir() or not any(t is not None for t in targets):
        return None
    from pipeline.demo.captions import DemoLabeller
    from pipeline.tuning.grounding import grounding

    lab = DemoLabeller(data_dir)
    hits = [
        grounding(text, lab.target_words(r.scan, r.viewpoint, t))
        for r, text, t in zip(recs, texts, targets, strict=True)
        if t
    ]
    return {
        "decision": 100 * float(np.mean([h.decision for h in hits])),
        "anywhere": 100 * float(np.mean([h.anywhere for h in hits])),
        "steps": len(hits),
    }


def _trainable(model) -> list[tuple[str, torch.nn.Parameter]]:
    from pipeline.vlm.backbone_dir import STAGE1_PREFIXES

    return [(n, p) for n, p in model.named_parameters() if n.startswith(STAGE1_PREFIXES)]


def _write_output(out_dir: Path, vlm, base_dir: Path, manifest: dict) -> None:
    """base reference + tuned tensors (+ a vision tower that the input stage-1 dir carried) + manifest."""
    from pipeline.store.provenance import POST_LN_EPS
    from pipeline.vlm.loading import write_stage1_dir

    tensors = dict(_trainable(vlm.model))
    tensors |= {n: p for n, p in vlm.model.named_parameters() if n in vlm.overlaid and n not in tensors}
    if vlm.post_layernorm_eps != vlm.model.config.vision_config.layer_norm_eps:  # an imported ln_vision's eps
        manifest = {**manifest, POST_LN_EPS: vlm.post_layernorm_eps}
    write_stage1_dir(out_dir, tensors, base_dir, manifest)


def tune_qformer(
    cfg: Stage1Config,
    data_dir: str | Path,
    backbone: str,
    out_dir: str | Path,
    images: str = "demo",
    backbone_path: str | Path | None = None,
    echo=print,
) -> dict:
    """Run stage 1; write the best epoch's backbone directory to `out_dir`; return the manifest. `out_dir` must be
    new, empty or an earlier stage-1 output, apart from the inputs (`check_out_dir`), else InputError up front."""
    from pipeline.store.provenance import STAGE1_FILE
    from pipeline.store.units import make_source
    from pipeline.vlm import backbone as vlm_mod
    from pipeline.vlm.backbone_dir import check_out_dir

    data_dir, out_dir = Path(data_dir), Path(out_dir)
    image_dir = Path(images) if images != "demo" else None
    check_out_dir(out_dir, STAGE1_FILE, [data_dir, backbone_path, image_dir])
    base_dir = vlm_mod.resolve_backbone(backbone, backbone_path)
    check_out_dir(out_dir, STAGE1_FILE, [base_dir])
    data = DataDir(data_dir)
    train = read_stage1_records(find_records_file(data_dir, TRAIN_FILES), data.has_scan)
    val = read_stage1_records(find_records_file(data_dir, VAL_FILES), data.has_scan)
    rng = np.random.default_rng(cfg.seed)
    if cfg.train_limit:
        train = [train[i] for i in sorted(rng.choice(len(train), min(cfg.train_limit, len(train)), replace=False))]
    if cfg.val_limit:
        val = val[: cfg.val_limit]
    vlm = vlm_mod.FrozenVLM.load(base_dir, name=backbone)
    if vlm.stage1_of is not None:  # tune on from a stage-1 dir (e.g. an imported one): the result is over its base
        base_dir = vlm.stage1_of
    feats = ViewFeatures(vlm, make_source(images, data_dir))
    targets = record_targets(data, val)
    t0 = time.perf_counter()

    def validate() -> dict:
        texts = generate(vlm, val, feats, cfg.val_beams, cfg.val_max_new_tokens, cfg.val_repetition_penalty)
        score = {"bleu4": bleu4(texts, [r.thought for r in val])}
        g = grounding_scores(data_dir, val, texts, targets)
        if g is not None:
            score["grounding"] = g
        score["select"] = score["bleu4"] + (cfg.grounding_weight * g["decision"] if g else 0.0)
        return score | {"example": texts[0]}

    history = [{"epoch": 0, **validate()}]
    echo(f"epoch 0 (base): BLEU-4 {history[0]['bleu4']:.2f}" + _g(history[0]))
    torch.manual_seed(cfg.seed)
    named = _trainable(vlm.model)
    for _, p in named:
        p.requires_grad_(True)
    opt = torch.optim.AdamW(param_groups(named, cfg.weight_decay), lr=cfg.lr, betas=(0.9, 0.999))
    accum = cfg.batch_size // cfg.micro_batch
    steps_per_epoch = len(train) // cfg.batch_size
    total = steps_per_epoch * cfg.epochs
    best, best_state, step = history[0], None, 0
    for epoch in range(1, cfg.epochs + 1):
        vlm.model.qformer.train()
        order = rng.permutation(len(train))
        losses = []
        for b in range(steps_per_epoch):
            for g in opt.param_groups:
                g["lr"] = warmup_cosine_lr(step, total, cfg.lr, cfg.warmup_steps, cfg.warmup_start_lr)
            opt.zero_grad(set_to_none=True)
            for a in range(accum):
                ix = order[b * cfg.batch_size + a * cfg.micro_batch : b * cfg.batch_size + (a + 1) * cfg.micro_batch]
                with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
                    loss = batch_loss(vlm, [train[i] for i in ix], feats) / accum
                loss.backward()
                losses.append(loss.item() * accum)
            opt.step()
            step += 1
        vlm.model.qformer.eval()
        score = {"epoch": epoch, "loss": float(np.mean(losses)), **validate()}
        history.append(score)
        echo(
            f"epoch {epoch}/{cfg.epochs}: loss {score['loss']:.3f}  BLEU-4 {score['bleu4']:.2f}"
            + _g(score)
            + f"  ({time.perf_counter() - t0:.0f} s)"
        )
        if score["select"] > best["select"] or best_state is None:
            best = score
            best_state = {n: p.detach().clone() for n, p in named}
    with torch.no_grad():
        for n, p in named:
            p.copy_(best_state[n])
    manifest = {
        "stage1": {
            "config": dataclasses.asdict(cfg),
            "data_dir": str(data_dir),
            "images": images,
            "train_records": len(train),
            "val_records": len(val),
            "best_epoch": best["epoch"],
            "history": [{k: v for k, v in h.items() if k != "example"} for h in history],
            "seconds": round(time.perf_counter() - t0, 1),
        },
        "base_name": backbone,
        "trained": sorted({n.split(".")[0] for n, _ in named}),
        "tensors_sha256": hashlib.sha256(
            b"".join(best_state[n].float().numpy().tobytes() for n, _ in named)
        ).hexdigest(),
    }
    _write_output(out_dir, vlm, base_dir, manifest)
    echo(f"best epoch {best['epoch']}: BLEU-4 {best['bleu4']:.2f}" + _g(best) + f"; wrote {out_dir}")
    return manifest


def _g(score: dict) -> str:
    g = score.get("grounding")
    return f"  grounding {g['decision']:.1f}% (anywhere {g['anywhere']:.1f}%)" if g else ""
