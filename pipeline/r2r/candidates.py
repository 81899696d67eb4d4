"""Navigable candidates exactly as the Matterport3D Simulator + DUET `make_candidate` compute them.

The official code renders nothing to find candidates: it sweeps the 36 discretized views (640x480, vertical FOV
60 deg) of `MatterSim` and reads `state.navigableLocations` at each (MatterSim `Simulator::populateNavigable`):

- from a camera at heading h (radians from +y, clockwise seen from above) and elevation e, a neighbour j is
  visible iff the cosine of the *horizontal* angle between its direction and the camera heading is at least
  cos(vfov * width / height / 2) = cos(40 deg) (no vertical test);
- rel_heading = atan2(cross, dot) of the horizontal offset with the camera direction, in (-pi, pi];
  rel_elevation = atan2(dz, |dxy|) - e; distance = 3-D metres;
- MatterSim does this arithmetic on float32 camera positions (`glm::vec3`): we do the same, so that values agree
  with the simulator to ~1e-7 rad, not just to double-precision geometry.

DUET then keeps, for every neighbour, the view with the strictly smallest sqrt(rel_heading^2 + rel_elevation^2)
(the first view wins ties); the candidate order is the order of first appearance during the sweep 0..35, and
within one view MatterSim sorts by the same angular distance. A candidate's absolute heading/elevation is the kept
view's heading/elevation plus the relative values (not wrapped).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from pipeline.r2r.graph import NavGraph

N_VIEWS = 36
HEADING_COUNT = 12
VIEW_STEP_RAD = math.pi * 2.0 / HEADING_COUNT  # 30 deg, as MatterSim's headingIncrement
ELEVATION_STEP_RAD = math.pi / 6.0  # MatterSim's elevationIncrement
VFOV_RAD = math.radians(60.0)
WIDTH, HEIGHT = 640, 480
COS_HALF_HFOV = math.cos(VFOV_RAD * WIDTH / HEIGHT / 2.0)


class Candidate(NamedTuple):
    viewpoint: str
    view_index: int  # 0..35, the view in which the candidate is seen
    heading_rad: float  # absolute: view heading + rel heading (not wrapped)
    elevation_rad: float  # absolute: view elevation + rel elevation
    distance_m: float  # 3-D metres between camera centres (float32 as MatterSim)


def view_heading_elevation(view_index: int) -> tuple[float, float]:
    """Heading and elevation (radians) of discretized view ix: (ix % 12) * 30 deg, (ix // 12 - 1) * 30 deg."""
    return (view_index % HEADING_COUNT) * VIEW_STEP_RAD, (view_index // HEADING_COUNT - 1) * ELEVATION_STEP_RAD


def snap_to_view(heading_rad: float, elevation_rad: float = 0.0) -> int:
    """MatterSim `setHeadingElevation` with discretized views: nearest 30 deg heading, nearest elevation row."""
    heading = math.fmod(heading_rad, math.pi * 2.0)
    while heading < 0.0:
        heading += math.pi * 2.0
    step = _lround(heading / VIEW_STEP_RAD)
    if step == HEADING_COUNT:
        step = 0
    if elevation_rad < -ELEVATION_STEP_RAD / 2.0:
        return step
    if elevation_rad > ELEVATION_STEP_RAD / 2.0:
        return step + 2 * HEADING_COUNT
    return step + HEADING_COUNT


def _lround(x: float) -> int:
    """C's lround: halves away from zero (Python's round() rounds halves to even)."""
    return int(math.floor(x + 0.5)) if x >= 0 else -int(math.floor(-x + 0.5))


_VIEWS = np.arange(N_VIEWS)
_VIEW_HEADING = (_VIEWS % HEADING_COUNT) * VIEW_STEP_RAD  # [36] float64, as MatterSim's double state->heading
_VIEW_ELEVATION = (_VIEWS // HEADING_COUNT - 1) * ELEVATION_STEP_RAD  # [36]
# camera_horizon_dir = (cos(pi/2 - h), sin(pi/2 - h)) computed in double, stored as float32
_CAM_DIR = np.stack([np.cos(np.pi / 2 - _VIEW_HEADING), np.sin(np.pi / 2 - _VIEW_HEADING)], -1).astype(np.float32)


def viewpoint_candidates(graph: NavGraph, viewpoint: str) -> list[Candidate]:
    """The DUET candidate list of one viewpoint (empty for a viewpoint without neighbours)."""
    i = graph.index[viewpoint]
    js = np.asarray(graph.neighbours[i], dtype=np.int64)
    if js.size == 0:
        return []
    pos = graph.positions.astype(np.float32)
    offset = pos[js] - pos[i]  # [K, 3] float32
    dist = np.sqrt((offset * offset).sum(-1, dtype=np.float32))  # [K] float32, glm::length
    dxy = offset[:, :2]  # [K, 2]
    len_xy = np.sqrt((dxy * dxy).sum(-1, dtype=np.float32))  # [K]
    with np.errstate(invalid="ignore", divide="ignore"):
        normed = dxy * (np.float32(1.0) / len_xy)[:, None]  # glm::normalize; NaN when straight above/below
    cam = _CAM_DIR  # [36, 2]
    cos_angle = normed @ cam.T  # [K, 36] float32
    visible = (cos_angle.astype(np.float64) >= COS_HALF_HFOV).T  # [36, K]; NaN compares False, as in C++
    cross = dxy[:, 0:1] * cam[:, 1] - dxy[:, 1:2] * cam[:, 0]  # [K, 36] float32
    dot = dxy[:, 0:1] * cam[:, 0] + dxy[:, 1:2] * cam[:, 1]
    rel_heading = np.arctan2(cross, dot).astype(np.float64).T  # [36, K]
    abs_elev = np.arctan2(offset[:, 2].astype(np.float64), len_xy.astype(np.float64))  # [K]
    rel_elevation = abs_elev[None, :] - _VIEW_ELEVATION[:, None]  # [36, K]
    ang = np.sqrt(rel_heading**2 + rel_elevation**2)  # [36, K]
    ang_vis = np.where(visible, ang, np.inf)

    seen = visible.any(0)  # [K]
    kept_view = np.argmin(ang_vis, axis=0)  # first view wins ties (strict '<' in DUET)
    first_view = np.argmax(visible, axis=0)  # sweep order 0..35
    first_ang = ang[first_view, np.arange(js.size)]
    order = sorted(np.flatnonzero(seen), key=lambda k: (first_view[k], first_ang[k], k))
    out = []
    for k in order:
        v = int(kept_view[k])
        out.append(
            Candidate(
                viewpoint=graph.viewpoints[js[k]],
                view_index=v,
                heading_rad=float(_VIEW_HEADING[v] + rel_heading[v, k]),
                elevation_rad=float(_VIEW_ELEVATION[v] + rel_elevation[v, k]),
                distance_m=float(dist[k]),
            )
        )
    return out


def scan_candidates(graph: NavGraph) -> dict[str, list[Candidate]]:
    """Candidates of every included viewpoint of a scan, keyed by viewpoint id (file order)."""
    return {vp: viewpoint_candidates(graph, vp) for vp in graph.viewpoints}


def relative_heading(heading_rad: float, agent_heading_rad: float) -> float:
    """Heading of a target relative to the agent, wrapped to (-pi, pi]."""
    d = math.fmod(heading_rad - agent_heading_rad, 2 * math.pi)
    if d <= -math.pi:
        d += 2 * math.pi
    elif d > math.pi:
        d -= 2 * math.pi
    return d


def write_scan_candidates(data_dir, scan: str, output) -> str:
    """`navgpt2 candidates`: every included viewpoint's candidates of `scan` as JSON at `output` (outside the data
    dir's connectivity/ and annotations/: `check_output_file`); returns the summary line."""
    from pipeline.common.errors import InputError
    from pipeline.common.jsonio import atomic_write_json, check_output_file
    from pipeline.r2r.datadir import DataDir

    data = DataDir(data_dir)
    check_output_file(output, (), [data.connectivity_dir, data.annotations_dir])
    if not data.has_scan(scan):
        raise InputError(data.connectivity_path(scan), f"unknown scan {scan!r}")
    cands = scan_candidates(data.graph(scan))
    fields = ("viewpoint", "view_index", "heading_rad", "elevation_rad", "distance_m")
    names = ("viewpoint", "view_index", "heading", "elevation", "distance")
    rows = {
        vp: [{n: getattr(c, f) for n, f in zip(names, fields, strict=True)} for c in cs] for vp, cs in cands.items()
    }
    atomic_write_json(output, rows)
    return f"{scan}: {len(cands)} viewpoints, {sum(map(len, cands.values()))} candidates -> {output}"
