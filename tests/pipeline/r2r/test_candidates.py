import math

import numpy as np
import pytest

from pipeline.r2r.candidates import (
    relative_heading,
    scan_candidates,
    snap_to_view,
    view_heading_elevation,
    viewpoint_candidates,
)
from pipeline.r2r.datadir import DataDir
from tests.conftest import real_data, write_scan

R = math.radians


@pytest.fixture
def star(tmp_path):
    """Hand-worked layout around A at (0, 0, 1.5); the file lists neighbours in the reverse of sweep order."""
    s3 = math.sqrt(3.0)
    nodes = {
        "A": (0.0, 0.0, 1.5),
        "D": (-1.0, -s3, 0.5),  # heading 210 deg, elevation atan2(-1, 2) = -26.57 deg
        "C": (2.0, 0.0, 1.5),  # heading 90 deg, level
        "E": (2 * math.sin(R(20)), 2 * math.cos(R(20)), 1.5),  # heading 20 deg, level
        "B": (0.0, 2.0, 1.5),  # heading 0 deg, level
    }
    write_scan(tmp_path, "star", nodes, [("A", v) for v in "DCEB"])
    return DataDir(tmp_path).graph("star")


def test_hand_worked_candidates(star):
    cands = viewpoint_candidates(star, "A")
    # first appearance in the sweep: B and E in view 0 (B closer: 30 vs 36 deg), C in view 2, D in view 6
    assert [c.viewpoint for c in cands] == ["B", "E", "C", "D"]
    # kept view = smallest angular distance: B straight ahead (12), E in the 30-deg view (13), C east (15),
    # D at 210 deg in the downward row (7: rel elevation +3.4 deg beats -26.6 deg at level)
    assert [c.view_index for c in cands] == [12, 13, 15, 7]
    got = {c.viewpoint: c for c in cands}
    assert got["B"].heading_rad == pytest.approx(0.0, abs=1e-6)
    assert got["E"].heading_rad == pytest.approx(R(20), abs=1e-6)
    assert got["C"].heading_rad == pytest.approx(R(90), abs=1e-6)
    assert got["D"].heading_rad == pytest.approx(R(210), abs=1e-6)
    assert got["D"].elevation_rad == pytest.approx(math.atan2(-1.0, 2.0), abs=1e-6)
    assert got["C"].distance_m == pytest.approx(2.0, abs=1e-6)
    assert got["D"].distance_m == pytest.approx(math.sqrt(5.0), abs=1e-6)


def test_view_angles_and_snapping():
    assert view_heading_elevation(0) == (0.0, -R(30))
    h, e = view_heading_elevation(35)
    assert h == pytest.approx(R(330)) and e == pytest.approx(R(30))
    assert snap_to_view(0.053) == 12
    assert snap_to_view(R(15)) == 13  # lround: halves away from zero
    assert snap_to_view(5.529) == 23
    assert snap_to_view(R(355)) == 12
    assert snap_to_view(-R(31)) == 23
    assert snap_to_view(0.0, -R(20)) == 0 and snap_to_view(0.0, R(20)) == 24


def test_relative_heading_wraps_to_half_open_interval():
    assert relative_heading(R(350), R(10)) == pytest.approx(-R(20))
    assert relative_heading(R(10), R(350)) == pytest.approx(R(20))
    assert relative_heading(math.pi, 0.0) == pytest.approx(math.pi)
    assert relative_heading(0.0, math.pi) == pytest.approx(math.pi)


def test_isolated_viewpoint_has_no_candidates(tmp_path):
    write_scan(tmp_path, "s", {"p": (0, 0, 0), "q": (1, 0, 0)}, [])
    assert viewpoint_candidates(DataDir(tmp_path).graph("s"), "p") == []


@pytest.mark.realdata
def test_all_90_real_scans():
    data = DataDir(real_data("R2R"))
    total = empty = 0
    distinct_views = 0
    worst = 0.0
    for scan in data.scans():
        g = data.graph(scan)
        for vp, cands in scan_candidates(g).items():
            total += len(cands)
            empty += not cands
            distinct_views += len({c.view_index for c in cands})
            assert sorted(c.viewpoint for c in cands) == sorted(g.viewpoints[j] for j in g.neighbours[g.index[vp]])
            for c in cands:
                off = g.positions[g.index[c.viewpoint]] - g.positions[g.index[vp]]
                # the heading points at the target (MP3D: direction (sin h, cos h)), elevation likewise
                err_h = abs(relative_heading(c.heading_rad, math.atan2(off[0], off[1])))
                err_e = abs(c.elevation_rad - math.atan2(off[2], math.hypot(off[0], off[1])))
                if np.linalg.norm(off) > 0.5:  # float32 positions (as MatterSim) blur angles of mm-apart pairs
                    worst = max(worst, err_h, err_e)
                kept_h, kept_e = view_heading_elevation(c.view_index)
                assert abs(relative_heading(c.heading_rad, kept_h)) <= R(40) + 1e-6
                assert abs(c.elevation_rad - kept_e) <= R(90)
    assert (total, empty, distinct_views) == (42936, 8, 38794)
    assert worst < 1e-5
    assert np.isfinite(worst)
