"""navgpt2 command line: parse options, build a config, call one function, print the result.

Heavy modules (torch, transformers) are imported inside the commands so that `--help` and the data commands
start fast. Every bad input surfaces as one line on stderr and exit code 2.
"""

from __future__ import annotations

import functools
import logging
import sys
from pathlib import Path
from typing import Annotated

import typer

from pipeline.common.errors import InputError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False)
DEMO_DIR = Path("demo")
STORE = Path("runs/demo/latents.zarr")
RUN = Path("runs/demo/policy")
DEMO_PRESET = Path(__file__).resolve().parent / "manifests" / "train_demo.json"
TUNE_PRESET = Path(__file__).resolve().parent / "manifests" / "tune_demo.json"

DataDirOpt = Annotated[Path, typer.Option("--data-dir", help="R2R-layout data dir (connectivity/, annotations/)")]
StoreOpt = Annotated[Path, typer.Option(help="zarr latent store")]


def _cli(fn):
    """Turn InputError, and OS errors such as an unwritable directory or a full disk, into one line
    `error: <file>: <what>` on stderr with exit code 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
        try:
            return fn(*args, **kwargs)
        except InputError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
        except OSError as e:  # PermissionError, ENOSPC, ...: the writes before it were atomic, nothing is half-written
            where = e.filename or "output"
            typer.echo(f"error: {where}: {e.strerror or e}", err=True)
            raise typer.Exit(2) from None

    return wrapper


def _check_size(size: str) -> None:
    from pipeline.demo.world import SIZES

    if size not in SIZES:
        raise InputError("--size", f"expected one of {', '.join(SIZES)}, got {size!r}")


@app.command("demo-world")
@_cli
def demo_world(
    out: Annotated[Path, typer.Option(help="data dir to write")] = DEMO_DIR,
    seed: Annotated[int, typer.Option(help="world seed (same seed -> byte-identical files)")] = 0,
    size: Annotated[str, typer.Option(help="default | tiny | large (4x the training houses)")] = "default",
    preview: Annotated[Path | None, typer.Option(help="also write floor-plan and view PNGs here")] = None,
    aug_paths: Annotated[
        int, typer.Option(help="also write annotations/R2R_aug.json: this many extra paths per training house")
    ] = 0,
) -> None:
    """Generate the embedded demo world: houses, viewpoints, R2R episodes, stage-1 reasoning data."""
    from pipeline.demo import generate_world
    from pipeline.demo.augment import write_augmentation
    from pipeline.demo.preview import write_previews

    _check_size(size)
    if aug_paths < 0:  # before the world is written or printed
        raise InputError("--aug-paths", f"expected a positive number of paths per house, got {aug_paths}")
    typer.echo(str(generate_world(out, seed=seed, size=size)))
    if aug_paths:
        aug, n_paths = write_augmentation(out, aug_paths)
        typer.echo(f"augmentation: {n_paths} paths -> {aug}")
    if preview is not None:
        typer.echo(f"{len(write_previews(out, preview))} previews -> {preview}")


@app.command()
@_cli
def candidates(
    scan: Annotated[str, typer.Option(help="scan id")],
    output: Annotated[Path, typer.Option(help="JSON file to write")],
    data_dir: DataDirOpt = DEMO_DIR,
) -> None:
    """Write every included viewpoint's navigable candidates (MatterSim + DUET order) as JSON."""
    from pipeline.r2r.candidates import scan_candidates
    from pipeline.r2r.datadir import DataDir
    from pipeline.common.jsonio import atomic_write_json

    data = DataDir(data_dir)
    if not data.has_scan(scan):
        raise InputError(data.connectivity_path(scan), f"unknown scan {scan!r}")
    cands = scan_candidates(data.graph(scan))
    rows = {
        vp: [
            {
                "viewpoint": c.viewpoint,
                "view_index": c.view_index,
                "heading": c.heading_rad,
                "elevation": c.elevation_rad,
                "distance": c.distance_m,
            }
            for c in cs
        ]
        for vp, cs in cands.items()
    }
    atomic_write_json(output, rows)
    typer.echo(f"{scan}: {len(cands)} viewpoints, {sum(map(len, cands.values()))} candidates -> {output}")


