"""Perspective views and panoramas of Matterport3D viewpoints, as MatterSim renders them, from their skyboxes.

`SkyboxRenderer(scans_dir, data_dir)` reads skyboxes from the Matterport3D `v1/scans` folder (`skybox.py`) and poses
from the data dir's connectivity files (MatterSim turns each skybox by its viewpoint's pose rotation). Views follow
MatterSim's conventions (`cubemap.py`): heading clockwise seen from above, elevation up, VFOV vertical; view index
ix is heading (ix % 12) * 30 deg, elevation (ix // 12 - 1) * 30 deg (DUET's order). The rays of a view set are
computed once per (width, height, VFOV) and shared by every viewpoint; per viewpoint only the lookup in its turned
skybox and the gather run.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from pipeline.common.errors import InputError
from pipeline.mp3d import cubemap
from pipeline.mp3d.skybox import load_skybox
from pipeline.r2r.candidates import N_VIEWS, view_heading_elevation
from pipeline.r2r.datadir import DataDir

MAX_SIDE = 8192  # pixels per side of one view


@dataclass(frozen=True)
class Camera:
    width: int = 640  # pixels (MatterSim / DUET: 640)
    height: int = 480  # pixels (MatterSim / DUET: 480)
    vfov_deg: float = 60.0  # vertical field of view (MatterSim / DUET: 60)

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= MAX_SIDE:
                raise InputError("--size", f"expected {name} in 1..{MAX_SIDE} pixels, got {v!r}")
        if not (isinstance(self.vfov_deg, (int, float)) and 0 < self.vfov_deg < 180):
            raise InputError("--vfov-deg", f"expected a field of view in (0, 180) degrees, got {self.vfov_deg!r}")

    @property
    def vfov_rad(self) -> float:
        return math.radians(self.vfov_deg)


@lru_cache(maxsize=2)
def discretized_rays(camera: Camera) -> np.ndarray:
    """[36, 3, H * W] float32 world rays of the 36 discretised views (shared by every viewpoint)."""
    angles = np.array([view_heading_elevation(ix) for ix in range(N_VIEWS)])
    return cubemap.world_rays(angles[:, 0], angles[:, 1], camera.width, camera.height, camera.vfov_rad)


CHUNK = 1 << 15  # rays per lookup-and-gather pass: its temporaries stay in the CPU caches


def render_packed(texels: np.ndarray, face_size: int, rotation: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """[N, 3] uint8 colours of world rays [3, N] in packed skybox texels (`cubemap.pack_texels`) turned by
    `rotation`, in chunks of `CHUNK` rays (the same bytes as one pass)."""
    out = np.empty((rays.shape[1], 3), np.uint8)
    for a in range(0, rays.shape[1], CHUNK):
        out[a : a + CHUNK] = cubemap.sample(texels, cubemap.cube_lookup(rays[:, a : a + CHUNK], rotation, face_size))
    return out


def render_rays(skybox: np.ndarray, rotation: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """[N, 3] uint8 colours of world rays [3, N] in a skybox image [S, 6 S, 3] turned by `rotation`."""
    return render_packed(cubemap.pack_texels(skybox), skybox.shape[0], rotation, rays)


def render_views(skybox: np.ndarray, rotation: np.ndarray, rays: np.ndarray, camera: Camera) -> np.ndarray:
    """[n, H, W, 3] uint8 views of precomputed view rays [n, 3, H * W]; the skybox is packed once."""
    texels = cubemap.pack_texels(skybox)
    out = np.empty((len(rays), camera.height, camera.width, 3), np.uint8)
    for k, r in enumerate(rays):
        out[k] = render_packed(texels, skybox.shape[0], rotation, r).reshape(out.shape[1:])
    return out


def panorama_rays(heading_rad: float, width: int) -> np.ndarray:
    """[3, width/2 * width] world rays of an equirectangular panorama centred at `heading_rad`: columns run
    heading - pi .. heading + pi left to right (turning right), rows elevation +pi/2 .. -pi/2 top to bottom."""
    height = width // 2
    headings = heading_rad - np.pi + 2 * np.pi * (np.arange(width) + 0.5) / width
    elevations = np.pi / 2 - np.pi * (np.arange(height) + 0.5) / height
    return cubemap.direction_rays(headings[None, :], elevations[:, None])


class SkyboxRenderer:
    """Views of the viewpoints of a Matterport3D scans folder, posed by a data dir's connectivity files."""

    def __init__(self, scans_dir: str | Path, data_dir: str | Path | DataDir) -> None:
        self.scans_dir = Path(scans_dir)
        if not self.scans_dir.is_dir():
            raise InputError(
                self.scans_dir, "Matterport3D scans folder not found (expected {scan}/matterport_skybox_images/)"
            )
        self.data = data_dir if isinstance(data_dir, DataDir) else DataDir(data_dir)

    def rotation(self, scan: str, viewpoint: str) -> np.ndarray:
        graph = self.data.graph(scan)
        if viewpoint not in graph.index:
            raise InputError(self.data.connectivity_path(scan), f"no included viewpoint {viewpoint!r} in scan {scan}")
        return graph.rotations[graph.index[viewpoint]]

    def skybox(self, scan: str, viewpoint: str) -> np.ndarray:
        self.rotation(scan, viewpoint)  # an unknown viewpoint is named before any file is read
        return load_skybox(self.scans_dir, scan, viewpoint)

    def views(self, scan: str, viewpoint: str, view_indices: Sequence[int], camera: Camera = Camera()) -> np.ndarray:
        """[n, H, W, 3] uint8 discretised views `view_indices` (0..35) of one viewpoint."""
        rays = discretized_rays(camera)[list(view_indices)]
        return render_views(self.skybox(scan, viewpoint), self.rotation(scan, viewpoint), rays, camera)

    def view(
        self, scan: str, viewpoint: str, heading_rad: float, elevation_rad: float, camera: Camera = Camera()
    ) -> np.ndarray:
        """[H, W, 3] uint8 view at any heading and elevation (radians)."""
        rays = cubemap.world_rays(
            np.array([heading_rad]), np.array([elevation_rad]), camera.width, camera.height, camera.vfov_rad
        )
        return render_views(self.skybox(scan, viewpoint), self.rotation(scan, viewpoint), rays, camera)[0]

    def panorama(self, scan: str, viewpoint: str, heading_rad: float = 0.0, width: int = 2048) -> np.ndarray:
        """[width/2, width, 3] uint8 equirectangular panorama centred at `heading_rad` (`panorama_rays`)."""
        if width < 2 or width % 2:
            raise InputError("--width", f"expected an even panorama width >= 2, got {width}")
        colours = render_rays(
            self.skybox(scan, viewpoint), self.rotation(scan, viewpoint), panorama_rays(heading_rad, width)
        )
        return colours.reshape(width // 2, width, 3)
