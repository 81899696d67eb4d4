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
    from pipeline.common.errors import check_int
    from pipeline.demo import generate_world
    from pipeline.demo.augment import write_augmentation
    from pipeline.demo.preview import write_previews

    check_size(size)
    check_int(seed, "--seed", "seed", 0)
    if aug_paths < 0:
        raise InputError("--aug-paths", f"expected a positive number of paths per house, got {aug_paths}")
    if preview is not None:
        check_preview_dir(preview)
    echo(str(generate_world(out, seed=seed, size=size)))
    if aug_paths:
        aug, n_paths = write_augmentation(out, aug_paths)
        echo(f"augmentation: {n_paths} paths -> {aug}")
    if preview is not None:
        echo(f"{len(write_previews(out, preview))} previews -> {preview}")


PREVIEW_SUFFIXES = ("_plan.png", "_views.png")


def check_preview_dir(preview: Path) -> None:
    """Refuse a --preview that is not a directory, or a non-empty one holding anything but earlier previews
    (`{scan}_plan.png`, `{scan}_views.png`, which are rewritten): it is checked before the world is written."""
    if preview.is_symlink() or (preview.exists() and not preview.is_dir()):
        raise InputError(preview, "exists and is not a directory; expected a new directory for the preview PNGs")
    if preview.is_dir():
        foreign = sorted(p.name for p in preview.iterdir() if not p.name.endswith(PREVIEW_SUFFIXES) or not p.is_file())
        if foreign:
            raise InputError(
                preview, f"holds files that are not previews (first: {foreign[0]}); choose a new directory"
            )