@app.command()
@_cli
def extract(
    split: Annotated[str, typer.Option(help="annotation split to extract (accumulates into --store)")],
    data_dir: DataDirOpt = DEMO_DIR,
    store: StoreOpt = STORE,
    backbone: Annotated[
        str, typer.Option(help="preset in manifests/backbones.json, or a backbone dir (e.g. from tune-qformer)")
    ] = "tiny",
    backbone_path: Annotated[Path | None, typer.Option(help="local HF dir of the backbone (else HF cache)")] = None,
    images: Annotated[str, typer.Option(help="'demo', a view-image dir, or ViT features .h5/.lmdb")] = "demo",
    workers: Annotated[int, typer.Option(help="dask LocalCluster workers (0: this process)")] = 0,
    scheduler: Annotated[str | None, typer.Option(help="address of an existing dask scheduler")] = None,
    device: Annotated[str, typer.Option(help="cpu | cuda")] = "cpu",
    dtype: Annotated[
        str, typer.Option(help="compute dtype: auto (bf16 where native: AMX-BF16, CUDA) | bf16 | fp32")
    ] = "auto",
    batch_size: Annotated[int, typer.Option(help="views or instructions per forward")] = 64,
) -> None:
    """Run the frozen VLM once over the split's candidate views and instructions; cache the latents in zarr."""
    from pipeline.store.extract import ExtractConfig, run_extract

    cfg = ExtractConfig(split=split, data_dir=data_dir, store=store, backbone=backbone, backbone_path=backbone_path,
                        images=images, workers=workers, scheduler=scheduler, device=device, dtype=dtype,
                        batch_size=batch_size)  # fmt: skip
    typer.echo(run_extract(cfg).paragraph())


