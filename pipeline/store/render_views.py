"""`navgpt2 render-views`: write MatterSim-exact views of a scan's viewpoints, rendered from the Matterport3D skyboxes,
for other tools.

Without a heading, the 36 discretised views of each viewpoint (DUET's view index order) as
`{scan}_{viewpoint}_{index}.png`; with one, the single view at that heading and elevation as
`{scan}_{viewpoint}_h{heading:.4f}_e{elevation:.4f}.png` (the names of MatterSim's reference renders); with
`--panorama`, an equirectangular panorama centred at the heading (default 0) as
`{scan}_{viewpoint}_pano_h{heading:.4f}.png` (the picture the paper's reasoning-data pipeline shows GPT-4V). PNGs are
RGB and go into the `--out` directory beside `render_views.json` (the settings and the sha256 of every skybox file
read), written whole and swapped in atomically; `--format hdf5` writes one HDF5 file instead, a uint8 dataset
[n_views, H, W, 3] per viewpoint named `{scan}_{viewpoint}` (or the single view's PNG stem), with the camera in its
attributes. Everything is checked (options, viewpoints, every skybox's existence) before the first view is drawn.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.common.errors import InputError
from pipeline.common.jsonio import check_output_file
from pipeline.mp3d.render import Camera, SkyboxRenderer
from pipeline.mp3d.skybox import skybox_files, skybox_sha256
from pipeline.r2r.candidates import N_VIEWS
from pipeline.store.images import SkyboxSource

MARKER = "render_views.json"
FORMATS = ("png", "hdf5")


@dataclass(frozen=True)
class RenderViewsConfig:
    data_dir: Path  # R2R-layout data dir: the connectivity files pose the skyboxes
    images: str  # "mp3d:" + the Matterport3D scans folder (v1/scans)
    scan: str  # scan id
    out: Path  # directory of PNGs, or the HDF5 file (--format hdf5)
    viewpoints: tuple[str, ...] = ()  # empty: every included viewpoint of the scan
    # None: the 36 discretised views; else one view per viewpoint, the heading taken modulo 2 pi as MatterSim's
    # state keeps it; the elevation is not clamped (MatterSim clamps free views to +-0.94 rad)
    heading_rad: float | None = None
    elevation_rad: float = 0.0  # with heading_rad
    camera: Camera = Camera()  # size and VFOV (MatterSim / DUET: 640x480, 60 deg)
    format: str = "png"  # png | hdf5
    panorama: bool = False  # instead: an equirectangular panorama (size W x W/2) centred at heading_rad (or 0)

    def __post_init__(self) -> None:
        if self.format not in FORMATS:
            raise InputError("--format", f"expected one of {', '.join(FORMATS)}, got {self.format!r}")
        if not self.images.startswith(SkyboxSource.PREFIX):
            raise InputError("--images", f"expected mp3d:DIR (a Matterport3D scans folder), got {self.images!r}")
        for name in ("heading_rad", "elevation_rad"):
            v = getattr(self, name)
            if v is not None and not np.isfinite(v):
                raise InputError(f"--{name.removesuffix('_rad')}", f"expected a finite angle in radians, got {v}")
        if self.heading_rad is not None:
            object.__setattr__(self, "heading_rad", float(self.heading_rad) % (2 * np.pi))
        if self.panorama:
            c = self.camera
            if c.width % 2 or c.height != c.width // 2:
                raise InputError(
                    "--size", f"a panorama is twice as wide as high (e.g. 2048x1024), got {c.width}x{c.height}"
                )
            if self.elevation_rad:
                raise InputError("--elevation", "a panorama spans every elevation; give only --heading, its centre")


def parse_size(text: str) -> tuple[int, int]:
    """'640x480' -> (640, 480); anything else is an InputError naming --size."""
    m = re.fullmatch(r"(\d{1,5})x(\d{1,5})", text.strip())
    if not m:
        raise InputError("--size", f"expected WIDTHxHEIGHT in pixels such as 640x480, got {text!r}")
    return int(m.group(1)), int(m.group(2))


def view_names(scan: str, viewpoint: str, cfg: RenderViewsConfig) -> list[str]:
    """The file stems of one viewpoint's views, in render order."""
    if cfg.panorama:
        return [f"{scan}_{viewpoint}_pano_h{cfg.heading_rad or 0.0:.4f}"]
    if cfg.heading_rad is None:
        return [f"{scan}_{viewpoint}_{ix}" for ix in range(N_VIEWS)]
    return [f"{scan}_{viewpoint}_h{cfg.heading_rad:.4f}_e{cfg.elevation_rad:.4f}"]


