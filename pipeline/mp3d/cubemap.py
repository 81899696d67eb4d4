"""MatterSim's skybox rendering as pure numpy: camera rays, the cube-map lookup and bilinear sampling.

Follows the Matterport3D Simulator (peteanderson80/Matterport3DSimulator, commit 589d091): `Simulator::renderScene`
turns the cube by the viewpoint's pose rotation and looks through `rotX(-pi/2 + elevation) * rotZ(pi + heading)`
with `glm::perspective(vfov, width / height)`; the shaders (`src/lib/vertex.sh`, `fragment.sh`) sample
`textureCube(cubemap, vertex)`, so a pixel's colour is the cube map at its ray's direction in the skybox frame;
`NavGraph::loadCubemapTextures` samples bilinearly (`GL_LINEAR`, no mipmaps, `GL_CLAMP_TO_EDGE`, no seamless
filtering) and `glReadPixels` returns the framebuffer bottom row first. Face selection and (s, t) follow the OpenGL
4.5 specification, section 8.13 (table 8.19). The bilinear weights are 8-bit fixed point, as in Mesa's llvmpipe
(the renderer of the reference images) and GPU texture units; the lookup is float32, as in the shaders.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

FACE_BLOCK = np.array([2, 4, 0, 5, 1, 3])  # GL faces +X, -X, +Y, -Y, +Z, -Z -> column block of the skybox image
FRACTION_BITS = 8  # sub-texel precision of the bilinear weights
ONE = 1 << FRACTION_BITS
LANES = np.uint64(16)  # texels packed as R | G << 16 | B << 32, so one uint64 product blends 3 channels
RB_MASK = np.uint64(0x0000FFFF0000FFFF)
HALF = np.uint64(1 << (2 * FRACTION_BITS - 1))


class Lookup(NamedTuple):
    """Where each output pixel reads the skybox image ([S, 6 S] texels, MatterSim's `_skybox_small.jpg` layout):
    the flat texel index of the 4 bilinear taps and the 8-bit fractions between them."""

    index: np.ndarray  # [4, N] intp: taps (y0, x0), (y0, x1), (y1, x0), (y1, x1)
    fx: np.ndarray  # [N] uint64 in 0..255: weight of the x1 taps, in 1/256
    fy: np.ndarray  # [N] uint64 in 0..255: weight of the y1 taps


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def view_rotation(heading_rad: float, elevation_rad: float) -> np.ndarray:
    """MatterSim's View matrix (world -> camera, 3x3): rotX(-pi/2 + elevation) * rotZ(pi + heading)."""
    return rot_x(-np.pi / 2 + elevation_rad) @ rot_z(np.pi + heading_rad)


def camera_rays(width: int, height: int, vfov_rad: float) -> np.ndarray:
    """[H, W, 3] float64 camera-frame ray of each pixel centre (GL camera: -z forward, y up), in the row order
    MatterSim returns: `glReadPixels` reads the framebuffer bottom-up, so row 0 is the bottom of GL's view."""
    t = np.tan(vfov_rad / 2)
    x = (2 * (np.arange(width) + 0.5) / width - 1) * t * (width / height)
    y = (2 * (np.arange(height) + 0.5) / height - 1) * t
    rays = np.empty((height, width, 3))
    rays[..., 0], rays[..., 1], rays[..., 2] = x[None, :], y[:, None], -1.0
    return rays


def world_rays(
    headings_rad: np.ndarray, elevations_rad: np.ndarray, width: int, height: int, vfov_rad: float
) -> np.ndarray:
    """[n, 3, H * W] float32 ray of every pixel of n views in MatterSim's world frame (View^-1 of the camera
    rays), components first: what views of one size and VFOV share, computed once per view set."""
    cam = camera_rays(width, height, vfov_rad).reshape(-1, 3).T.astype(np.float32)  # [3, H * W]
    out = np.empty((len(headings_rad), 3, width * height), np.float32)
    for k, (h, e) in enumerate(zip(headings_rad, elevations_rad, strict=True)):
        np.matmul(view_rotation(float(h), float(e)).T.astype(np.float32), cam, out=out[k])  # V^T r
    return out


def direction_rays(headings_rad: np.ndarray, elevations_rad: np.ndarray) -> np.ndarray:
    """[3, N] float32 world ray at the centre of a view at each (heading, elevation) (flattened): minus row 2 of
    the View matrix, (-sin h cos e, -cos h cos e, -sin e). The panorama's rays."""
    h, e = np.broadcast_arrays(np.asarray(headings_rad, np.float64), np.asarray(elevations_rad, np.float64))
    h, e = h.ravel(), e.ravel()
    return np.stack([-np.sin(h) * np.cos(e), -np.cos(h) * np.cos(e), -np.sin(e)]).astype(np.float32)


def cube_lookup(rays: np.ndarray, rotation: np.ndarray, face_size: int) -> Lookup:
    """Bilinear taps of world rays ([3, N] float32) in a skybox of 6 faces of `face_size` texels turned by the
    viewpoint's pose `rotation` (camera-to-world 3x3; a ray r reads the cube map at rotation^T r)."""
    rx, ry, rz = rotation.T.astype(np.float32) @ rays  # [3, N] skybox-frame rays (one float32 GEMM)
    ax, ay, az = np.abs(rx), np.abs(ry), np.abs(rz)
    is_x = (ax >= ay) & (ax >= az)  # major axis; ties: x, then y, then z
    is_y = ~is_x & (ay >= az)
    ma = np.maximum(np.maximum(ax, ay), az)
    neg = np.where(is_x, rx < 0, np.where(is_y, ry < 0, rz < 0))
    code = (is_x.view(np.uint8) << 2) | (is_y.view(np.uint8) << 1) | neg.view(np.uint8)  # 0..5
    # (sc, tc), OpenGL 4.5 table 8.19: +X (-rz, -ry), -X (rz, -ry), +Y (rx, rz), -Y (rx, -rz), +Z (rx, -ry),
    # -Z (-rx, -ry); by code: +Z, -Z, +Y, -Y, +X, -X
    sc = np.where(is_x, np.where(neg, rz, -rz), np.where(is_y | ~neg, rx, -rx))
    tc = np.where(is_y, np.where(neg, -rz, rz), -ry)
    scale = np.float32(face_size / 2 * ONE)
    inv = scale / ma
    offset = np.float32((face_size / 2 - 0.5) * ONE)
    u = np.rint(sc * inv + offset).astype(np.int32)  # texel x in fixed point: ((sc / ma + 1) / 2 * S - 0.5) * 256
    v = np.rint(tc * inv + offset).astype(np.int32)
    x0, y0 = u >> FRACTION_BITS, v >> FRACTION_BITS
    last = face_size - 1
    col = (FACE_BLOCK[[4, 5, 2, 3, 0, 1]] * face_size).astype(np.int32)[code]  # the face's column block
    xa, xb = np.clip(x0, 0, last), np.clip(x0 + 1, 0, last)  # GL_CLAMP_TO_EDGE, per face
    xa += col
    xb += col
    stride = 6 * face_size
    ya, yb = np.clip(y0, 0, last), np.clip(y0 + 1, 0, last)
    ya *= stride
    yb *= stride
    index = np.empty((4, len(u)), np.intp)
    for k, (y, x) in enumerate(((ya, xa), (ya, xb), (yb, xa), (yb, xb))):
        np.add(y, x, out=index[k], dtype=np.intp)
    mask = ONE - 1
    return Lookup(index, (u & mask).astype(np.uint64), (v & mask).astype(np.uint64))


def pack_texels(image: np.ndarray) -> np.ndarray:
    """[S * 6S] uint64: an [S, 6S, 3] uint8 skybox image with each texel's channels in 16-bit lanes."""
    px = image.reshape(-1, 3).astype(np.uint64)
    return px[:, 0] | (px[:, 1] << LANES) | (px[:, 2] << (LANES + LANES))


def sample(texels: np.ndarray, lookup: Lookup) -> np.ndarray:
    """[N, 3] uint8: the bilinear blend of packed `texels` (`pack_texels`) at the lookup's taps, sum(c * w) / 2**16
    rounded to nearest, exact in integers (each lane of a uint64 product holds one channel)."""
    one = np.uint64(ONE)
    fx, fy = lookup.fx, lookup.fy
    gx = one - fx
    top = np.take(texels, lookup.index[0]) * gx + np.take(texels, lookup.index[1]) * fx  # lanes <= 255 * 256
    bot = np.take(texels, lookup.index[2]) * gx + np.take(texels, lookup.index[3]) * fx
    gy = one - fy
    rb = (top & RB_MASK) * gy + (bot & RB_MASK) * fy + (HALF | (HALF << np.uint64(32)))  # R, B in 32-bit lanes
    g = ((top >> LANES) & np.uint64(0xFFFF)) * gy + ((bot >> LANES) & np.uint64(0xFFFF)) * fy + HALF
    out = np.empty((len(fx), 3), np.uint8)
    shift = np.uint64(2 * FRACTION_BITS)
    out[:, 0] = rb >> shift
    out[:, 1] = g >> shift
    out[:, 2] = rb >> (shift + np.uint64(32))
    return out
