"""A backbone directory on disk: its layout, the content hashes that identify it, and durable writes.

A full backbone directory is a normal Hugging Face InstructBLIP directory with the Q-former tokenizer in
`QFORMER_SUBFOLDER`; a stage-1 directory (`navgpt2 tune-qformer`) holds a reference to its base backbone
(`STAGE1_FILE`) and the tuned tensors (`STAGE1_WEIGHTS`). Imports neither torch nor transformers.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pipeline.common.errors import InputError
from pipeline.store.provenance import STAGE1_FILE
from pipeline.vlm import prompts

QFORMER_SUBFOLDER = "qformer_tokenizer"  # where HF InstructBlipProcessor keeps the Q-former tokenizer
STAGE1_WEIGHTS = "qformer.safetensors"
PRETRAIN_FILE = "navgpt2_backbone.json"  # a `navgpt2 pretrain-tiny` dir: its recipe and scores
TINY_RANDOM_FILE = "navgpt2_tiny.json"  # a `tiny-random` build: its seed and layer sizes
# What stage 1 trains (paper Sec. 3.3; official `blip2_t5_instruct_nav.py` freezes the ViT and the LLM): the query
# tokens, the Q-former (its text embeddings included), `ln_vision` (HF: vision_model.post_layernorm), the projection.
STAGE1_PREFIXES = ("query_tokens", "qformer.", "vision_model.post_layernorm.", "language_projection.")
# A stage-1 dir may also hold the whole vision tower (an imported LAVIS checkpoint of a tuned ViT, freeze_vit=False).
VISION_PREFIX = "vision_model."
# Besides the weights, the files that fix a backbone's outputs (tokenizers, image processor), where present.
CONFIG_FILES = (
    "tokenizer.json",
    "spiece.model",
    "tokenizer.model",
    "preprocessor_config.json",
    f"{QFORMER_SUBFOLDER}/tokenizer.json",
    f"{QFORMER_SUBFOLDER}/vocab.txt",
)
# Config keys that change with the environment, not with the model.
VOLATILE_CONFIG_KEYS = ("transformers_version", "_name_or_path", "dtype", "torch_dtype")


def is_backbone_dir(path: str | Path) -> bool:
    """A full HF backbone directory, or a stage-1 directory (base reference + tuned Q-former)."""
    p = Path(path)
    return (p / "config.json").is_file() or (p / STAGE1_FILE).is_file()


def fsync_tree(root: Path) -> None:
    """fsync every file, then every directory, under `root` (sorted order), so that a rename publishes it whole."""
    for p in sorted(root.rglob("*")):
        if p.is_file():
            with open(p, "rb") as f:
                os.fsync(f.fileno())
    for d in [root, *sorted(p for p in root.rglob("*") if p.is_dir())]:
        fd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def check_out_dir(out_dir: str | Path, marker: str, inputs: Sequence[str | Path | None] = ()) -> None:
    """Refuse (InputError, one line) an output directory that `replace_dir` must not replace: a path equal to,
    inside or holding one of `inputs`; anything but a directory (a file, a symlink); a non-empty directory without
    `marker` (not an earlier output of the command that writes `marker`). An absent or empty directory, or an
    earlier output, passes."""
    out_dir = Path(out_dir)
    o = out_dir.resolve()
    for src in (Path(p) for p in inputs if p is not None):
        s = src.resolve()
        if s == o or s in o.parents or o in s.parents:
            raise InputError(out_dir, f"overlaps the input {src}; choose an output directory outside it")
    if out_dir.is_symlink() or (out_dir.exists() and not out_dir.is_dir()):
        raise InputError(out_dir, "exists and is not a directory; expected a new directory or an earlier output")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not (out_dir / marker).is_file():
        raise InputError(
            out_dir,
            f"is a non-empty directory without {marker} (not an earlier output of this command); "
            "choose a new or empty directory",
        )


def replace_dir(out_dir: Path, write: Callable[[Path], None], marker: str) -> Path:
    """Fill a temp dir beside `out_dir` with `write(tmp)` (which writes `marker`), fsync it, then swap it in for
    `out_dir`: a reader finds the old directory or the new one, never half of one. Only what `check_out_dir`
    passes is replaced (an earlier output is renamed aside and deleted); anything else is an InputError."""
    check_out_dir(out_dir, marker)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}."))
    try:
        write(tmp)
        fsync_tree(tmp)
        check_out_dir(out_dir, marker)  # again: the target may have changed while `write` ran
        old = out_dir.with_name(f".{out_dir.name}.old")
        if out_dir.exists():
            os.rename(out_dir, old)
        os.rename(tmp, out_dir)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out_dir


def file_sha256(path: Path) -> str:
    """sha256 of a file; a Hugging Face cache symlink to `blobs/<sha256>` (LFS files) is not re-read."""
    target = path.resolve()
    if path.is_symlink() and target.parent.name == "blobs" and len(target.name) == 64:
        return target.name
    h = hashlib.sha256()
    with open(target, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 24), b""):
            h.update(chunk)
    return h.hexdigest()


def weights_digest(path: Path) -> str:
    """sha256 over the weight files of a directory (name and content hash of each, sorted)."""
    files = sorted([*Path(path).glob("*.safetensors"), *Path(path).glob("*.bin")])
    return hashlib.sha256("".join(f"{p.name}:{file_sha256(p)}\n" for p in files).encode()).hexdigest()


def config_digest(config: dict[str, Any], new_token_ids: Sequence[int], files_dir: Path) -> str:
    """sha256 of what besides the weights fixes a backbone's outputs: the model config without its volatile keys,
    NavGPT-2's added tokens and their ids, and the `CONFIG_FILES` present in `files_dir`."""
    cfg = {k: v for k, v in config.items() if k not in VOLATILE_CONFIG_KEYS}
    h = hashlib.sha256(json.dumps(cfg, sort_keys=True, default=str).encode())
    h.update(json.dumps([prompts.NAV_TOKENS, new_token_ids]).encode())
    for rel in CONFIG_FILES:
        if (files_dir / rel).is_file():
            h.update(f"{rel}:{file_sha256(files_dir / rel)}\n".encode())
    return h.hexdigest()