@app.command("train-policy")
@_cli
def train_policy(
    store: StoreOpt = STORE,
    data_dir: DataDirOpt = DEMO_DIR,
    out: Annotated[Path, typer.Option(help="run directory (checkpoints, metrics.jsonl, learning curve)")] = RUN,
    preset: Annotated[
        Path, typer.Option(help="TrainConfig JSON (manifests/train_official.json: the paper's)")
    ] = DEMO_PRESET,
    iterations: Annotated[int | None, typer.Option(help="override: optimizer iterations")] = None,
    batch_size: Annotated[int | None, typer.Option(help="override: episodes per rollout")] = None,
    lr: Annotated[float | None, typer.Option(help="override: AdamW learning rate")] = None,
    lr_schedule: Annotated[
        str | None, typer.Option(help="override: constant (official) | cosine (decay to --lr-final)")
    ] = None,
    lr_decay_start: Annotated[int | None, typer.Option(help="override: iteration the cosine decay starts at")] = None,
    lr_final: Annotated[
        float | None, typer.Option(help="override: learning rate at the last iteration (cosine)")
    ] = None,
    eval_every: Annotated[int | None, typer.Option(help="override: iterations between evaluations")] = None,
    mode: Annotated[str | None, typer.Option(help="override: bc+dagger | bc")] = None,
    bc_warmup: Annotated[int | None, typer.Option(help="override: first iterations with BC only")] = None,
    sap_warmup: Annotated[
        int | None, typer.Option(help="override: first iterations of geometry-masked SAP pre-training")
    ] = None,
    geometry_dropout: Annotated[
        float | None, typer.Option(help="override: probability an episode's loss sees no location features")
    ] = None,
    geometry_ensemble: Annotated[
        bool, typer.Option(help="evaluate by the mean log-probability with and without location features")
    ] = False,
    bc_weight: Annotated[
        float | None, typer.Option(help="override: lambda of lambda * L_BC + L_DAgger (official 0.2)")
    ] = None,
    dagger_feedback: Annotated[
        str | None, typer.Option(help="override: sample | expl_sample (DUET: greedy + random, ends on STOP)")
    ] = None,
    expert_mix: Annotated[
        float | None,
        typer.Option(help="override: DAgger's beta, the chance a DAgger decision takes the expert's action"),
    ] = None,
    expert_cost: Annotated[
        str | None,
        typer.Option(help="override: full | walked (DAgger labels: d(cur, v) on the full graph, DUET, or as walked)"),
    ] = None,
    ablation: Annotated[str | None, typer.Option(help="override: full | no-policy (paper Tab. 5)")] = None,
    dynamic_fusion: Annotated[
        bool, typer.Option(help="add DUET's local branch + dynamic fusion (the official XL run's fusion)")
    ] = False,
    match_bins: Annotated[
        int | None,
        typer.Option(help="override: view-text match features over N instruction bins (0: off, as the paper)"),
    ] = None,
    match_only: Annotated[
        bool, typer.Option(help="the views enter through the match features alone (needs --match-bins)")
    ] = False,
    match_window: Annotated[
        int | None, typer.Option(help="override: match views to means of N instruction tokens (needs --match-bins)")
    ] = None,
    official_loss: Annotated[bool, typer.Option(help="only L_DAgger, as the official code")] = False,
    blind: Annotated[bool, typer.Option(help="zero every view latent (vision-free control)")] = False,
    aug: Annotated[Path | None, typer.Option(help="augmentation file (PREVALENT format), mixed 1:1")] = None,
    train_fraction: Annotated[float | None, typer.Option(help="override: fraction of train episodes kept")] = None,
    seed: Annotated[int | None, typer.Option(help="override: seed")] = None,
    init_from: Annotated[
        Path | None, typer.Option(help="start from this checkpoint's weights (e.g. BC+DAgger after BC)")
    ] = None,
    resume: Annotated[bool, typer.Option(help="continue the run in --out from its last checkpoint")] = False,
) -> None:
    """Train the GASA graph policy with BC + DAgger on the cached latents."""
    from policy.train import train_policy as run
    from policy.config import TrainConfig

    cfg = TrainConfig.from_json(preset, iterations=iterations, batch_size=batch_size, lr=lr, eval_every=eval_every,
                                lr_schedule=lr_schedule, lr_decay_start=lr_decay_start, lr_final=lr_final,
                                mode=mode, bc_warmup=bc_warmup, sap_warmup=sap_warmup, geometry_dropout=geometry_dropout, geometry_ensemble=geometry_ensemble or None, bc_weight=bc_weight, dagger_feedback=dagger_feedback, expert_mix=expert_mix, official_loss=official_loss or None, blind=blind or None,
                                aug_path=str(aug) if aug else None, init_from=str(init_from) if init_from else None,
                                train_fraction=train_fraction, seed=seed, expert_cost=expert_cost,
                                policy={k: v for k, v in (("ablation", ablation), ("dynamic_fusion", dynamic_fusion or None),
                                                          ("match_bins", match_bins), ("match_only", match_only or None),
                                                          ("match_window", match_window))
                                        if v is not None} or None)  # fmt: skip
    typer.echo(run(cfg, store, data_dir, out, resume=resume).table())


