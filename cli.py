"""navgpt2 command line: parse options, build a config (a preset plus `--set field=value`, docs/training.md),
call one function, print the result. Heavy imports live inside the commands so that `--help` starts fast."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from pipeline.common.config import from_cli
from pipeline.common.errors import InputError, command_boundary
from pipeline.vlm.presets import DEFAULT_BACKBONE

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False)
DEMO_DIR, STORE, RUN = Path("demo"), Path("runs/demo/latents.zarr"), Path("runs/demo/policy")


def opt(help: str, *names: str):
    return typer.Option(*names, help=help)


DataDir = Annotated[Path, opt("R2R-layout data dir (connectivity/, annotations/)", "--data-dir")]
Store = Annotated[Path, opt("zarr latent store")]
Backbone = Annotated[str, opt("VLM preset (manifests/backbones.json) or a backbone dir (e.g. from tune-qformer)")]
BackbonePath = Annotated[Path | None, opt("local HF dir of the backbone (else the HF cache, offline)")]
Images = Annotated[str, opt("'demo', 'mp3d:DIR' (Matterport3D skyboxes), a view-image dir, or ViT features .h5/.lmdb")]
Preset = Annotated[str, opt("a manifests/<kind>_<name>.json name or a JSON path ('official': the paper's)")]
Sets = Annotated[list[str] | None, opt("override a config field, e.g. policy.match_bins=8 (docs/training.md)", "--set")]
Latents = Annotated[str | None, opt("'decoupled' (the store) or 'joint' (the paper's joint prompt, online)")]
JointImages = Annotated[str, opt("--latents joint: the store's image source (see extract --images)", "--images")]


def check_latents(value: str | None) -> str | None:
    from policy.config import LATENTS

    if value is not None and value not in LATENTS:
        raise InputError("--latents", f"expected one of {', '.join(LATENTS)}, got {value!r}")
    return value


def command(name: str | None = None):
    """A typer command whose bad input is one line on stderr and exit code 2 (`command_boundary`)."""
    return lambda fn: app.command(name)(command_boundary(fn))


@command("demo-world")
def demo_world(
    out: Annotated[Path, opt("data dir to write")] = DEMO_DIR,
    seed: Annotated[int, opt("world seed (same seed -> byte-identical files)")] = 0,
    size: Annotated[str, opt("default | tiny | large (4x the training houses)")] = "default",
    preview: Annotated[Path | None, opt("also write floor-plan and view PNGs here")] = None,
    aug_paths: Annotated[int, opt("also write annotations/R2R_aug.json: extra paths per training house")] = 0,
) -> None:
    """Generate the embedded demo world: houses, viewpoints, R2R episodes, stage-1 reasoning data."""
    from pipeline.demo.job import demo_world as run

    run(out, seed, size, preview, aug_paths, echo=typer.echo)


@command()
def candidates(
    scan: Annotated[str, opt("scan id")], output: Annotated[Path, opt("JSON")], data_dir: DataDir = DEMO_DIR
):
    """Write every included viewpoint's navigable candidates (MatterSim + DUET order) as JSON."""
    from pipeline.r2r.candidates import write_scan_candidates

    typer.echo(write_scan_candidates(data_dir, scan, output))


@command()
def extract(
    split: Annotated[str | None, opt("annotation split to extract (accumulates into --store)")] = None,
    data_dir: DataDir = DEMO_DIR,
    store: Store = STORE,
    backbone: Backbone = DEFAULT_BACKBONE,
    backbone_path: BackbonePath = None,
    images: Images = "demo",
    set_: Annotated[list[str] | None, opt("workers=N, device=cuda, dtype=fp32, batch_size=64, ...", "--set")] = None,
    verify: Annotated[bool, opt("re-read every chunk of --store; list and mark the damaged ones")] = False,
) -> None:
    """Run the frozen VLM once over the split's candidate views and instructions; cache the latents in zarr."""
    from pipeline.store.extract import ExtractConfig, run_extract

    if verify:
        from pipeline.store.checksums import verify_store

        typer.echo(verify_store(store).paragraph())
        return
    if split is None:
        raise InputError("--split", "give the annotation split to extract (or --verify)")
    paths = dict(split=split, data_dir=data_dir, store=store, backbone_path=backbone_path)
    cfg = from_cli(ExtractConfig, set_, backbone=backbone, images=images, **paths)
    typer.echo(run_extract(cfg).paragraph())


