"""Greedy evaluation of a policy over a split: R2R leaderboard trajectories, scored by `pipeline.r2r.scoring`.

The metrics come from `score_trajectories`, the same code as `navgpt2 evaluate --predictions`, so a
checkpoint's numbers and those of its written predictions file always agree.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import torch

from pipeline.common.device import require_device
from pipeline.common.errors import InputError
from pipeline.common.jsonio import atomic_write_json, check_output_file
from pipeline.r2r.annotations import Episode, has_ground_truth
from pipeline.r2r.datadir import DataDir
from pipeline.r2r.predictions import flatten_trajectory
from pipeline.r2r.scoring import Report, format_table, score_trajectories
from pipeline.store.latents import LatentStore
from policy.checkpoint import CheckpointMeta, load_policy
from policy.env import NavEnv
from policy.rollout import MAX_STEPS, rollout
from policy.variants import Policy
from policy.view_cache import ViewEmbeddingCache


@torch.no_grad()
def predict(
    model: Policy,
    env: NavEnv,
    episodes: list[Episode],
    *,
    batch_size: int = 16,
    bf16: bool | None = None,
    max_steps: int = MAX_STEPS,
) -> list[dict]:
    """Leaderboard-format trajectories of greedy rollouts, `batch_size` episodes stepping together (`bf16` None =
    where bf16 is native, `pipeline.common.precision`), in the order of `episodes`.

    Batches are formed scan by scan (a stable sort; R2R files interleave scans), so a batch reads the store
    chunks of one or two scans and the store's LRU cache holds a split's working set of any size. A greedy
    rollout of an episode does not depend on its batch-mates (padding is masked; tests check it). The views'
    token merge is computed once per view for the whole call (`policy.view_cache.ViewEmbeddingCache`).
    """
    was_training = model.training
    model.eval()
    order = sorted(range(len(episodes)), key=lambda i: episodes[i].scan)
    out: list[dict | None] = [None] * len(episodes)
    view_cache = ViewEmbeddingCache()  # the weights are fixed for this call
    for k in range(0, len(order), batch_size):
        idx = order[k : k + batch_size]
        batch = [episodes[i] for i in idx]
        res = rollout(model, env, batch, "argmax", max_steps=max_steps, bf16=bf16, view_cache=view_cache)
        for i, traj in zip(idx, res.trajectories(), strict=True):
            out[i] = traj
    model.train(was_training)
    return out  # type: ignore[return-value]


def score_predictions(split: str, predictions: list[dict], episodes: list[Episode], data: DataDir) -> Report:
    trajectories = {
        p["instr_id"]: flatten_trajectory(p["trajectory"], Path("<rollout>"), p["instr_id"]) for p in predictions
    }
    return score_trajectories(split, trajectories, episodes, data)


class JointOptions(NamedTuple):
    """What a rollout reads: `latents` None = as the checkpoint was trained, "decoupled" (the store) or "joint"
    (`policy.joint`, from the store's image source `images` and its frozen VLM, found in `backbone_path`)."""

    latents: str | None = None
    images: str = "demo"
    backbone_path: Path | None = None


class OpenedCheckpoint(NamedTuple):
    model: Policy  # in eval mode, on the device asked for
    meta: CheckpointMeta
    data: DataDir
    episodes: list[Episode]
    env: NavEnv


def open_checkpoint(
    checkpoint: str | Path,
    store: str | Path,
    data_dir: str | Path,
    split: str,
    blind: bool | None = None,
    limit: int = 0,
    joint: JointOptions | None = None,
    device: str = "cpu",
) -> OpenedCheckpoint:
    """A checkpoint with the store it must fit and the split's episodes, ready for greedy rollouts on `device`;
    every bad input is an InputError. `blind` None = as trained; `limit` > 0 keeps the first `limit` episodes;
    `joint` None = the latents it was trained on, read from the store's image source `demo`."""
    dev = require_device(device, "--device")
    latents = LatentStore(store)
    latents.require_split(split)
    model, meta = load_policy(checkpoint, latents)
    data = DataDir(data_dir)
    episodes = data.episodes(split)[: limit or None]
    joint = joint or JointOptions()
    encoder = None
    if (joint.latents or meta.train.latents) == "joint":
        from policy.joint import JointEncoder

        encoder = JointEncoder.open(latents, data_dir, joint.images, joint.backbone_path)
    env = NavEnv(data, latents, blind=meta.train.blind if blind is None else blind, joint=encoder)
    return OpenedCheckpoint(model.to(dev).eval(), meta, data, episodes, env)


def evaluate_checkpoint(
    checkpoint: str | Path,
    store: str | Path,
    data_dir: str | Path,
    split: str,
    blind: bool | None = None,
    out_dir: str | Path | None = None,
    batch_size: int = 16,
    limit: int = 0,
    joint: JointOptions | None = None,
    stats: dict | None = None,
    device: str = "cpu",
) -> Report | None:
    """Greedy rollouts of a checkpoint over `split`; writes `{split}_predictions.json` and `{split}_metrics.json`
    into `out_dir` when given. `blind` None = as trained (`TrainConfig.blind`). `limit` > 0 keeps the first
    `limit` episodes. A split without ground truth (R2R test) gets predictions only: the report is None. `stats`,
    when given, receives the frozen VLM's seconds and decisions where the latents are joint. `device`: where the
    policy runs ("cpu" | "cuda")."""
    opened = open_checkpoint(checkpoint, store, data_dir, split, blind, limit, joint, device)
    model, meta, data, episodes, env = opened
    train = meta.train
    preds = predict(model, env, episodes, batch_size=batch_size, bf16=train.bf16, max_steps=train.max_steps)
    report = score_predictions(split, preds, episodes, data) if has_ground_truth(episodes) else None
    if stats is not None and env.joint is not None:
        stats.update(vlm_seconds=env.joint.seconds, vlm_decisions=env.joint.decisions)
    if out_dir is not None:
        out = Path(out_dir)
        atomic_write_json(out / f"{split}_predictions.json", preds, indent=None)
        if report is not None:
            atomic_write_json(out / f"{split}_metrics.json", report.to_json())
    return report


def evaluate_checkpoint_job(
    checkpoint,
    store,
    data_dir,
    split: str,
    blind: bool | None = None,
    output=None,
    joint: JointOptions | None = None,
    device: str = "cpu",
) -> str:
    """`navgpt2 evaluate --checkpoint`: predictions and metrics beside `output` (else beside the checkpoint),
    the metrics JSON also at `output` when given; an `output` that is the checkpoint or lies in the store or the
    data dir's inputs is refused before the rollout (`check_output_file`), and so is an `output` for a split
    without ground truth (nothing to score: its predictions go beside the checkpoint); returns what it prints."""
    out_dir = Path(output).parent if output else Path(checkpoint).parent
    data = DataDir(data_dir)
    if output is not None and data.annotation_path(split).exists() and not has_ground_truth(data.episodes(split)):
        raise InputError(output, f"split {split!r} has no ground truth, so no metrics to write; leave out --output")
    require_device(device, "--device")  # before any output is checked or written
    dirs = [store, Path(data_dir) / "connectivity", Path(data_dir) / "annotations"]
    if output is not None:
        check_output_file(output, [checkpoint], dirs)
    for name in (f"{split}_predictions.json", f"{split}_metrics.json"):  # beside the checkpoint too
        check_output_file(out_dir / name, [checkpoint], dirs)
    stats: dict = {}
    report = evaluate_checkpoint(
        checkpoint, store, data_dir, split, blind=blind, out_dir=out_dir, joint=joint, stats=stats, device=device
    )
    head = f"predictions -> {out_dir / f'{split}_predictions.json'}"
    if stats.get("vlm_decisions"):
        from policy.joint import cost_line

        head += "\n" + cost_line(stats["vlm_seconds"], stats["vlm_decisions"])
    if report is None:
        return f"{head}\nsplit {split} has no ground truth: predictions written, not scored"
    if output is not None:
        atomic_write_json(output, report.to_json())
    return f"{head}\n{format_table(report)}"