@app.command()
@_cli
def evaluate(
    split: Annotated[str, typer.Option(help="split to score")] = "val_unseen",
    data_dir: DataDirOpt = DEMO_DIR,
    predictions: Annotated[
        Path | None, typer.Option(help="predictions JSON (R2R leaderboard format or variants)")
    ] = None,
    checkpoint: Annotated[Path | None, typer.Option(help="policy checkpoint: roll it out greedily")] = None,
    store: StoreOpt = STORE,
    blind: Annotated[
        bool | None, typer.Option("--blind/--no-blind", help="zero view latents (default: as trained)")
    ] = None,
    geometry_ensemble: Annotated[
        bool | None,
        typer.Option(
            "--geometry-ensemble/--no-geometry-ensemble",
            help="act on the mean log-probability with and without location features (default: as trained)",
        ),
    ] = None,
    output: Annotated[
        Path | None, typer.Option(help="metrics JSON to write (with --checkpoint: predictions beside it)")
    ] = None,
    allow_partial: Annotated[bool, typer.Option(help="score the episodes present, report the missing")] = False,
) -> None:
    """Score a predictions file, or roll out a trained policy (--checkpoint), on a split."""
    from pipeline.r2r.datadir import DataDir
    from pipeline.common.jsonio import atomic_write_json
    from pipeline.r2r.scoring import format_table, score_trajectories

    if (predictions is None) == (checkpoint is None):
        raise InputError("--predictions/--checkpoint", "give exactly one of a predictions file or a checkpoint")
    if geometry_ensemble is not None and checkpoint is None:
        raise InputError("--geometry-ensemble", "needs --checkpoint (it is a way to roll a policy out)")
    missing: list[str] = []
    if checkpoint is not None:
        from policy.predict import evaluate_checkpoint

        out_dir = output.parent if output else checkpoint.parent
        report = evaluate_checkpoint(checkpoint, store, data_dir, split, blind=blind, out_dir=out_dir,
                                     geometry_ensemble=geometry_ensemble)  # fmt: skip
        typer.echo(f"predictions -> {out_dir / f'{split}_predictions.json'}")
    else:
        from pipeline.r2r.predictions import read_predictions

        data = DataDir(data_dir)
        episodes = data.episodes(split)
        trajs, missing = read_predictions(predictions, episodes, data.graph, allow_partial=allow_partial)
        report = score_trajectories(split, trajs, episodes, data, missing)
    if output is not None:
        atomic_write_json(output, report.to_json())
    typer.echo(format_table(report))
    if missing:
        typer.echo(f"{len(missing)} episodes had no prediction and were not scored")


@app.command()
@_cli
def reason(
    episode: Annotated[list[str] | None, typer.Option(help="instr_id to explain (repeatable)")] = None,
    split: Annotated[str | None, typer.Option(help="or: every episode of a split (see --limit)")] = None,
    limit: Annotated[int, typer.Option(help="with --split: the first N episodes (0 = all)")] = 0,
    checkpoint: Annotated[Path, typer.Option(help="policy checkpoint")] = RUN / "best.safetensors",
    store: StoreOpt = STORE,
    data_dir: DataDirOpt = DEMO_DIR,
    backbone: Annotated[str | None, typer.Option(help="VLM preset or backbone dir (default: the store's)")] = None,
    backbone_path: Annotated[Path | None, typer.Option(help="local HF dir of the backbone")] = None,
    images: Annotated[str, typer.Option(help="'demo', a view-image dir, or ViT features .h5/.lmdb")] = "demo",
    num_beams: Annotated[int, typer.Option(help="beam width (official 5)")] = 5,
    repetition_penalty: Annotated[float, typer.Option(help="official 1.5")] = 1.5,
    max_new_tokens: Annotated[int, typer.Option(help="official 256")] = 256,
    length_penalty: Annotated[float, typer.Option(help="official 1.0")] = 1.0,
    out: Annotated[Path | None, typer.Option(help="write reasoning.jsonl, map PNGs and HTML pages here")] = None,
) -> None:
    """Explain each step of the policy's rollout with the frozen LLM (the paper's joint prompt); report how often
    the reasoning agrees with the action."""
    from policy.reason import ReasonConfig, run_reason

    if limit < 0:
        raise InputError("--limit", f"expected >= 0, got {limit}")
    cfg = ReasonConfig(checkpoint, store, data_dir, backbone, backbone_path, images, num_beams, repetition_penalty,
                       max_new_tokens, length_penalty, out)  # fmt: skip
    typer.echo(run_reason(cfg, instr_ids=episode, split=split, limit=limit, echo=typer.echo).summary())


