"""Where candidate views come from: one interface over rendered views, image folders and precomputed ViT features.

Every source answers `load(scan, viewpoint, view_indices)` for the sorted unique view indices (0..35) in which a
viewpoint's candidates are seen, with either pixels (the frozen ViT still runs) or EVA-CLIP ViT patch features
(the ViT is skipped). Precomputed features are the ViT's last block output *before* its final LayerNorm, as in the
official `MP3D_eva_clip_g_can.lmdb` (the official model applies `ln_vision` to them; pipeline/vlm/backbone.py applies the
backbone's `post_layernorm`). Any unreadable or malformed input is an InputError naming the file and the key.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple, Protocol

import numpy as np

from pipeline.common.errors import InputError
from pipeline.common.jsonio import check_input_file
from pipeline.r2r.candidates import N_VIEWS, view_heading_elevation


class ViewBatch(NamedTuple):
    pixels: np.ndarray | None  # [n, H, W, 3] uint8
    vit_features: np.ndarray | None  # [n, 257, Dv] as stored (float16/float32)


class ImageSource(Protocol):
    kind: str

    def fingerprint(self) -> str: ...

    def load(self, scan: str, viewpoint: str, view_indices: Sequence[int]) -> ViewBatch: ...


RenderFn = Callable[[str, str, float, float, int, int], np.ndarray]


def _check_view_indices(view_indices: Sequence[int]) -> list[int]:
    ix = [int(i) for i in view_indices]
    if not ix or any(not 0 <= i < N_VIEWS for i in ix) or ix != sorted(set(ix)):
        raise ValueError(f"view_indices must be sorted, unique, non-empty, in 0..{N_VIEWS - 1}; got {ix}")
    return ix


def _file_stamp(path: Path) -> str:
    """Path, size and mtime: cheap identity of a large feature file (hashing ~30 GB per run is not)."""
    st = path.stat()
    return f"{path.resolve()}:{st.st_size}:{st.st_mtime_ns}"


class RendererSource:
    """Views rendered on demand: view ix at heading (ix % 12) * 30 deg, elevation (ix // 12 - 1) * 30 deg.

    `render_fn(scan, viewpoint, heading_rad, elevation_rad, width, height) -> uint8 [height, width, 3]`. The
    fingerprint uses `render_fn.fingerprint` (a string or a callable returning one) when the renderer provides
    one, else its qualified name.
    """

    kind = "renderer"

    def __init__(self, render_fn: RenderFn, width: int = 224, height: int = 168) -> None:
        if width < 1 or height < 1:
            raise ValueError(f"width and height must be >= 1, got {width}x{height}")
        self.render_fn, self.width, self.height = render_fn, width, height

    def fingerprint(self) -> str:
        fp = getattr(self.render_fn, "fingerprint", None)
        if callable(fp):
            fp = fp()
        if fp is None:
            fp = f"{getattr(self.render_fn, '__module__', '?')}.{getattr(self.render_fn, '__qualname__', '?')}"
        return f"renderer:{fp}:{self.width}x{self.height}"

    def load(self, scan: str, viewpoint: str, view_indices: Sequence[int]) -> ViewBatch:
        views = []
        for ix in _check_view_indices(view_indices):
            heading, elevation = view_heading_elevation(ix)
            img = np.asarray(self.render_fn(scan, viewpoint, heading, elevation, self.width, self.height))
            if img.shape != (self.height, self.width, 3) or img.dtype != np.uint8:
                raise InputError(
                    f"renderer {self.fingerprint()}",
                    f"view {ix} rendered as {img.dtype} {img.shape}, expected uint8 ({self.height}, {self.width}, 3)",
                    record=f"{scan}_{viewpoint}",
                )
            views.append(img)
        return ViewBatch(np.stack(views), None)


class SkyboxSource:
    """Views rendered from the raw Matterport3D skyboxes (`--images mp3d:DIR`, DIR = `v1/scans`, zips or unzipped)
    exactly as MatterSim draws them (`pipeline.mp3d`), at MatterSim's 640x480, VFOV 60 deg (DUET's and NavGPT-2's
    feature extraction settings); the ViT's preprocessing resizes them as it does any image."""

    kind = "mp3d"
    PREFIX = "mp3d:"

    def __init__(self, root: str | Path, data_dir: str | Path) -> None:
        from pipeline.mp3d.render import Camera, SkyboxRenderer

        self.root, self.data_dir = Path(root), Path(data_dir)
        self.camera = Camera()
        self._renderer = SkyboxRenderer(self.root, self.data_dir)

    def fingerprint(self) -> str:
        c = self.camera
        return f"mp3d:{self.root.resolve()}:{c.width}x{c.height}:vfov{c.vfov_deg:g}"

    def load(self, scan: str, viewpoint: str, view_indices: Sequence[int]) -> ViewBatch:
        return ViewBatch(self._renderer.views(scan, viewpoint, _check_view_indices(view_indices), self.camera), None)

    def input_sha256(self, keys: Sequence[tuple[str, str]]) -> dict[str, str]:
        """sha256 (16 hex digits) of every skybox file the viewpoints `keys` (scan, viewpoint) are rendered from."""
        from pipeline.mp3d.skybox import skybox_sha256

        out: dict[str, str] = {}
        for scan, viewpoint in sorted(set(keys)):
            out.update(skybox_sha256(self.root, scan, viewpoint))
        return out


