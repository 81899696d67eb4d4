"""Per-step view thumbnails: what the agent sees from each viewpoint of a route, facing the next one.

The images come from any pixel source of `pipeline.store.units.make_source` (the `--images` values of
`extract`: `demo` renders the demo world, a folder holds MatterSim views); a renderer added there is usable here
unchanged. Each thumbnail is the discretised view (elevation 0, heading the nearest multiple of 30 deg, DUET's
view index) that looks towards the next viewpoint of the route; the last viewpoint keeps the last heading.
"""

from __future__ import annotations

import base64
import io
import math
from collections.abc import Sequence

import numpy as np

from pipeline.common.errors import InputError
from pipeline.r2r.graph import NavGraph

THUMB_WIDTH = 160


def heading_rad(graph: NavGraph, a: str, b: str) -> float:
    """MatterSim heading from viewpoint a towards b: clockwise from +y, in [0, 2 pi)."""
    d = graph.positions[graph.index[b]] - graph.positions[graph.index[a]]
    return math.atan2(d[0], d[1]) % (2 * math.pi)


def view_index_towards(heading: float) -> int:
    """The horizon view (12..23) whose heading is nearest `heading` (radians)."""
    return 12 + round(heading / math.radians(30)) % 12


def route_view_indices(graph: NavGraph, route: Sequence[str]) -> list[tuple[str, int]]:
    """(viewpoint, view index) per distinct stop of the route (repeats dropped), facing the next viewpoint."""
    vps = [v for i, v in enumerate(route) if i == 0 or v != route[i - 1]]
    out, heading = [], 0.0
    for k, vp in enumerate(vps):
        if k + 1 < len(vps):
            heading = heading_rad(graph, vp, vps[k + 1])
        out.append((vp, view_index_towards(heading)))
    return out


def png_data_uri(img: np.ndarray, width: int = THUMB_WIDTH) -> str:
    from PIL import Image

    im = Image.fromarray(img)
    im = im.resize((width, max(1, round(im.height * width / im.width))))
    buf = io.BytesIO()
    im.save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


class StepViews:
    """Thumbnails of routes from an image source (`make_source(images, data_dir)`), each view loaded once."""

    def __init__(self, source, option: str = "--views") -> None:
        self.source, self.option = source, option
        self._cache: dict[tuple[str, str, int], str] = {}

    def thumbnail(self, scan: str, viewpoint: str, view_index: int) -> str:
        key = (scan, viewpoint, view_index)
        if key not in self._cache:
            batch = self.source.load(scan, viewpoint, [view_index])
            if batch.pixels is None:
                raise InputError(
                    self.option, f"{self.source.kind} holds ViT features, not images; give 'demo' or a view-image dir"
                )
            self._cache[key] = png_data_uri(batch.pixels[0])
        return self._cache[key]

    def route(self, graph: NavGraph, route: Sequence[str]) -> list[tuple[str, str]]:
        return [(vp, self.thumbnail(graph.scan, vp, ix)) for vp, ix in route_view_indices(graph, route)]
