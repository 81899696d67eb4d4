"""The cube-map lookup and bilinear sampling against hand-worked values (OpenGL 4.5 table 8.19, GL_LINEAR)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.mp3d import cubemap
from pipeline.mp3d.render import panorama_rays, render_rays


def _blocks(face: int = 4) -> np.ndarray:
    """A skybox whose block k is the constant colour (10 k, 100 + k, 200 - k)."""
    img = np.zeros((face, 6 * face, 3), np.uint8)
    for k in range(6):
        img[:, k * face : (k + 1) * face] = (10 * k, 100 + k, 200 - k)
    return img


@pytest.mark.parametrize(
    ("ray", "block"),
    [((1, 0, 0), 2), ((-1, 0, 0), 4), ((0, 1, 0), 0), ((0, -1, 0), 5), ((0, 0, 1), 1), ((0, 0, -1), 3)],
)
def test_each_axis_reads_mattersims_face_block(ray, block):
    # NavGraph::loadCubemapImages: blocks 0..5 are GL faces +Y, +Z, +X, -Z, -X, -Y
    rays = np.array(ray, np.float32).reshape(3, 1)
    out = render_rays(_blocks(), np.eye(3), rays)
    assert out.tolist() == [[10 * block, 100 + block, 200 - block]]


def test_face_coordinates_follow_the_gl_table():
    # +Z face: s = (rx / |rz| + 1) / 2, t = (-ry / |rz| + 1) / 2, texel coordinates (s S - 0.5, t S - 0.5); on a
    # 4-texel face the ray (0.25, 0.75, 1) hits s = 0.625, t = 0.125: (2, 0), the centre of row 0, column 2
    face = 4
    img = np.zeros((face, 6 * face, 3), np.uint8)
    img[0, face + 2] = (7, 8, 9)  # block 1 = +Z
    lookup = cubemap.cube_lookup(np.array([[0.25], [0.75], [1.0]], np.float32), np.eye(3), face)
    assert lookup.index[0, 0] == face + 2 and lookup.fx[0] == 0 and lookup.fy[0] == 0
    assert cubemap.sample(cubemap.pack_texels(img), lookup).tolist() == [[7, 8, 9]]


def test_bilinear_weights_and_rounding():
    # on +Z, s = 0.5 is texel x = 1.5 of 4 (halfway between columns 1 and 2); t = 0.5 between rows 1 and 2
    face = 4
    img = np.zeros((face, 6 * face, 3), np.uint8)
    img[1, face + 1], img[1, face + 2], img[2, face + 1], img[2, face + 2] = (
        (0, 0, 0),
        (255, 1, 2),
        (3, 0, 0),
        (0, 0, 0),
    )
    out = render_rays(img, np.eye(3), np.array([[0.0], [0.0], [1.0]], np.float32))
    # each tap weighs 1/4: (255 + 3) / 4 = 64.5 -> 65, 1 / 4 -> 0, 2 / 4 = 0.5 -> 1 (half up)
    assert out.tolist() == [[65, 0, 1]]


def test_clamp_to_edge_never_reads_the_next_face():
    # a ray just inside the +Z face's left edge: the taps clamp to column 0 of block 1, not block 0's last column
    face = 4
    img = _blocks(face)
    out = render_rays(img, np.eye(3), np.array([[-0.999], [0.3], [1.0]], np.float32))
    assert out.tolist() == [[10, 101, 199]]


def test_packed_sampling_equals_the_plain_integer_blend():
    rng = np.random.default_rng(3)
    face = 8
    img = rng.integers(0, 256, (face, 6 * face, 3), dtype=np.uint8)
    rays = rng.standard_normal((3, 5000)).astype(np.float32)
    lookup = cubemap.cube_lookup(rays, np.eye(3), face)
    fx, fy = lookup.fx.astype(np.int64), lookup.fy.astype(np.int64)
    w = [(256 - fx) * (256 - fy), fx * (256 - fy), (256 - fx) * fy, fx * fy]
    flat = img.reshape(-1, 3).astype(np.int64)
    want = (sum(flat[lookup.index[k]] * w[k][:, None] for k in range(4)) + 32768) >> 16
    assert np.array_equal(cubemap.sample(cubemap.pack_texels(img), lookup), want.astype(np.uint8))


def test_pose_rotation_turns_the_skybox():
    # a pose that maps skybox +X to world +Y: the world ray +Y must read the skybox's +X face (block 2)
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # camera-to-world, +X -> +Y
    out = render_rays(_blocks(), rot, np.array([[0.0], [1.0], [0.0]], np.float32))
    assert out.tolist() == [[20, 102, 198]]


def test_view_centre_ray_and_panorama_agree():
    # the centre pixel of an odd-sized view at (h, e) looks along the panorama's ray at (h, e)
    for h, e in [(0.0, 0.0), (1.0, 0.3), (4.0, -0.6)]:
        cam = cubemap.world_rays(np.array([h]), np.array([e]), 33, 33, np.pi / 3)[0][:, 16 * 33 + 16]
        np.testing.assert_allclose(cam / np.linalg.norm(cam), cubemap.direction_rays(h, e)[:, 0], atol=1e-6)
    # an 8 x 4 panorama centred at heading 1: column j at 1 - pi + (j + 0.5) pi / 4, row i at pi/2 - (i + 0.5) pi / 4
    rays = panorama_rays(1.0, 8)
    np.testing.assert_allclose(rays[:, 2 * 8 + 4], cubemap.direction_rays(1.0 + np.pi / 8, -np.pi / 8)[:, 0], atol=1e-6)


def test_heading_turns_right_and_elevation_looks_up():
    # MatterSim: heading 0 looks along -y of its world, pi/2 (turning right) along -x; elevation +pi/2 along -z
    np.testing.assert_allclose(cubemap.direction_rays(0.0, 0.0)[:, 0], [0, -1, 0], atol=1e-7)
    np.testing.assert_allclose(cubemap.direction_rays(np.pi / 2, 0.0)[:, 0], [-1, 0, 0], atol=1e-7)
    np.testing.assert_allclose(cubemap.direction_rays(0.0, np.pi / 2)[:, 0], [0, 0, -1], atol=1e-7)
