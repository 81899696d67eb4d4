"""`navgpt2 demo-world`: write the demo world, and optionally its augmentation paths and preview images."""

from __future__ import annotations

from pathlib import Path

from pipeline.common.errors import InputError


def check_size(size: str) -> None:
    from pipeline.demo.world import SIZES

    if size not in SIZES:
        raise InputError("--size", f"expected one of {', '.join(SIZES)}, got {size!r}")


def demo_world(out: Path, seed: int, size: str, preview: Path | None, aug_paths: int, echo=print) -> None:
    """Every argument is checked before anything is written."""
    from pipeline.demo import generate_world
    from pipeline.demo.augment import write_augmentation
    from pipeline.demo.preview import write_previews

    check_size(size)
    if aug_paths < 0:
        raise InputError("--aug-paths", f"expected a positive number of paths per house, got {aug_paths}")
    echo(str(generate_world(out, seed=seed, size=size)))
    if aug_paths:
        aug, n_paths = write_augmentation(out, aug_paths)
        echo(f"augmentation: {n_paths} paths -> {aug}")
    if preview is not None:
        echo(f"{len(write_previews(out, preview))} previews -> {preview}")
