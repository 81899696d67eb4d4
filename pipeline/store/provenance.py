"""Manifests: what produced an artifact, from which inputs, with which shapes — so consumers can refuse a mismatch."""

from __future__ import annotations

import hashlib
import json
import subprocess
from pathlib import Path
from typing import Any

from pipeline.common.errors import InputError

CODE_VERSION = "0.1.0"


def file_sha256(path: str | Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def text_sha256(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def code_version() -> str:
    """Package version plus the git commit when run from a checkout (never fails)."""
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        rev = ""
    return f"{CODE_VERSION}+{rev}" if rev else CODE_VERSION


STAGE1_FILE = "navgpt2_stage1.json"  # a `navgpt2 tune-qformer` dir: base backbone reference + tuned Q-former
POST_LN_EPS = "post_layernorm_eps"  # STAGE1_FILE key: the eps of `ln_vision` where it is not the ViT's (LAVIS 1e-5)
REPO_ROOT = Path(__file__).resolve().parents[2]


def stage1_base(backbone_dir: str | Path) -> Path | None:
    """The base backbone dir a stage-1 dir refers to (relative references are to the repository), else None."""
    meta_path = Path(backbone_dir) / STAGE1_FILE
    if not meta_path.is_file():
        return None
    from pipeline.common.jsonio import read_json

    meta = read_json(meta_path)
    ref = meta.get("base", {}).get("path") if isinstance(meta, dict) and isinstance(meta.get("base"), dict) else None
    if not isinstance(ref, str):
        raise InputError(meta_path, "expected the base backbone's directory", field="base.path")
    base = Path(ref) if Path(ref).is_absolute() else REPO_ROOT / ref
    if not (base / "config.json").is_file():
        raise InputError(meta_path, f"base backbone {base} not found (no config.json)", field="base.path")
    return base


def _config_hash(cfg_path: Path, stage1_dir: Path | None) -> str:
    """sha256 of the config file, with the `post_layernorm_eps` a stage-1 dir sets (an imported `ln_vision`)."""
    h = file_sha256(cfg_path)
    if stage1_dir is None:
        return h
    from pipeline.common.jsonio import read_json

    eps = read_json(stage1_dir / STAGE1_FILE).get(POST_LN_EPS)
    return h if eps is None else hashlib.sha256(f"{h}\n{POST_LN_EPS}={eps!r}".encode()).hexdigest()


def backbone_fingerprint(backbone_dir: str | Path, name: str) -> dict[str, Any]:
    """Name, family, widths and hashes of a saved HF InstructBLIP directory, read without loading the model. A
    stage-1 dir has its base's config and the hash of the base's weights followed by its own tuned tensors."""
    backbone_dir = Path(backbone_dir)
    base = stage1_base(backbone_dir)
    weight_dirs = [backbone_dir] if base is None else [base, backbone_dir]
    cfg_path = (base or backbone_dir) / "config.json"
    try:
        cfg = json.loads(cfg_path.read_text())
        text = cfg["text_config"]
    except (OSError, ValueError, KeyError) as e:
        raise InputError(cfg_path, f"not an InstructBLIP config ({type(e).__name__}: {e})") from None
    family = "t5" if text.get("model_type") == "t5" else "llama"
    d_model = int(text["d_model"] if family == "t5" else text["hidden_size"])
    weights = [w for d in weight_dirs for w in sorted(d.glob("*.safetensors"))]
    if not weights:
        raise InputError(backbone_dir, "no *.safetensors weight files in the backbone directory")
    h = hashlib.sha256()
    for w in weights:
        h.update(w.name.encode())
        h.update(file_sha256(w).encode())
    return {
        "name": name,
        "family": family,
        "d_model": d_model,
        "vision_hidden": int(cfg.get("vision_config", {}).get("hidden_size", 0)),
        "config_hash": _config_hash(cfg_path, backbone_dir if base is not None else None)[:16],
        "weights_hash": h.hexdigest()[:16],
    }