@command("render-views")
def render_views(
    images: Annotated[str, opt("mp3d:DIR, DIR = the Matterport3D v1/scans folder (zips or unzipped)")],
    scan: Annotated[str, opt("scan id")],
    out: Annotated[Path, opt("directory of PNGs (or the .h5 file with --format hdf5)")],
    data_dir: DataDir = DEMO_DIR,
    viewpoint: Annotated[list[str] | None, opt("viewpoint to render (repeatable; default: all of the scan)")] = None,
    heading: Annotated[float | None, opt("one view at this heading (rad, clockwise) instead of the 36")] = None,
    elevation: Annotated[float | None, opt("with --heading: its elevation (rad, up), default 0")] = None,
    size: Annotated[str, opt("WIDTHxHEIGHT")] = "640x480",
    vfov_deg: Annotated[float, opt("vertical field of view, degrees")] = 60.0,
    format: Annotated[str, opt("png | hdf5")] = "png",
    panorama: Annotated[bool, opt("an equirectangular panorama centred at --heading instead (--size W x W/2)")] = False,
) -> None:
    """Render MatterSim-exact views of a scan's viewpoints from the Matterport3D skyboxes (no simulator)."""
    from pipeline.mp3d.render import Camera
    from pipeline.store.render_views import RenderViewsConfig, parse_size, render_views_job

    if elevation is not None and heading is None:
        raise InputError("--elevation", "goes with --heading (without it, the 36 discretised views are written)")
    w, h = parse_size(size)
    cfg = RenderViewsConfig(
        data_dir,
        images,
        scan,
        out,
        tuple(viewpoint or ()),
        heading,
        elevation or 0.0,
        Camera(w, h, vfov_deg),
        format,
        panorama,
    )
    typer.echo(render_views_job(cfg))


@command("extract-features")
def extract_features(
    out: Annotated[Path, opt("feature file: .h5 (duet-hdf5) or LMDB directory (navgpt2-lmdb)")],
    format: Annotated[str, opt("duet-hdf5 (VLN-DUET, ScaleVLN) | navgpt2-lmdb (official NavGPT-2)")],
    data_dir: DataDir = DEMO_DIR,
    images: Annotated[str, opt("'mp3d:DIR', 'demo' or a view-image dir")] = "demo",
    backbone: Backbone = "tiny",
    backbone_path: BackbonePath = None,
    scan: Annotated[list[str] | None, opt("scan to extract (repeatable; default: all of the data dir)")] = None,
) -> None:
    """Write the frozen ViT's features of every viewpoint's views in DUET's HDF5 or NavGPT-2's LMDB layout."""
    from pipeline.store.feature_files import FeatureFileConfig, extract_feature_file

    cfg = FeatureFileConfig(data_dir, images, out, format, backbone, backbone_path, tuple(scan or ()))
    typer.echo(extract_feature_file(cfg))


