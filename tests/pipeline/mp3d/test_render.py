"""SkyboxRenderer: panoramas agree with views, views agree with one another, any size and VFOV."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import LINE_EDGES, LINE_NODES, write_scan, write_skyboxes

from pipeline.common.errors import InputError
from pipeline.mp3d.render import Camera, SkyboxRenderer
from pipeline.r2r.candidates import view_heading_elevation


@pytest.fixture
def renderer(tmp_path):
    write_scan(tmp_path / "data", "line", LINE_NODES, LINE_EDGES + [("d", "x")], excluded={"x"})
    write_skyboxes(tmp_path / "scans", "line", ["a", "b", "c", "d"], face=32)
    return SkyboxRenderer(tmp_path / "scans", tmp_path / "data")


def test_panorama_pixel_is_the_centre_of_the_view_at_its_angles(renderer):
    width = 64
    pano = renderer.panorama("line", "b", heading_rad=0.5, width=width)
    assert pano.shape == (32, 64, 3)
    for i, j in [(16, 32), (5, 3), (27, 60)]:
        heading = 0.5 - np.pi + 2 * np.pi * (j + 0.5) / width
        elevation = np.pi / 2 - np.pi * (i + 0.5) / (width // 2)
        centre = renderer.view("line", "b", heading, elevation, Camera(33, 33))[16, 16]
        assert np.abs(pano[i, j].astype(int) - centre.astype(int)).max() <= 1


def test_discretised_views_equal_free_views_at_their_angles(renderer):
    cam = Camera(48, 36, 60.0)
    views = renderer.views("line", "c", [0, 13, 35], cam)
    for k, ix in enumerate([0, 13, 35]):
        assert np.array_equal(views[k], renderer.view("line", "c", *view_heading_elevation(ix), cam))


def test_wider_vfov_sees_more_of_the_same_centre(renderer):
    narrow = renderer.view("line", "a", 1.0, 0.2, Camera(41, 41, 30.0))
    wide = renderer.view("line", "a", 1.0, 0.2, Camera(41, 41, 90.0))
    assert np.array_equal(narrow[20, 20], wide[20, 20]) and not np.array_equal(narrow, wide)


def test_bad_cameras_and_viewpoints_are_refused(renderer):
    with pytest.raises(InputError, match="--size: expected width in 1..8192"):
        Camera(0, 10)
    with pytest.raises(InputError, match=r"--vfov-deg: expected a field of view in \(0, 180\)"):
        Camera(10, 10, 0.0)
    with pytest.raises(InputError, match="no included viewpoint 'x'"):
        renderer.view("line", "x", 0.0, 0.0)
