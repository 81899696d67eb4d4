"""`navgpt2 extract-features`: the frozen ViT's features of every viewpoint's views in the files other VLN code reads.

- `duet-hdf5` (VLN-DUET, ScaleVLN; written as VLN-HAMT's `preprocess/precompute_img_features_vit.py` writes
  `pth_vit_base_patch16_224_imagenet.hdf5`, read by DUET's `utils/data.py:ImageFeaturesDB`): one dataset
  `{scan}_{viewpoint}` per included viewpoint, [36, Dv] float64 (h5py's `'float'`), gzip, in view index order,
  with attributes `scanId`, `viewpointId`, `image_w`, `image_h`, `vfov`. A row is the ViT's CLS token after its
  final LayerNorm (the pooled image feature; timm's `forward_features` in HAMT's script).
- `navgpt2-lmdb` (the official NavGPT-2's `MP3D_eva_clip_g_can.lmdb`, read by `utils/data.py:ImageFeaturesDB` and
  `R2RNavgptDataset`): an LMDB directory, key `{scan}_{viewpoint}` (ASCII), value msgpack
  `{b"data": bytes, b"type": "float16", b"shape": [n, 257, Dv]}` (field names as msgpack bin, so msgpack >= 1.0
  unpacks them to the `b'data'` keys the official readers index): the ViT's last block output before its final
  LayerNorm of the viewpoint's candidate views, in sorted unique view index order (the official `featureId`);
  viewpoints without candidates are left out. float16 is our choice: the official readers take any dtype named in
  `type`, and float16 is the size (~30 GB for R2R) the released file has.
Both files are written to a temporary path and renamed into place whole; the HDF5 root attribute and
`navgpt2_features.json` inside the LMDB directory record what made them.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.common.errors import InputError
from pipeline.common.jsonio import check_output_file
from pipeline.r2r.candidates import N_VIEWS, viewpoint_candidates
from pipeline.r2r.datadir import DataDir

FORMATS = ("duet-hdf5", "navgpt2-lmdb")
LMDB_MARKER = "navgpt2_features.json"
LMDB_DTYPE = "float16"


@dataclass(frozen=True)
class FeatureFileConfig:
    data_dir: Path  # R2R-layout data dir: which scans and viewpoints, and their candidates
    images: str  # a pixel source of --images: "mp3d:DIR", "demo" or a view-image folder
    out: Path  # the .h5 file (duet-hdf5) or the LMDB directory (navgpt2-lmdb)
    format: str  # duet-hdf5 | navgpt2-lmdb
    backbone: str = "tiny"  # preset or backbone dir: whose ViT
    backbone_path: Path | None = None  # local HF directory of a real backbone
    scans: tuple[str, ...] = ()  # empty: every scan of the data dir

    def __post_init__(self) -> None:
        if self.format not in FORMATS:
            raise InputError("--format", f"expected one of {', '.join(FORMATS)}, got {self.format!r}")


def viewpoint_views(data: DataDir, scan: str, viewpoint: str, fmt: str) -> list[int]:
    """The view indices a format stores for a viewpoint: all 36 (DUET), or its candidates' (NavGPT-2)."""
    if fmt == "duet-hdf5":
        return list(range(N_VIEWS))
    return sorted({c.view_index for c in viewpoint_candidates(data.graph(scan), viewpoint)})


def view_features(model, pixels: np.ndarray, fmt: str) -> np.ndarray:
    """The stored features of one viewpoint's views [n, H, W, 3] uint8: [n, Dv] float64 CLS after the final
    LayerNorm (duet-hdf5) or [n, 257, Dv] float16 patch features before it (navgpt2-lmdb)."""
    import torch

    feats = model.vit_features(model.preprocess(list(pixels)))  # [n, 257, Dv]
    if fmt == "duet-hdf5":
        with torch.inference_mode():
            cls = model.model.vision_model.post_layernorm(feats[:, 0])
        return cls.float().cpu().numpy().astype(np.float64)
    return feats.float().cpu().numpy().astype(LMDB_DTYPE)


def read_duet_hdf5(path: str | Path, scan: str, viewpoint: str, width: int | None = None) -> np.ndarray:
    """[36, width] float32, as DUET's `ImageFeaturesDB.get_image_feature` reads it (`[:, :width]`, float32)."""
    import h5py

    key = f"{scan}_{viewpoint}"
    with h5py.File(path, "r") as f:
        if key not in f:
            raise InputError(path, f"no dataset '{key}'")
        return f[key][...][:, :width].astype(np.float32)