@command("train-policy")
def train_policy(
    store: Store = STORE,
    data_dir: DataDir = DEMO_DIR,
    out: Annotated[Path, opt("run directory (checkpoints, metrics.jsonl, learning curve)")] = RUN,
    preset: Preset = "demo",
    set_: Sets = None,
    iterations: Annotated[int | None, opt("optimizer iterations")] = None,
    seed: Annotated[int | None, opt("seed")] = None,
    init_from: Annotated[Path | None, opt("start from this checkpoint's weights (e.g. DAgger after BC)")] = None,
    aug: Annotated[Path | None, opt("augmentation file (PREVALENT format), mixed 1:1")] = None,
    resume: Annotated[bool, opt("continue the run in --out from its last checkpoint")] = False,
    latents: Latents = None,
    images: JointImages = "demo",
    backbone_path: BackbonePath = None,
    nproc: Annotated[int, opt("data-parallel: N local processes, one thread each (docs/training.md)")] = 1,
) -> None:
    """Train the GASA graph policy with BC + DAgger on the cached latents."""
    from policy.config import TrainConfig
    from policy.launch import TrainJob, check_nproc, launch

    paths = {"init_from": init_from and str(init_from), "aug_path": aug and str(aug)}
    cfg = from_cli(TrainConfig, set_, preset, "train", iterations=iterations, seed=seed, latents=latents, **paths)
    check_nproc(nproc, cfg)
    if nproc > 1:
        raise SystemExit(launch(TrainJob(cfg, store, data_dir, out, resume, images, backbone_path), nproc))
    from policy.distributed import shard_from_env
    from policy.train import train_policy as run

    summary = run(cfg, store, data_dir, out, resume=resume, images=images, backbone_path=backbone_path)
    if shard_from_env().main:  # under torchrun: rank 0 reports
        typer.echo(summary.table())


@command()
def evaluate(
    split: Annotated[str, opt("split to score")] = "val_unseen",
    data_dir: DataDir = DEMO_DIR,
    predictions: Annotated[Path | None, opt("predictions JSON (R2R leaderboard format or variants)")] = None,
    checkpoint: Annotated[Path | None, opt("policy checkpoint: roll it out greedily")] = None,
    store: Store = STORE,
    blind: Annotated[bool | None, opt("zero view latents (default: as trained)", "--blind/--no-blind")] = None,
    output: Annotated[Path | None, opt("metrics JSON to write (with --checkpoint: predictions beside it)")] = None,
    allow_partial: Annotated[bool, opt("score the episodes present, report the missing")] = False,
    check_submission: Annotated[Path | None, opt("leaderboard file: list its faults on --split, no scoring")] = None,
    latents: Annotated[str | None, opt("with --checkpoint: 'decoupled' or 'joint' (default: as trained)")] = None,
    images: JointImages = "demo",
    backbone_path: BackbonePath = None,
    device: Annotated[str | None, opt("with --checkpoint: where the policy runs, cpu (default) or cuda")] = None,
) -> None:
    """Score a predictions file, or roll out a trained policy (--checkpoint), on a split; or check a submission."""
    if check_submission is not None:
        from pipeline.r2r.submission import check_submission_job

        given = {"--predictions": predictions, "--checkpoint": checkpoint, "--output": output, "--blind": blind}
        given["--latents"], given["--device"] = latents, device
        if bad := next((k for k, v in given.items() if v is not None), "--allow-partial" if allow_partial else None):
            raise InputError(bad, "does not go with --check-submission (it checks the file, it scores nothing)")
        typer.echo(check_submission_job(check_submission, data_dir, split, echo=typer.echo))
        return
    if (predictions is None) == (checkpoint is None):
        raise InputError("--predictions/--checkpoint", "give exactly one of a predictions file or a checkpoint")
    if checkpoint is not None:
        from policy.predict import evaluate_checkpoint_job

        if allow_partial:
            raise InputError("--allow-partial", "goes with --predictions (a checkpoint's rollout covers the split)")

        from policy.predict import JointOptions

        joint = JointOptions(check_latents(latents), images, backbone_path)
        job = evaluate_checkpoint_job(checkpoint, store, data_dir, split, blind, output, joint, device or "cpu")
        typer.echo(job)
    else:
        from pipeline.r2r.scoring import evaluate_predictions_job

        given = {"--blind": blind, "--latents": latents, "--device": device}
        if flag := next((k for k, v in given.items() if v is not None), None):
            raise InputError(flag, "goes with --checkpoint (a predictions file is scored as it is)")

        typer.echo(evaluate_predictions_job(predictions, data_dir, split, output=output, allow_partial=allow_partial))