def _plan(cfg: RenderViewsConfig) -> tuple[SkyboxRenderer, list[str]]:
    root = Path(cfg.images[len(SkyboxSource.PREFIX) :])
    renderer = SkyboxRenderer(root, cfg.data_dir)
    graph = renderer.data.graph(cfg.scan)
    viewpoints = list(cfg.viewpoints) or list(graph.viewpoints)
    for vp in viewpoints:
        renderer.rotation(cfg.scan, vp)  # an unknown or excluded viewpoint names the connectivity file
        skybox_files(root, cfg.scan, vp)  # a missing skybox names its file before anything is drawn
    if len(set(viewpoints)) != len(viewpoints):
        raise InputError("--viewpoint", "a viewpoint is given twice")
    return renderer, viewpoints


def _render(renderer: SkyboxRenderer, cfg: RenderViewsConfig, vp: str) -> np.ndarray:
    if cfg.panorama:
        return renderer.panorama(cfg.scan, vp, cfg.heading_rad or 0.0, cfg.camera.width)[None]
    if cfg.heading_rad is None:
        return renderer.views(cfg.scan, vp, range(N_VIEWS), cfg.camera)
    return renderer.view(cfg.scan, vp, cfg.heading_rad, cfg.elevation_rad, cfg.camera)[None]


def _manifest(cfg: RenderViewsConfig, renderer: SkyboxRenderer, viewpoints: list[str], files: list[str]) -> dict:
    sha: dict[str, str] = {}
    for vp in viewpoints:
        sha.update(skybox_sha256(renderer.scans_dir, cfg.scan, vp))
    c = cfg.camera
    return {
        "command": "navgpt2 render-views",
        "images": cfg.images,
        "scan": cfg.scan,
        "camera": {"width": c.width, "height": c.height, "vfov_deg": c.vfov_deg},
        "panorama": cfg.panorama,
        "heading_rad": cfg.heading_rad,
        "elevation_rad": cfg.elevation_rad if cfg.heading_rad is not None else None,
        "channel_order": "RGB",
        "skybox_sha256": sha,
        "files": files,
    }


def render_views_job(cfg: RenderViewsConfig) -> str:
    """Render and write the views of `cfg`; returns a one-line summary."""
    data_root = Path(cfg.data_dir)
    scans_root = Path(cfg.images[len(SkyboxSource.PREFIX) :])
    if cfg.format == "png":
        from pipeline.vlm.backbone_dir import check_out_dir

        check_out_dir(cfg.out, MARKER, [data_root, scans_root])
    else:
        check_output_file(cfg.out, input_dirs=[data_root, scans_root])
    renderer, viewpoints = _plan(cfg)
    write = _write_png if cfg.format == "png" else _write_hdf5
    n = write(cfg, renderer, viewpoints)
    return f"render-views: {n} views of {len(viewpoints)} viewpoints of {cfg.scan} -> {cfg.out}"


def _write_png(cfg: RenderViewsConfig, renderer: SkyboxRenderer, viewpoints: list[str]) -> int:
    from PIL import Image

    from pipeline.vlm.backbone_dir import replace_dir

    files: list[str] = []

    def write(tmp: Path) -> None:
        for vp in viewpoints:
            for name, img in zip(view_names(cfg.scan, vp, cfg), _render(renderer, cfg, vp), strict=True):
                Image.fromarray(img).save(tmp / f"{name}.png", compress_level=1)
                files.append(f"{name}.png")
        (tmp / MARKER).write_text(json.dumps(_manifest(cfg, renderer, viewpoints, files), indent=2) + "\n")

    replace_dir(Path(cfg.out), write, MARKER)
    return len(files)


def _write_hdf5(cfg: RenderViewsConfig, renderer: SkyboxRenderer, viewpoints: list[str]) -> int:
    import h5py

    out = Path(cfg.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    os.close(fd)
    n = 0
    try:
        with h5py.File(tmp, "w") as f:
            for vp in viewpoints:
                views = _render(renderer, cfg, vp)
                one = cfg.heading_rad is not None or cfg.panorama
                key = view_names(cfg.scan, vp, cfg)[0] if one else f"{cfg.scan}_{vp}"
                d = f.create_dataset(key, data=views, dtype=np.uint8)  # [n, H, W, 3] RGB
                d.attrs.update(scanId=cfg.scan, viewpointId=vp, image_w=cfg.camera.width, image_h=cfg.camera.height)
                d.attrs["vfov"] = cfg.camera.vfov_deg
                n += len(views)
            f.attrs["navgpt2_manifest"] = json.dumps(_manifest(cfg, renderer, viewpoints, []))
        check_output_file(out)
        os.replace(tmp, out)
    finally:
        Path(tmp).unlink(missing_ok=True)
    return n