class ImageDirSource:
    """A folder of MatterSim views: `{root}/{scan}/{viewpoint}/{view_index:02d}.jpg|png` (36 per viewpoint)."""

    kind = "image_dir"
    SUFFIXES = (".jpg", ".png", ".jpeg")

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(self.root, "image directory not found (expected {scan}/{viewpoint}/{ix:02d}.jpg|png)")

    def fingerprint(self) -> str:
        return f"image_dir:{self.root.resolve()}"

    def view_path(self, scan: str, viewpoint: str, ix: int) -> Path:
        folder = self.root / scan / viewpoint
        for suffix in self.SUFFIXES:
            p = folder / f"{ix:02d}{suffix}"
            if p.is_file():
                return p
        raise InputError(folder / f"{ix:02d}.jpg", f"view {ix} of {scan}_{viewpoint} not found (.jpg or .png)")

    def load(self, scan: str, viewpoint: str, view_indices: Sequence[int]) -> ViewBatch:
        from PIL import Image, UnidentifiedImageError

        views, first = [], None
        for ix in _check_view_indices(view_indices):
            path = self.view_path(scan, viewpoint, ix)
            try:
                with Image.open(path) as im:
                    img = np.asarray(im.convert("RGB"), dtype=np.uint8)
            except (OSError, UnidentifiedImageError, SyntaxError, ValueError) as e:
                raise InputError(path, f"unreadable image ({type(e).__name__}: {e})") from None
            if first is not None and img.shape != first:
                raise InputError(
                    path,
                    f"image is {img.shape[1]}x{img.shape[0]}, the viewpoint's first view is "
                    f"{first[1]}x{first[0]}; all views must share one size (MatterSim: 640x480)",
                )
            first = img.shape
            views.append(img)
        return ViewBatch(np.stack(views), None)


def _select_views(feats: np.ndarray, ix: list[int], path: Path, key: str) -> np.ndarray:
    """(36, 257, Dv) indexed by view index, or (len(ix), 257, Dv) ordered by sorted unique view index.

    `feats` may be an h5py dataset: only the selected views are read.
    """
    if len(feats.shape) != 3:
        raise InputError(path, f"features have shape {feats.shape}, expected (n_views, n_tokens, width)", record=key)
    if feats.shape[0] == N_VIEWS:
        return np.asarray(feats[ix])
    if feats.shape[0] == len(ix):
        return np.asarray(feats[()])
    raise InputError(
        path,
        f"holds {feats.shape[0]} views, expected {N_VIEWS} (all views) or {len(ix)} (the viewpoint's candidate views {ix})",
        record=key,
    )


