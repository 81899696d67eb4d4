"""Shared fixtures: tiny hand-made data dirs in tmp_path, and the location of ../shared/data."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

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


LINE_NODES = {"a": (0.0, 0.0, 1.5), "b": (0.0, 1.0, 1.5), "c": (0.0, 3.0, 1.5), "d": (0.0, 6.0, 1.5), "x": (5.0, 5.0, 1.5)}
LINE_EDGES = [("a", "b"), ("b", "c"), ("c", "d")]


@pytest.fixture
def line_dir(tmp_path: Path) -> Path:
    """Scan 'line': a - b - c - d along +y at 0, 1, 3, 6 m, plus excluded 'x'; one val split, one path."""
    write_scan(tmp_path, "line", LINE_NODES, LINE_EDGES + [("d", "x")], excluded={"x"})
    ann = tmp_path / "annotations"
    ann.mkdir()
    episodes = [
        {"distance": 6.0, "scan": "line", "path_id": 7, "path": ["a", "b", "c", "d"], "heading": 0.0,
         "instructions": ["walk straight to the end", "go forward six metres"]},
        {"distance": 3.0, "scan": "line", "path_id": 8, "path": ["d", "c"], "heading": 3.14, "instructions": ["turn around"]},
    ]
    (ann / "R2R_val.json").write_text(json.dumps(episodes))
    return tmp_path
