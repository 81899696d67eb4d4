"""Shared fixtures: tiny hand-made data dirs in tmp_path, and the location of ../shared/data."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

# the suite runs under reproducible numerics (fp32, one ISA per library), set before anything loads torch
os.environ.setdefault("NAVGPT2_NUMERICS", "reproducible")
from pipeline.common import numerics  # noqa: E402

numerics.apply()

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def real_data(sub: str = "") -> Path:
    """A path under ../shared/data, or a loud skip naming the path that was looked for."""
    path = SHARED_DATA / sub
    if not path.exists():
        pytest.skip(f"real data not found at {path}")
    return path


def pose_at(x: float, y: float, z: float) -> list[float]:
    return [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, z, 0, 0, 0, 1]


def write_scan(root: Path, scan: str, nodes: dict[str, tuple[float, float, float]], edges, excluded=()) -> Path:
    """A connectivity file with the given camera centres and undirected edges."""
    ids = list(nodes)
    adj = {(a, b) for a, b in edges} | {(b, a) for a, b in edges}
    rows = [
        {
            "image_id": vp,
            "pose": pose_at(*nodes[vp]),
            "included": vp not in excluded,
            "visible": [(vp, o) in adj for o in ids],
            "unobstructed": [(vp, o) in adj for o in ids],
            "height": 1.5,
        }
        for vp in ids
    ]
    path = root / "connectivity" / f"{scan}_connectivity.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rows))
    return path


LINE_NODES = {
    "a": (0.0, 0.0, 1.5),
    "b": (0.0, 1.0, 1.5),
    "c": (0.0, 3.0, 1.5),
    "d": (0.0, 6.0, 1.5),
    "x": (5.0, 5.0, 1.5),
}
LINE_EDGES = [("a", "b"), ("b", "c"), ("c", "d")]


@pytest.fixture
def line_dir(tmp_path: Path) -> Path:
    """Scan 'line': a - b - c - d along +y at 0, 1, 3, 6 m, plus excluded 'x'; one val split, one path."""
    write_scan(tmp_path, "line", LINE_NODES, LINE_EDGES + [("d", "x")], excluded={"x"})
    ann = tmp_path / "annotations"
    ann.mkdir()
    episodes = [
        {
            "distance": 6.0,
            "scan": "line",
            "path_id": 7,
            "path": ["a", "b", "c", "d"],
            "heading": 0.0,
            "instructions": ["walk straight to the end", "go forward six metres"],
        },
        {
            "distance": 3.0,
            "scan": "line",
            "path_id": 8,
            "path": ["d", "c"],
            "heading": 3.14,
            "instructions": ["turn around"],
        },
    ]
    (ann / "R2R_val.json").write_text(json.dumps(episodes))
    return tmp_path


@pytest.fixture(scope="session")
def tiny_backbone(tmp_path_factory) -> Path:
    """The `tiny` InstructBLIP, built once per test session (a few seconds) and loaded with `from_pretrained`."""
    from pipeline.vlm.tiny import build_tiny_backbone

    return build_tiny_backbone(tmp_path_factory.mktemp("backbone") / "tiny", seed=0)


def write_feature_world(root: Path, vision_hidden: int = 96, n_patches: int = 257) -> Path:
    """Scan 'zig' of 6 viewpoints with train and val_seen episodes, and random ViT features as HDF5."""
    import h5py
    import numpy as np

    nodes = {f"v{i}": (2.0 * np.cos(i), 2.0 * np.sin(i) + i, 1.5) for i in range(6)}
    edges = [(f"v{i}", f"v{i + 1}") for i in range(5)] + [("v0", "v2"), ("v3", "v5")]
    write_scan(root, "zig", nodes, edges)
    ann = root / "annotations"
    ann.mkdir(exist_ok=True)
    texts = ["walk past the sofa and stop", "turn left at the red lamp, then wait by the door", "go up"]
    train = [
        {
            "distance": 5.0,
            "scan": "zig",
            "path_id": k,
            "path": [f"v{j}" for j in range(k % 2, 4)],
            "heading": 0.3 * k,
            "instructions": [f"{t} {k}" for t in texts],
        }
        for k in range(4)
    ]
    val = [
        {**e, "path_id": 100 + e["path_id"], "instructions": [t.upper() for t in e["instructions"]]} for e in train[:2]
    ]
    (ann / "R2R_train.json").write_text(json.dumps(train))
    (ann / "R2R_val_seen.json").write_text(json.dumps(val))
    rng = np.random.default_rng(0)
    with h5py.File(root / "feats.h5", "w") as f:
        for vp in nodes:
            f[f"zig_{vp}"] = rng.standard_normal((36, n_patches, vision_hidden)).astype(np.float32)
    return root


def grid_nodes(n: int = 3, step_m: float = 2.0) -> tuple[dict[str, tuple[float, float, float]], list[tuple[str, str]]]:
    """An n x n grid of viewpoints 'g{r}{c}' `step_m` apart with 4-neighbour edges."""
    nodes = {f"g{r}{c}": (c * step_m, r * step_m, 1.5) for r in range(n) for c in range(n)}
    edges = [(f"g{r}{c}", f"g{r}{c + 1}") for r in range(n) for c in range(n - 1)]
    edges += [(f"g{r}{c}", f"g{r + 1}{c}") for r in range(n - 1) for c in range(n)]
    return nodes, edges


GRID_PATHS = {
    "train": [
        ["g00", "g01", "g02"],
        ["g00", "g10", "g20", "g21"],
        ["g22", "g12", "g11"],
        ["g20", "g21", "g22", "g12"],
        ["g02", "g01"],
        ["g11", "g10", "g00"],
        ["g21", "g11", "g01", "g02"],
        ["g12", "g02"],
    ],
    "val_seen": [["g00", "g01", "g11"], ["g22", "g21"]],
    "val_unseen": [["g20", "g10", "g11", "g12"], ["g01", "g00"]],
}


def write_grid_dir(root: Path, n: int = 3) -> Path:
    """Scan 'grid' (n x n, 2 m apart) with R2R_train/val_seen/val_unseen of short shortest paths."""
    nodes, edges = grid_nodes(n)
    write_scan(root, "grid", nodes, edges)
    ann = root / "annotations"
    ann.mkdir(parents=True, exist_ok=True)
    for split, paths in GRID_PATHS.items():
        records = [
            {
                "distance": 2.0 * (len(p) - 1),
                "scan": "grid",
                "path_id": f"{split}{k}",
                "path": p,
                "heading": 0.5 * k,
                "instructions": [f"walk {' '.join(p[1:])}", f"go to {p[-1]} now"],
            }
            for k, p in enumerate(paths)
        ]
        (ann / f"R2R_{split}.json").write_text(json.dumps(records))
    return root


@pytest.fixture
def grid_dir(tmp_path: Path) -> Path:
    return write_grid_dir(tmp_path / "data")


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory) -> Path:
    """The tiny demo world (seed 0), generated once per test session (about a second)."""
    from pipeline.demo import generate_world

    out = tmp_path_factory.mktemp("world") / "tiny"
    generate_world(out, seed=0, size="tiny")
    return out


def lavis_state_dict(backbone_dir: Path, seed: int = 0) -> dict:
    """A LAVIS-layout stage-1 state dict (`Qformer.bert.*`, `query_tokens`, `t5_proj`, `ln_vision`, the
    `position_ids` buffer) with the shapes of a backbone dir, every tensor moved off the backbone's by N(0, 0.05)."""
    import torch
    from transformers import InstructBlipConfig, InstructBlipForConditionalGeneration

    from pipeline.vlm.backbone_dir import STAGE1_PREFIXES
    from pipeline.vlm.official_qformer import POSITION_IDS, lavis_names

    config = InstructBlipConfig.from_pretrained(backbone_dir, local_files_only=True)
    model = InstructBlipForConditionalGeneration.from_pretrained(backbone_dir, local_files_only=True)
    g = torch.Generator().manual_seed(seed)
    state = {}
    for k, p in model.named_parameters():
        if k.startswith(STAGE1_PREFIXES):
            (name,) = lavis_names(k, "t5")
            state[name] = p.detach() + 0.05 * torch.randn(p.shape, generator=g)
    state[POSITION_IDS] = torch.arange(config.qformer_config.max_position_embeddings)[None]
    return state