class HDF5FeatureSource:
    """Precomputed ViT patch features in HDF5: dataset `{scan}_{viewpoint}` -> (n_views, 257, Dv)."""

    kind = "hdf5"

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise InputError(self.path, "HDF5 feature file not found")
        check_input_file(self.path, "an HDF5 feature file")
        self._file = None  # opened lazily, per process (dask workers receive a pickled source)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_file": None}

    def fingerprint(self) -> str:
        return f"hdf5:{_file_stamp(self.path)}"

    def load(self, scan: str, viewpoint: str, view_indices: Sequence[int]) -> ViewBatch:
        import h5py

        ix, key = _check_view_indices(view_indices), f"{scan}_{viewpoint}"
        if self._file is None:
            try:
                self._file = h5py.File(self.path, "r")
            except OSError as e:
                raise InputError(self.path, f"not a readable HDF5 file ({e})") from None
        if key not in self._file:
            raise InputError(self.path, f"no dataset '{key}' (expected one per viewpoint: '{{scan}}_{{viewpoint}}')")
        dset = self._file[key]
        if not isinstance(dset, h5py.Dataset):
            raise InputError(self.path, f"'{key}' is a group, expected a (n_views, 257, width) dataset")
        return ViewBatch(None, _select_views(dset, ix, self.path, key))


class LMDBFeatureSource:
    """The official `MP3D_eva_clip_g_can.lmdb`: key `"{scan}_{viewpoint}"`, msgpack `{data, type, shape}`.

    The value holds the features of the viewpoint's candidate views only, ordered by sorted unique view index
    (official `R2RNavgptDataset.__getitem__`). Old msgpack writers store the field names as raw bytes
    (`unpacked[b'data']`), newer ones as str: both are read.
    """

    kind = "lmdb"

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise InputError(self.path, "LMDB feature database not found")
        if not self.path.is_dir():
            check_input_file(self.path, "an LMDB feature database (a directory or its data file)")
        self._env = None

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_env": None}

    def fingerprint(self) -> str:
        data = self.path / "data.mdb" if self.path.is_dir() else self.path
        return f"lmdb:{_file_stamp(data)}"

    def load(self, scan: str, viewpoint: str, view_indices: Sequence[int]) -> ViewBatch:
        import lmdb
        import msgpack

        ix, key = _check_view_indices(view_indices), f"{scan}_{viewpoint}"
        if self._env is None:
            try:
                self._env = lmdb.open(
                    str(self.path), readonly=True, lock=False, readahead=False, subdir=self.path.is_dir()
                )
            except lmdb.Error as e:
                raise InputError(self.path, f"not a readable LMDB database ({e})") from None
        with self._env.begin() as txn:
            raw = txn.get(key.encode("utf-8"))
        if raw is None:
            raise InputError(self.path, f"no key '{key}' (expected one per viewpoint: '{{scan}}_{{viewpoint}}')")
        try:
            value = msgpack.unpackb(raw, raw=True)
            value = {(k.decode() if isinstance(k, bytes) else k): v for k, v in value.items()}
            dtype = value["type"].decode() if isinstance(value["type"], bytes) else value["type"]
            shape = tuple(int(s) for s in value["shape"])
            feats = np.frombuffer(value["data"], dtype=np.dtype(dtype))
            if feats.size != int(np.prod(shape)):
                raise InputError(
                    self.path,
                    f"value holds {feats.size} {dtype} numbers, its shape {list(shape)} needs {int(np.prod(shape))}",
                    record=key,
                    field="shape",
                )
            feats = feats.reshape(shape)
        except (KeyError, TypeError, ValueError, AttributeError, msgpack.ExtraData) as e:
            raise InputError(
                self.path, f"value is not msgpack {{data, type, shape}} features ({type(e).__name__}: {e})", record=key
            ) from None
        return ViewBatch(None, _select_views(feats, ix, self.path, key))