@command()
def visualize(
    predictions: Annotated[
        list[Path], opt("predictions JSON, any layout evaluate reads (repeatable: agents A, B, ...)")
    ],
    out: Annotated[Path, opt("gallery dir to write (index.html, episodes/*.png)")],
    split: Annotated[str, opt("split the files predict")] = "val_unseen",
    data_dir: DataDir = DEMO_DIR,
    limit: Annotated[int, opt("the first N episodes every file predicts (0 = all)")] = 0,
    views: Annotated[str | None, opt("per-step view thumbnails from 'demo' or a view-image dir")] = None,
) -> None:
    """Top-down pictures of every episode's routes per floor, and an HTML gallery to filter and sort them."""
    from pipeline.gallery.job import VisualizeConfig
    from pipeline.gallery.job import visualize as run

    typer.echo(run(VisualizeConfig(tuple(predictions), split, data_dir, out, limit, views)))


@command()
def compare(
    sources: Annotated[list[Path], typer.Argument(help="predictions files or run dirs (a dir of runs: one group)")],
    split: Annotated[str, opt("split to compare on")] = "val_unseen",
    data_dir: DataDir = DEMO_DIR,
    out: Annotated[Path | None, opt("write compare.json and compare.csv into this directory")] = None,
    resamples: Annotated[int, opt("bootstrap resamples (and random permutations)")] = 10_000,
    seed: Annotated[int, opt("resampling seed (same seed, same numbers)")] = 0,
    select_split: Annotated[str, opt("split that picks the evaluation in the selection-bias lines")] = "val_seen",
) -> None:
    """Compare agents on a split: path-cluster bootstrap CIs, paired differences vs the first, permutation p."""
    from policy.compare import CompareConfig, run_compare

    cfg = CompareConfig(tuple(sources), split, data_dir, out, resamples, seed, select_split=select_split)
    typer.echo(run_compare(cfg))


@command()
def reason(
    episode: Annotated[list[str] | None, opt("instr_id to explain (repeatable)")] = None,
    split: Annotated[str | None, opt("or: every episode of a split (see --limit)")] = None,
    limit: Annotated[int, opt("with --split: the first N episodes (0 = all)")] = 0,
    checkpoint: Annotated[Path, opt("policy checkpoint")] = RUN / "best.safetensors",
    store: Store = STORE,
    data_dir: DataDir = DEMO_DIR,
    backbone: Annotated[str | None, opt("VLM preset or backbone dir (default: the store's)")] = None,
    backbone_path: BackbonePath = None,
    images: Images = "demo",
    out: Annotated[Path | None, opt("write reasoning.jsonl, map PNGs and HTML pages here")] = None,
    set_: Annotated[list[str] | None, opt("generation: num_beams=5, max_new_tokens=256, ...", "--set")] = None,
    latents: Annotated[str | None, opt("the rollout's latents: 'decoupled' or 'joint' (default: as trained)")] = None,
) -> None:
    """Explain each step of a policy's rollout with the frozen LLM (the paper's joint prompt); score agreement."""
    from policy.reason import ReasonConfig, run_reason

    paths = dict(checkpoint=checkpoint, store=store, data_dir=data_dir, backbone_path=backbone_path, out=out)
    cfg = from_cli(ReasonConfig, set_, backbone=backbone, images=images, latents=latents, **paths)
    typer.echo(run_reason(cfg, instr_ids=episode, split=split, limit=limit, echo=typer.echo).summary())


@command("pretrain-tiny")
def pretrain_tiny(
    out: Annotated[Path, opt("backbone dir to write")] = Path("pipeline/weights/tiny"),
    eval_data_dir: Annotated[Path | None, opt("demo world whose val_unseen views score the captions")] = None,
    steps: Annotated[int, opt("optimizer steps")] = 600,
    world_seed: Annotated[int, opt("seed of the separate demo world learnt from")] = 1000,
    seed: Annotated[int, opt("sample order seed")] = 0,
    align_weight: Annotated[float, opt("weight of the view-phrase alignment loss (0: the shipped recipe)")] = 0.0,
) -> None:
    """Pre-train the tiny InstructBLIP on a separate demo world: the shipped `tiny` backbone's recipe."""
    from pipeline.tuning.tiny_pretrain import PretrainConfig, pretrain_tiny

    cfg = from_cli(PretrainConfig, None, steps=steps, seed=seed, world_seed=world_seed, align_weight=align_weight)
    pretrain_tiny(cfg, out, eval_data_dir, echo=typer.echo)