def extract_feature_file(cfg: FeatureFileConfig) -> str:
    """Write the feature file of `cfg`; returns a one-line summary."""
    from pipeline.store.units import make_source
    from pipeline.vlm.backbone import FrozenVLM
    from pipeline.vlm.backbone_dir import check_out_dir
    from pipeline.vlm.presets import resolve_backbone

    data = DataDir(cfg.data_dir)
    inputs = [Path(cfg.data_dir)]
    if cfg.images.startswith("mp3d:"):
        inputs.append(Path(cfg.images[5:]))
    if cfg.format == "duet-hdf5":
        check_output_file(cfg.out, input_dirs=inputs)
    else:
        check_out_dir(cfg.out, LMDB_MARKER, inputs)
    source = make_source(cfg.images, cfg.data_dir)
    if source.kind in ("hdf5", "lmdb"):
        raise InputError("--images", "holds features already; give a pixel source (mp3d:DIR, demo or an image folder)")
    scans = list(cfg.scans) or list(data.scans())
    todo = []
    for scan in scans:
        for vp in data.graph(scan).viewpoints:
            ix = viewpoint_views(data, scan, vp, cfg.format)
            if ix:
                todo.append((scan, vp, ix))
    backbone_dir = resolve_backbone(cfg.backbone, cfg.backbone_path)
    model = FrozenVLM.load(backbone_dir, device="cpu")
    from pipeline.store.provenance import backbone_fingerprint

    manifest = {
        "command": "navgpt2 extract-features",
        "format": cfg.format,
        "backbone": backbone_fingerprint(backbone_dir, cfg.backbone),
        "image_source": {"kind": source.kind, "fingerprint": source.fingerprint()},
        "viewpoints": len(todo),
    }
    write = _write_hdf5 if cfg.format == "duet-hdf5" else _write_lmdb
    n_views = write(cfg, model, source, todo, manifest)
    return f"extract-features: {len(todo)} viewpoints ({n_views} views) -> {cfg.out} ({cfg.format})"


def _camera(source) -> tuple[int, int, float]:
    cam = getattr(source, "camera", None)
    if cam is not None:
        return cam.width, cam.height, cam.vfov_deg
    return getattr(source, "width", 0), getattr(source, "height", 0), 60.0


def _write_hdf5(cfg: FeatureFileConfig, model, source, todo, manifest: dict) -> int:
    import h5py

    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    os.close(fd)
    w, h, vfov = _camera(source)
    n = 0
    try:
        with h5py.File(tmp, "w") as f:
            for scan, vp, ix in todo:
                feats = view_features(model, source.load(scan, vp, ix).pixels, cfg.format)
                key = f"{scan}_{vp}"
                f.create_dataset(key, feats.shape, dtype="float", compression="gzip")
                f[key][...] = feats
                f[key].attrs.update(scanId=scan, viewpointId=vp, image_w=w, image_h=h, vfov=vfov)
                n += len(ix)
            f.attrs["navgpt2_manifest"] = json.dumps(manifest)
        check_output_file(out)
        os.replace(tmp, out)
    finally:
        Path(tmp).unlink(missing_ok=True)
    return n


def _write_lmdb(cfg: FeatureFileConfig, model, source, todo, manifest: dict) -> int:
    import lmdb
    import msgpack

    from pipeline.vlm.backbone_dir import replace_dir

    per_view = model.n_patches * model.vision_hidden * np.dtype(LMDB_DTYPE).itemsize
    map_size = 2 * per_view * sum(len(ix) for _, _, ix in todo) + (64 << 20)
    count = [0]

    def write(tmp: Path) -> None:
        env = lmdb.open(str(tmp), map_size=map_size, subdir=True, lock=True)
        try:
            for scan, vp, ix in todo:
                feats = view_features(model, source.load(scan, vp, ix).pixels, cfg.format)
                value = {b"data": feats.tobytes(), b"type": LMDB_DTYPE, b"shape": list(feats.shape)}
                with env.begin(write=True) as txn:
                    txn.put(f"{scan}_{vp}".encode("ascii"), msgpack.packb(value, use_bin_type=True))
                count[0] += len(ix)
            env.sync()
        finally:
            env.close()
        (tmp / LMDB_MARKER).write_text(json.dumps(manifest, indent=2) + "\n")

    replace_dir(Path(cfg.out), write, LMDB_MARKER)
    return count[0]
