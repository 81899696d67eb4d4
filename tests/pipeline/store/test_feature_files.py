"""`navgpt2 extract-features`: DUET's HDF5 and NavGPT-2's LMDB, read back bit-exact, in the official layouts."""

from __future__ import annotations

import json

import h5py
import lmdb
import msgpack
import numpy as np
import pytest
from conftest import LINE_EDGES, LINE_NODES, write_scan, write_skyboxes
from typer.testing import CliRunner

from cli import app
from pipeline.r2r.candidates import viewpoint_candidates
from pipeline.r2r.datadir import DataDir
from pipeline.store.feature_files import read_duet_hdf5, view_features
from pipeline.store.images import LMDBFeatureSource, SkyboxSource


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("mp3d")
    write_scan(root / "data", "line", LINE_NODES, LINE_EDGES + [("d", "x")], excluded={"x"})
    write_skyboxes(root / "scans", "line", ["a", "b", "c", "d"], face=16, layout="zip")
    return root


def _extract(world, backbone, fmt: str, out):
    args = ["extract-features", "--data-dir", str(world / "data"), "--images", f"mp3d:{world / 'scans'}"]
    r = CliRunner().invoke(app, [*args, "--backbone", str(backbone), "--format", fmt, "--out", str(out)])
    assert r.exit_code == 0, r.output


def _model(backbone):
    from pipeline.vlm.backbone import FrozenVLM

    return FrozenVLM.load(backbone)


def test_duet_hdf5_round_trip_and_layout(world, tiny_backbone):
    out = world / "feats.h5"
    _extract(world, tiny_backbone, "duet-hdf5", out)
    model, source = _model(tiny_backbone), SkyboxSource(world / "scans", world / "data")
    with h5py.File(out) as f:
        assert sorted(f) == ["line_a", "line_b", "line_c", "line_d"]  # one dataset per included viewpoint
        d = f["line_b"]
        assert d.shape == (36, model.vision_hidden) and d.dtype == np.float64 and d.compression == "gzip"
        assert dict(d.attrs) == {"scanId": "line", "viewpointId": "b", "image_w": 640, "image_h": 480, "vfov": 60.0}
    want = view_features(model, source.load("line", "b", range(36)).pixels, "duet-hdf5").astype(np.float32)
    got = read_duet_hdf5(out, "line", "b", model.vision_hidden)  # DUET's read: [:, :D].astype(float32)
    assert got.dtype == np.float32 and np.array_equal(got, want)


def test_navgpt2_lmdb_round_trip_and_layout(world, tiny_backbone):
    out = world / "feats.lmdb"
    _extract(world, tiny_backbone, "navgpt2-lmdb", out)
    model, source = _model(tiny_backbone), SkyboxSource(world / "scans", world / "data")
    graph = DataDir(world / "data").graph("line")
    env = lmdb.open(str(out), readonly=True, lock=False)
    with env.begin() as txn:
        keys = sorted(k.decode() for k, _ in txn.cursor())
        value = msgpack.unpackb(txn.get(b"line_c"))  # the official readers' call, msgpack's default raw=False
    env.close()
    assert keys == ["line_a", "line_b", "line_c", "line_d"]
    ix = sorted({c.view_index for c in viewpoint_candidates(graph, "c")})
    assert value[b"type"] == "float16" and value[b"shape"] == [len(ix), model.n_patches, model.vision_hidden]
    ft = np.frombuffer(value[b"data"], dtype=value[b"type"]).reshape(value[b"shape"])  # the official decode
    want = view_features(model, source.load("line", "c", ix).pixels, "navgpt2-lmdb")
    assert np.array_equal(ft, want)
    assert np.array_equal(LMDBFeatureSource(out).load("line", "c", ix).vit_features, want)
    assert json.loads((out / "navgpt2_features.json").read_text())["format"] == "navgpt2-lmdb"
