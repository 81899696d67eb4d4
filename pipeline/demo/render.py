"""A numpy first-person renderer of demo worlds, usable as `pipeline.store.images.RendererSource(DemoRenderer(dir))`.

Pinhole camera at the viewpoint's pose centre, vertical FOV 60 deg (as MatterSim), heading clockwise from +y,
elevation positive up. Flat colours per room type and object, darkened by face orientation and distance:
the views carry coarse, colourful layout, which is what a small patch encoder keeps.

Speed: rays are cast on a grid `scale` (default 2) times coarser than the output and pixels repeated; per
viewpoint the primitives are culled to rooms within 5 doorways (`nearby_rooms`) and to faces that look at the
camera, and per vertical strip of a view (4 per view) to those whose horizontal arc overlaps the strip. The face
and arc culls are exact (pixel for pixel the same render); the room cull is not quite: a room more than 5
doorways away, seen through a line of open doors, is left out. It is part of what `RENDER_VERSION`
"demo-render-1" names, so it stays.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np

from pipeline.common.jsonio import read_json
from pipeline.demo.geometry import FAR_M, Scene, build_scene, cast, nearby_rooms

RENDER_VERSION = "demo-render-1"
VFOV_RAD = math.radians(60.0)
STRIPS = 4  # vertical strips per view, each culled to its own horizontal arc


def camera_rays(heading_rad: float, elevation_rad: float, width: int, height: int) -> np.ndarray:
    """[height * width, 3] float32 ray directions, row-major from the top-left pixel."""
    f = (height / 2) / math.tan(VFOV_RAD / 2)
    sh, ch, se, ce = (
        math.sin(heading_rad),
        math.cos(heading_rad),
        math.sin(elevation_rad),
        math.cos(elevation_rad),
    )
    fwd = np.array([sh * ce, ch * ce, se], dtype=np.float32)
    right = np.array([ch, -sh, 0.0], dtype=np.float32)
    up = np.array([-sh * se, -ch * se, ce], dtype=np.float32)
    u = np.arange(width, dtype=np.float32) + 0.5 - width / 2
    v = height / 2 - (np.arange(height, dtype=np.float32) + 0.5)
    dirs = f * fwd + u[None, :, None] * right + v[:, None, None] * up  # [H, W, 3]
    return dirs.reshape(-1, 3)


def shade(t: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """Distance darkening: 100% at the camera down to 60% at 15 m; misses are black."""
    fade = 1.0 - 0.4 * np.clip(t / 15.0, 0.0, 1.0)
    out = rgb * fade[:, None]
    out[t >= FAR_M] = 0
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


class DemoRenderer:
    """`render(scan, viewpoint, heading_rad, elevation_rad, width, height) -> uint8 [height, width, 3]`."""

    def __init__(self, data_dir: str | Path, scale: int = 2) -> None:
        if scale < 1:
            raise ValueError(f"scale must be >= 1, got {scale}")
        self.data_dir = Path(data_dir)
        self.scale = scale  # rays are cast on a grid `scale` times coarser, then each pixel is repeated
        self._worlds: dict[str, tuple[dict, Scene, dict[str, np.ndarray]]] = {}
        self._fingerprint: str | None = None
        self._local: dict[tuple[str, str], tuple[Scene, list]] = {}

    def world(self, scan: str) -> tuple[dict, Scene, dict[str, np.ndarray]]:
        if scan not in self._worlds:
            world = read_json(self.data_dir / "world" / f"{scan}.json")
            eyes = {vp["id"]: np.asarray(vp["position"], dtype=np.float32) for vp in world["viewpoints"]}
            for rec in read_json(self.data_dir / "connectivity" / f"{scan}_connectivity.json"):
                p = rec["pose"]
                eyes[rec["image_id"]] = np.array([p[3], p[7], p[11]], dtype=np.float32)
            self._worlds[scan] = (world, build_scene(world), eyes)
        return self._worlds[scan]

    def local_scene(self, scan: str, viewpoint: str) -> tuple[Scene, list]:
        """The primitives a camera at the viewpoint can see (rooms 5 doorways away, front faces), and their
        horizontal arcs seen from it (`Scene.spans`)."""
        key = (scan, viewpoint)
        if key not in self._local:
            world, scene, eyes = self.world(scan)
            vp = next(v for v in world["viewpoints"] if v["id"] == viewpoint)
            rooms = [vp["room"]] if vp["room"] is not None else world["doors"][vp["door"]]["rooms"]
            local = scene.subset(nearby_rooms(world, rooms), eyes[viewpoint])
            self._local[key] = (local, local.spans(eyes[viewpoint]))
        return self._local[key]

    def fingerprint(self) -> str:
        if self._fingerprint is None:
            h = hashlib.sha256()
            for p in sorted((self.data_dir / "world").glob("*.json")):
                h.update(p.name.encode())
                h.update(p.read_bytes())
            self._fingerprint = f"{RENDER_VERSION}:scale{self.scale}:{h.hexdigest()[:16]}"
        return self._fingerprint

    def render(
        self, scan: str, viewpoint: str, heading_rad: float, elevation_rad: float, width: int, height: int
    ) -> np.ndarray:
        eye = self.world(scan)[2][viewpoint]
        s = self.scale
        w, h = -(-width // s), -(-height // s)
        rays = camera_rays(heading_rad, elevation_rad, w, h).reshape(h, w, 3)
        local, spans = self.local_scene(scan, viewpoint)
        t, rgb = np.empty((h, w), np.float32), np.empty((h, w, 3), np.float32)
        # vertical strips, each cast against the primitives its own arc overlaps (exact, as the per-view cull: a
        # ray's hit does not depend on the other rays): 4 strips render ~30% faster than one cast per view
        cols = np.linspace(0, w, min(STRIPS, w) + 1).round().astype(int)
        for a, b in zip(cols[:-1], cols[1:], strict=True):
            edge = rays[:, [a, b - 1]].reshape(-1, 3)  # a strip's outer columns bound its horizontal arc
            rel = (np.arctan2(edge[:, 0], edge[:, 1]) - heading_rad + np.pi) % (2 * np.pi) - np.pi
            lo, hi = float(rel.min()), float(rel.max())
            mid_rad, half_width_rad = heading_rad + (lo + hi) / 2, (hi - lo) / 2 + 0.02
            scene = local if max(-lo, hi) >= np.pi / 2 else local.in_view(spans, mid_rad, half_width_rad)
            ts, rs, _ = cast(scene, eye, np.ascontiguousarray(rays[:, a:b]).reshape(-1, 3))
            t[:, a:b], rgb[:, a:b] = ts.reshape(h, b - a), rs.reshape(h, b - a, 3)
        img = shade(t.reshape(-1), rgb.reshape(-1, 3)).reshape(h, w, 3)
        if s > 1:
            img = np.repeat(np.repeat(img, s, axis=0), s, axis=1)[:height, :width]
        return np.ascontiguousarray(img)

    __call__ = render