@command("tune-qformer")
def tune_qformer(
    out: Annotated[Path, opt("stage-1 backbone dir to write")],
    data_dir: DataDir = DEMO_DIR,
    backbone: Backbone = DEFAULT_BACKBONE,
    backbone_path: BackbonePath = None,
    images: Images = "demo",
    preset: Preset = "demo",
    set_: Sets = None,
) -> None:
    """Stage 1: tune the Q-former on NavGPT-Instruct reasoning; write a backbone dir for --backbone."""
    from pipeline.tuning.stage1 import Stage1Config, tune_qformer

    cfg = from_cli(Stage1Config, set_, preset, "tune")
    tune_qformer(cfg, data_dir, backbone, out, images=images, backbone_path=backbone_path, echo=typer.echo)


imports = typer.Typer(help="Import checkpoints of other code bases.", no_args_is_help=True)
app.add_typer(imports, name="import-official")


@imports.command("policy")
@command_boundary
def import_official_policy(
    checkpoint: Annotated[Path, opt("official checkpoint (.pt from its save(), or a .safetensors state dict)")],
    out: Annotated[Path, opt("run directory to write (best.safetensors, config.json)")],
    store: Annotated[Path, opt("latent store the policy will run on (its width must be the checkpoint's)")] = STORE,
    heads: Annotated[int, opt("attention heads (not in the shapes; official: 12)")] = 12,
) -> None:
    """Import an official NavGPT-2 policy checkpoint as a variant 'official' run bound to --store."""
    from policy.official_io import import_official

    typer.echo(import_official(checkpoint, out, store, heads))


@imports.command("qformer")
@command_boundary
def import_official_qformer(
    checkpoint: Annotated[Path, opt("LAVIS InstructBLIP checkpoint (.pth: {'model': state_dict, ...})")],
    out: Annotated[Path, opt("stage-1 backbone dir to write (for --backbone of extract, reason, tune-qformer)")],
    base: Annotated[str, opt("backbone preset or dir giving the rest: ViT, LLM, tokenizers, processor")],
    backbone_path: BackbonePath = None,
) -> None:
    """Import a LAVIS (official NavGPT-2 stage-1) Q-former checkpoint as a backbone dir over --base."""
    from pipeline.vlm.official_qformer import import_qformer

    typer.echo(import_qformer(checkpoint, base, out, backbone_path))


@command("export-official")
def export_official(
    checkpoint: Annotated[Path, opt("our checkpoint of a variant 'official' policy")],
    out: Annotated[Path, opt("official-layout .pt file to write")],
) -> None:
    """Write a variant 'official' checkpoint in the official NavGPT-2 layout ({'NavGPT': ...})."""
    from policy.official_io import export_official as run

    typer.echo(run(checkpoint, out))


@command()
def demo(
    world: Annotated[Path, opt("demo world dir")] = DEMO_DIR,
    run: Annotated[Path, opt("store and policy run dir")] = RUN.parent,
    seed: Annotated[int, opt("world and training seed")] = 0,
    size: Annotated[str, opt("default | tiny | large")] = "default",
    workers: Annotated[int, opt("extraction dask workers (0: this process)")] = 0,
    iterations: Annotated[int | None, opt("override the demo preset's iterations")] = None,
) -> None:
    """The main job: demo world -> extract latents -> train the policy -> evaluate on val_unseen (resumable)."""
    from policy.demo import DemoConfig, run_demo

    typer.echo(run_demo(DemoConfig(world, run, seed, size, workers, iterations=iterations), echo=typer.echo))


if __name__ == "__main__":
    app()