def write_lavis_checkpoint(path: Path, state: dict) -> Path:
    """`state` in the file layout LAVIS `RunnerBase._save_checkpoint` writes."""
    import torch

    config = {"model": {"arch": "blip2_t5_instruct_nav", "model_type": "flant5xl"}, "run": {"max_epoch": 20}}
    torch.save(
        {"model": state, "optimizer": {"state": {}, "param_groups": []}, "config": config, "scaler": None, "epoch": 3},
        path,
    )
    return path


def write_skyboxes(scans_dir: Path, scan: str, viewpoints, face: int = 16, layout: str = "small", seed: int = 0):
    """Random skybox JPEGs of `face` x `face` texels per face in the Matterport3D layout: `small` (the combined
    `{vp}_skybox_small.jpg`), `sami` (six `{vp}_skybox{k}_sami.jpg`) or `zip` (the six faces in
    `{scan}/matterport_skybox_images.zip`, as downloaded), face k in column block k.
    Returns the `matterport_skybox_images` folder (absent for `zip`)."""
    import io
    import zipfile

    import numpy as np
    from PIL import Image

    rng = np.random.default_rng(seed)
    folder = scans_dir / scan / "matterport_skybox_images"
    folder.mkdir(parents=True, exist_ok=True)
    members = {}
    for vp in viewpoints:
        img = rng.integers(0, 256, (face, 6 * face, 3), dtype=np.uint8)
        if layout == "small":
            Image.fromarray(img).save(folder / f"{vp}_skybox_small.jpg", quality=95)
            continue
        for k in range(6):
            buf = io.BytesIO()
            Image.fromarray(img[:, k * face : (k + 1) * face]).save(buf, format="JPEG", quality=95)
            members[f"{scan}/matterport_skybox_images/{vp}_skybox{k}_sami.jpg"] = buf.getvalue()
    if layout == "sami":
        for name, data in members.items():
            (scans_dir / name).write_bytes(data)
    elif layout == "zip":
        folder.rmdir()
        with zipfile.ZipFile(scans_dir / scan / "matterport_skybox_images.zip", "w") as zf:
            for name, data in members.items():
                zf.writestr(name, data)
    return folder
