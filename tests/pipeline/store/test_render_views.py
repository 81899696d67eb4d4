"""`navgpt2 render-views`: the files hold exactly the renderer's pixels, named as MatterSim's reference renders."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
from conftest import LINE_EDGES, LINE_NODES, write_scan, write_skyboxes
from PIL import Image
from typer.testing import CliRunner

from cli import app
from pipeline.mp3d.render import Camera, SkyboxRenderer


def _run(*args: str):
    return CliRunner().invoke(app, ["render-views", *args])


@pytest.fixture
def world(tmp_path):
    """tmp/data: scan 'line' (a-b-c-d, excluded x); tmp/scans: its skyboxes; outputs go beside them."""
    write_scan(tmp_path / "data", "line", LINE_NODES, LINE_EDGES + [("d", "x")], excluded={"x"})
    write_skyboxes(tmp_path / "scans", "line", ["a", "b", "c", "d"], face=16)
    return tmp_path


def _world(root):
    return ["--data-dir", str(root / "data"), "--images", f"mp3d:{root / 'scans'}", "--scan", "line"]


def test_png_views_are_the_renderers_pixels(world):
    out = world / "views"
    r = _run(*_world(world), "--viewpoint", "b", "--out", str(out), "--size", "40x30", "--vfov-deg", "75")
    assert r.exit_code == 0, r.output
    want = SkyboxRenderer(world / "scans", world / "data").views("line", "b", range(36), Camera(40, 30, 75.0))
    for ix in range(36):
        got = np.asarray(Image.open(out / f"line_b_{ix}.png"))
        assert got.dtype == np.uint8 and np.array_equal(got, want[ix]), ix
    manifest = json.loads((out / "render_views.json").read_text())
    assert manifest["camera"] == {"width": 40, "height": 30, "vfov_deg": 75.0}
    assert list(manifest["skybox_sha256"]) == ["line/matterport_skybox_images/b_skybox_small.jpg"]
    assert len(manifest["files"]) == 36 and len(list(out.iterdir())) == 37


def test_one_view_at_a_heading_is_named_by_its_angles(world):
    out = world / "views"
    args = ["--out", str(out), "--size", "20x20", "--heading", "-0.7", "--elevation", "0.25"]
    assert _run(*_world(world), *args).exit_code == 0
    names = sorted(p.name for p in out.glob("*.png"))
    # MatterSim keeps the heading in [0, 2 pi): -0.7 -> 5.5832
    assert names == [f"line_{vp}_h5.5832_e0.2500.png" for vp in "abcd"]
    want = SkyboxRenderer(world / "scans", world / "data").view("line", "c", 2 * np.pi - 0.7, 0.25, Camera(20, 20))
    assert np.array_equal(np.asarray(Image.open(out / names[2])), want)


def test_hdf5_holds_each_viewpoints_36_views(world):
    out = world / "views.h5"
    assert _run(*_world(world), "--out", str(out), "--size", "16x12", "--format", "hdf5").exit_code == 0
    renderer = SkyboxRenderer(world / "scans", world / "data")
    with h5py.File(out) as f:
        assert sorted(f) == ["line_a", "line_b", "line_c", "line_d"]
        d = f["line_d"]
        assert d.dtype == np.uint8 and d.shape == (36, 12, 16, 3)
        assert np.array_equal(d[...], renderer.views("line", "d", range(36), Camera(16, 12)))
        assert (d.attrs["image_w"], d.attrs["image_h"], d.attrs["vfov"]) == (16, 12, 60.0)
        assert (
            "line/matterport_skybox_images/a_skybox_small.jpg"
            in json.loads(f.attrs["navgpt2_manifest"])["skybox_sha256"]
        )


def test_a_second_run_replaces_its_own_output(world):
    out = world / "views"
    assert _run(*_world(world), "--viewpoint", "a", "--out", str(out), "--size", "8x8").exit_code == 0
    assert _run(*_world(world), "--viewpoint", "c", "--out", str(out), "--size", "8x8").exit_code == 0
    assert sorted(p.name for p in out.glob("*_0.png")) == ["line_c_0.png"]


def test_panorama_is_the_renderers(world):
    out = world / "views"
    assert _run(*_world(world), "--viewpoint", "a", "--out", str(out), "--size", "32x16", "--panorama").exit_code == 0
    want = SkyboxRenderer(world / "scans", world / "data").panorama("line", "a", 0.0, 32)
    assert np.array_equal(np.asarray(Image.open(out / "line_a_pano_h0.0000.png")), want)
