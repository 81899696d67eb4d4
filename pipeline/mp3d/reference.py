"""Compare our renders with MatterSim's reference renders (`../shared/data/mattersim_render`: skyboxes, PNGs and
`views.json`, whose records give each view's scan, viewpoint, heading, elevation, index and size)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

from pipeline.common.jsonio import read_json
from pipeline.mp3d.render import Camera, SkyboxRenderer


class ViewError(NamedTuple):
    mae: float  # mean absolute difference over all channel values, 0-255 scale
    within2: float  # share of channel values that differ by at most 2
    worst: int  # largest absolute difference of any channel value
    psnr_db: float  # 10 log10(255^2 / MSE); inf where identical


def view_error(ours: np.ndarray, ref: np.ndarray) -> ViewError:
    d = np.abs(ours.astype(np.int16) - ref.astype(np.int16))
    mse = float(np.mean(d.astype(np.float64) ** 2))
    psnr = math.inf if mse == 0 else 10 * math.log10(255**2 / mse)
    return ViewError(float(d.mean()), float(np.mean(d <= 2)), int(d.max()), psnr)


def compare_reference(ref_dir: str | Path, data_dir: str | Path) -> list[tuple[dict, ViewError]]:
    """Render every view of `views.json` (the 36 of a viewpoint in one pass) and compare it with its PNG."""
    from PIL import Image

    ref_dir = Path(ref_dir)
    records = read_json(ref_dir / "views.json")["views"]
    renderer = SkyboxRenderer(ref_dir / "skyboxes", data_dir)
    out, views = [], {}
    for rec in records:
        w, h = rec["resolution"]
        cam = Camera(int(w), int(h), float(rec["vfov_deg"]))
        key = (rec["scan"], rec["viewpoint"], cam)
        if rec["view_index"] is not None:
            if key not in views:
                views[key] = renderer.views(rec["scan"], rec["viewpoint"], range(36), cam)
            ours = views[key][rec["view_index"]]
        else:
            ours = renderer.view(rec["scan"], rec["viewpoint"], rec["heading"], rec["elevation"], cam)
        with Image.open(ref_dir / rec["file"]) as im:
            ref = np.asarray(im.convert("RGB"))
        out.append((rec, view_error(ours, ref)))
    return out
