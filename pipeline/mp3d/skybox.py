"""Read a viewpoint's skybox from the Matterport3D download (`v1/scans`), unzipped or straight from its zip.

A skybox is six square faces side by side, `[S, 6 S, 3]` uint8 RGB, face k in column block k (MatterSim's
`{viewpoint}_skybox_small.jpg`). Per scan folder `{root}/{scan}/`, in this order of preference:
1. `matterport_skybox_images/{viewpoint}_skybox_small.jpg`: the file MatterSim reads (`scripts/downsize_skybox.py`
   writes it: the six faces at 512 x 512, side by side);
2. `matterport_skybox_images/{viewpoint}_skybox{0..5}_sami.jpg`: the six faces of the raw download;
3. `matterport_skybox_images.zip` holding either of the above (any folder prefix inside the zip).
Faces of 1024 x 1024 (the raw download) are halved by a 2 x 2 mean rounded half up, as `downsize_skybox.py`'s
`cv2.resize(INTER_AREA)` does at an exact factor 2, so the renderer samples what MatterSim samples (up to the JPEG
re-encoding that script adds). JPEGs decode as libjpeg's defaults (Pillow; bit-identical to MatterSim's OpenCV
on these files). Any unreadable, truncated or misshapen input is an InputError naming the file.
"""

from __future__ import annotations

import hashlib
import io
import zipfile
from functools import lru_cache
from pathlib import Path
from typing import NamedTuple

import numpy as np

from pipeline.common.errors import InputError

SKYBOX_DIR, SKYBOX_ZIP = "matterport_skybox_images", "matterport_skybox_images.zip"
SMALL_FACE = 512  # MatterSim's face size (downsize_skybox.py)


class SkyboxFile(NamedTuple):
    """One file a skybox is read from: a path, or a member of a zip (`member` set)."""

    path: Path
    member: str | None = None

    def label(self) -> str:
        return f"{self.path}:{self.member}" if self.member else str(self.path)

    def read_bytes(self) -> bytes:
        if self.member is None:
            try:
                return self.path.read_bytes()
            except OSError as e:
                raise InputError(self.path, f"unreadable skybox image ({e.strerror or e})") from None
        with _open_zip(self.path) as zf:
            return zf.read(self.member)


def _open_zip(path: Path) -> zipfile.ZipFile:
    try:
        return zipfile.ZipFile(path)
    except (OSError, zipfile.BadZipFile) as e:
        raise InputError(path, f"not a readable zip of skybox images ({e})") from None


@lru_cache(maxsize=8)
def _zip_members(path: Path, stamp: tuple[int, int]) -> dict[str, str]:
    """Base name -> member name of a skybox zip (read once per zip and version of it)."""
    with _open_zip(path) as zf:
        return {Path(n).name: n for n in zf.namelist() if not n.endswith("/")}


def skybox_files(root: str | Path, scan: str, viewpoint: str) -> list[SkyboxFile]:
    """The file(s) holding `viewpoint`'s skybox: one combined image or six faces (module docstring order)."""
    scan_dir = Path(root) / scan
    folder = scan_dir / SKYBOX_DIR
    small = f"{viewpoint}_skybox_small.jpg"
    faces = [f"{viewpoint}_skybox{k}_sami.jpg" for k in range(6)]
    if folder.is_dir():
        if (folder / small).is_file():
            return [SkyboxFile(folder / small)]
        if all((folder / f).is_file() for f in faces):
            return [SkyboxFile(folder / f) for f in faces]
    zpath = scan_dir / SKYBOX_ZIP
    if zpath.is_file():
        st = zpath.stat()
        members = _zip_members(zpath, (st.st_mtime_ns, st.st_size))
        if small in members:
            return [SkyboxFile(zpath, members[small])]
        if all(f in members for f in faces):
            return [SkyboxFile(zpath, members[f]) for f in faces]
        raise InputError(zpath, f"no skybox of viewpoint {viewpoint} ({small} or {faces[0][:-10]}{{0..5}}_sami.jpg)")
    if not scan_dir.is_dir():
        raise InputError(
            scan_dir, f"no folder for scan {scan} (expected {{scans dir}}/{scan}/{SKYBOX_DIR}/ or /{SKYBOX_ZIP})"
        )
    if not folder.is_dir():
        raise InputError(scan_dir, f"holds neither {SKYBOX_DIR}/ nor {SKYBOX_ZIP} (download matterport_skybox_images)")
    raise InputError(folder / small, f"no skybox of viewpoint {viewpoint} ({small} or six _skybox{{0..5}}_sami.jpg)")


def decode_rgb(data: bytes, where: str) -> np.ndarray:
    """[H, W, 3] uint8 RGB of an encoded image; a truncated or corrupt file is an InputError naming `where`."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            return np.asarray(im.convert("RGB"), dtype=np.uint8)
    except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as e:
        raise InputError(where, f"unreadable skybox JPEG ({type(e).__name__}: {e})") from None


def halve(face: np.ndarray) -> np.ndarray:
    """[S/2, S/2, 3]: 2 x 2 means rounded half up, `(a + b + c + d + 2) >> 2` (OpenCV INTER_AREA at factor 2)."""
    f = face.astype(np.uint16)
    s = f[0::2, 0::2] + f[0::2, 1::2] + f[1::2, 0::2] + f[1::2, 1::2] + 2
    return (s >> 2).astype(np.uint8)


def load_skybox(root: str | Path, scan: str, viewpoint: str) -> np.ndarray:
    """[S, 6 S, 3] uint8 RGB skybox of a viewpoint, faces side by side in MatterSim's block order."""
    files = skybox_files(root, scan, viewpoint)
    if len(files) == 1:
        image = decode_rgb(files[0].read_bytes(), files[0].label())
        h, w = image.shape[:2]
        if w != 6 * h:
            raise InputError(
                files[0].label(), f"skybox image is {w}x{h}, expected six square faces side by side (6S x S)"
            )
        return image if h != 2 * SMALL_FACE else np.concatenate([halve(f) for f in np.split(image, 6, axis=1)], 1)
    faces: list[np.ndarray] = []
    for f in files:
        face = decode_rgb(f.read_bytes(), f.label())
        if face.shape[0] != face.shape[1] or (faces and face.shape != faces[0].shape):
            want = f"{faces[0].shape[1]}x{faces[0].shape[0]} like face 0" if faces else "square"
            raise InputError(f.label(), f"skybox face is {face.shape[1]}x{face.shape[0]}, expected {want}")
        faces.append(face)
    if faces[0].shape[0] == 2 * SMALL_FACE:
        faces = [halve(f) for f in faces]
    return np.concatenate(faces, axis=1)


def skybox_sha256(root: str | Path, scan: str, viewpoint: str) -> dict[str, str]:
    """sha256 (first 16 hex digits) of each file a viewpoint's skybox is read from, keyed by its path relative to
    `root` (a zip member as `ZIP:MEMBER`)."""
    root = Path(root)
    out = {}
    for f in skybox_files(root, scan, viewpoint):
        rel = f.path.relative_to(root).as_posix()
        out[f"{rel}:{f.member}" if f.member else rel] = hashlib.sha256(f.read_bytes()).hexdigest()[:16]
    return out
