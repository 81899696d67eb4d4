"""Image sources: real MP3D views from an image folder, HDF5 and official-LMDB ViT features, bad files."""

from __future__ import annotations

import shutil

import h5py
import lmdb
import msgpack
import numpy as np
import pytest
from conftest import real_data

from pipeline.common.errors import InputError
from pipeline.store.images import HDF5FeatureSource, ImageDirSource, LMDBFeatureSource


@pytest.mark.realdata
def test_image_dir_reads_real_mp3d_views(tmp_path):
    files = sorted(real_data("mp3d_views").glob("*.png"))
    scan, vp = files[0].name.split("_")[:2]
    for ix in (3, 14):
        (tmp_path / scan / vp).mkdir(parents=True, exist_ok=True)
        shutil.copy(files[0] if ix == 3 else files[1], tmp_path / scan / vp / f"{ix:02d}.png")
    batch = ImageDirSource(tmp_path).load(scan, vp, [3, 14])
    assert batch.pixels.shape == (2, 480, 640, 3) and batch.pixels.dtype == np.uint8 and batch.vit_features is None
    assert not np.array_equal(batch.pixels[0], batch.pixels[1])
    with pytest.raises(InputError, match="view 5 of"):
        ImageDirSource(tmp_path).load(scan, vp, [5])


def _features(n: int) -> np.ndarray:
    return np.random.default_rng(n).standard_normal((n, 257, 8)).astype(np.float32)


def test_hdf5_selects_views_by_index_or_by_candidate_order(tmp_path):
    full, cand = _features(36), _features(2)
    with h5py.File(tmp_path / "f.h5", "w") as f:
        f["s_a"], f["s_b"] = full, cand
    src = HDF5FeatureSource(tmp_path / "f.h5")
    np.testing.assert_array_equal(src.load("s", "a", [4, 20]).vit_features, full[[4, 20]])
    np.testing.assert_array_equal(src.load("s", "b", [7, 30]).vit_features, cand)
    with pytest.raises(InputError, match="holds 2 views, expected 36"):
        src.load("s", "b", [1, 2, 3])
    with pytest.raises(InputError, match="no dataset 's_c'"):
        src.load("s", "c", [1])


@pytest.mark.parametrize("raw_keys", [True, False])
def test_official_lmdb_msgpack_layout(tmp_path, raw_keys):
    feats = _features(3)
    env = lmdb.open(str(tmp_path / "can.lmdb"), map_size=1 << 26)
    value = {"data": feats.tobytes(), "type": "float32", "shape": list(feats.shape)}
    if raw_keys:  # old msgpack writers: field names as bytes
        value = {k.encode(): (v.encode() if isinstance(v, str) else v) for k, v in value.items()}
    with env.begin(write=True) as txn:
        txn.put(b"scan_vp", msgpack.packb(value, use_bin_type=True))
    env.close()
    got = LMDBFeatureSource(tmp_path / "can.lmdb").load("scan", "vp", [2, 13, 25]).vit_features
    np.testing.assert_array_equal(got, feats)  # the candidate views, in sorted view-index order
    with pytest.raises(InputError, match="no key 'scan_other'"):
        LMDBFeatureSource(tmp_path / "can.lmdb").load("scan", "other", [1])