@app.command("pretrain-tiny")
@_cli
def pretrain_tiny(
    out: Annotated[Path, typer.Option(help="backbone dir to write (the shipped one: pipeline/weights/tiny)")] = Path(
        "pipeline/weights/tiny"
    ),
    eval_data_dir: Annotated[
        Path | None, typer.Option(help="demo world whose val_unseen views score the captions (e.g. demo)")
    ] = None,
    steps: Annotated[int, typer.Option(help="optimizer steps")] = 600,
    world_seed: Annotated[int, typer.Option(help="seed of the separate demo world learnt from")] = 1000,
    seed: Annotated[int, typer.Option(help="sample order seed")] = 0,
    align_weight: Annotated[
        float, typer.Option(help="weight of the view-phrase alignment loss (0: the shipped recipe)")
    ] = 0.0,
) -> None:
    """Pre-train the tiny InstructBLIP (all of it) on a separate demo world: the demo's stand-in for the public
    checkpoint, shipped as the `tiny` preset."""
    from pipeline.tuning.tiny_pretrain import PretrainConfig, pretrain_tiny

    if steps < 1:
        raise InputError("--steps", f"expected >= 1, got {steps}")
    if not align_weight >= 0:  # also refuses nan
        raise InputError("--align-weight", f"expected >= 0, got {align_weight}")
    cfg = PretrainConfig(steps=steps, seed=seed, world_seed=world_seed, align_weight=align_weight)
    pretrain_tiny(cfg, out, eval_data_dir, echo=typer.echo)


@app.command("tune-qformer")
@_cli
def tune_qformer(
    out: Annotated[Path, typer.Option(help="stage-1 backbone dir to write")],
    data_dir: DataDirOpt = DEMO_DIR,
    backbone: Annotated[str, typer.Option(help="base backbone: preset or dir")] = "tiny",
    backbone_path: Annotated[Path | None, typer.Option(help="local HF dir of the base backbone")] = None,
    images: Annotated[str, typer.Option(help="'demo', a view-image dir, or ViT features .h5/.lmdb")] = "demo",
    preset: Annotated[
        Path, typer.Option(help="Stage1Config JSON (manifests/tune_official.json: the paper's)")
    ] = TUNE_PRESET,
    epochs: Annotated[int | None, typer.Option(help="override: epochs")] = None,
    lr: Annotated[float | None, typer.Option(help="override: peak learning rate")] = None,
    batch_size: Annotated[int | None, typer.Option(help="override: effective batch")] = None,
    val_limit: Annotated[int | None, typer.Option(help="override: validation records (0 = all)")] = None,
    seed: Annotated[int | None, typer.Option(help="override: seed")] = None,
) -> None:
    """Stage 1: tune the Q-former (ViT and LLM frozen) with the LLM's loss on NavGPT-Instruct reasoning; write a
    backbone dir that extract/reason accept as --backbone."""
    from pipeline.tuning.stage1 import Stage1Config, tune_qformer

    cfg = Stage1Config.from_json(preset, epochs=epochs, lr=lr, batch_size=batch_size, val_limit=val_limit, seed=seed)
    if batch_size is not None and batch_size < cfg.micro_batch:
        cfg = Stage1Config.from_json(preset, epochs=epochs, lr=lr, batch_size=batch_size, micro_batch=batch_size,
                                     val_limit=val_limit, seed=seed)  # fmt: skip
    tune_qformer(cfg, data_dir, backbone, out, images=images, backbone_path=backbone_path, echo=typer.echo)


@app.command()
@_cli
def demo(
    world: Annotated[Path, typer.Option(help="demo world dir")] = DEMO_DIR,
    run: Annotated[Path, typer.Option(help="store and policy run dir")] = RUN.parent,
    seed: Annotated[int, typer.Option(help="world and training seed")] = 0,
    size: Annotated[str, typer.Option(help="default | tiny | large")] = "default",
    workers: Annotated[int, typer.Option(help="extraction dask workers (0: this process)")] = 0,
    iterations: Annotated[int | None, typer.Option(help="override the demo preset's iterations")] = None,
) -> None:
    """The main job: demo world -> extract latents -> train the policy -> evaluate on val_unseen (resumable)."""
    from policy.demo import DemoConfig, run_demo

    _check_size(size)
    typer.echo(run_demo(DemoConfig(world, run, seed, size, workers, iterations=iterations), echo=typer.echo))


if __name__ == "__main__":
    app()
