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

from pipeline.errors import InputError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False)
DEMO_DIR = Path("demo")
STORE = Path("runs/demo/latents.zarr")
RUN = Path("runs/demo/policy")

DataDirOpt = Annotated[Path, typer.Option("--data-dir", help="R2R-layout data dir (connectivity/, annotations/)")]
StoreOpt = Annotated[Path, typer.Option(help="zarr latent store")]


def _cli(fn):
    """Turn InputError into `error: <file>: <what>` on stderr with exit code 2, never a traceback."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
        try:
            return fn(*args, **kwargs)
        except InputError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None

    return wrapper


@app.command("demo-world")
@_cli
def demo_world(
    out: Annotated[Path, typer.Option(help="data dir to write")] = DEMO_DIR,
    seed: Annotated[int, typer.Option(help="world seed (same seed -> byte-identical files)")] = 0,
    size: Annotated[str, typer.Option(help="default | tiny")] = "default",
    preview: Annotated[Path | None, typer.Option(help="also write floor-plan and view PNGs here")] = None,
) -> None:
    """Generate the embedded demo world: houses, viewpoints, R2R episodes, stage-1 reasoning data."""
    from pipeline.demo import generate_world
    from pipeline.demo.preview import write_previews

    if size not in ("default", "tiny"):
        raise InputError("--size", f"expected default or tiny, got {size!r}")
    typer.echo(str(generate_world(out, seed=seed, size=size)))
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
    from pipeline.candidates import scan_candidates
    from pipeline.datadir import DataDir
    from pipeline.jsonio import atomic_write_json

    data = DataDir(data_dir)
    if not data.has_scan(scan):
        raise InputError(data.connectivity_path(scan), f"unknown scan {scan!r}")
    cands = scan_candidates(data.graph(scan))
    rows = {
        vp: [
            {"viewpoint": c.viewpoint, "view_index": c.view_index, "heading": c.heading_rad, "elevation": c.elevation_rad, "distance": c.distance_m}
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
    backbone: Annotated[str, typer.Option(help="preset in manifests/backbones.json")] = "tiny",
    backbone_path: Annotated[Path | None, typer.Option(help="local HF dir of the backbone (else HF cache)")] = None,
    images: Annotated[str, typer.Option(help="'demo', a view-image dir, or ViT features .h5/.lmdb")] = "demo",
    workers: Annotated[int, typer.Option(help="dask LocalCluster workers (0: this process)")] = 0,
    scheduler: Annotated[str | None, typer.Option(help="address of an existing dask scheduler")] = None,
    device: Annotated[str, typer.Option(help="cpu | cuda")] = "cpu",
    dtype: Annotated[str, typer.Option(help="compute dtype: bf16 | fp32")] = "bf16",
    batch_size: Annotated[int, typer.Option(help="views or instructions per forward")] = 64,
) -> None:
    """Run the frozen VLM once over the split's candidate views and instructions; cache the latents in zarr."""
    from pipeline.extract import ExtractConfig, run_extract

    cfg = ExtractConfig(split=split, data_dir=data_dir, store=store, backbone=backbone, backbone_path=backbone_path,
                        images=images, workers=workers, scheduler=scheduler, device=device, dtype=dtype,
                        batch_size=batch_size)  # fmt: skip
    typer.echo(run_extract(cfg).paragraph())


@app.command()
@_cli
def evaluate(
    split: Annotated[str, typer.Option(help="split to score")] = "val_unseen",
    data_dir: DataDirOpt = DEMO_DIR,
    predictions: Annotated[Path | None, typer.Option(help="predictions JSON (R2R leaderboard format or variants)")] = None,
    output: Annotated[Path | None, typer.Option(help="metrics JSON to write")] = None,
    allow_partial: Annotated[bool, typer.Option(help="score the episodes present, report the missing")] = False,
) -> None:
    """Score a predictions file (or, with --checkpoint, a trained policy) on a split."""
    from pipeline.datadir import DataDir
    from pipeline.jsonio import atomic_write_json
    from policy.evaluate import format_table, score_trajectories
    from policy.predictions import read_predictions

    data = DataDir(data_dir)
    episodes = data.episodes(split)
    if predictions is None:
        raise InputError("--predictions", "give a predictions file to score")
    trajs, missing = read_predictions(predictions, episodes, data.graph, allow_partial=allow_partial)
    report = score_trajectories(split, trajs, episodes, data, missing)
    if output is not None:
        atomic_write_json(output, report.to_json())
    typer.echo(format_table(report))
    if missing:
        typer.echo(f"{len(missing)} episodes had no prediction and were not scored")


if __name__ == "__main__":
    app()
