"""`navgpt2 extract` on a tiny world with HDF5 ViT features and the tiny backbone: layout, slicing, resume, dask."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import write_feature_world

from pipeline.common.errors import InputError
from pipeline.r2r.candidates import viewpoint_candidates
from pipeline.r2r.datadir import DataDir
from pipeline.store import latents as store_module
from pipeline.store import units as extract_units
from pipeline.store.extract import ExtractConfig, run_extract, split_views
from pipeline.store.latents import MANIFEST_FILE, LatentStore
from pipeline.vlm.backbone import FrozenVLM


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    return write_feature_world(tmp_path_factory.mktemp("world"))


def _cfg(world: Path, store: Path, backbone: Path, split: str = "train", **kw) -> ExtractConfig:
    kw.setdefault("dtype", "fp32")
    kw.setdefault("backbone", "tiny")  # the preset name the manifest records; `backbone_path` gives the weights
    return ExtractConfig(
        split=split,
        data_dir=world,
        store=store,
        backbone_path=backbone,
        images=str(world / "feats.h5"),
        batch_size=kw.pop("batch_size", 8),
        **kw,
    )


@pytest.fixture(scope="module")
def store(world, tiny_backbone, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("store") / "latents.zarr"
    run_extract(_cfg(world, path, tiny_backbone, "train"))
    run_extract(_cfg(world, path, tiny_backbone, "val_seen"))
    return path


def _tree(path: Path) -> dict[str, bytes]:
    """Every file of a store except the manifest's code version (it names the git revision)."""
    out = {}
    for p in sorted(path.rglob("*")):
        if p.is_file():
            out[str(p.relative_to(path))] = p.read_bytes()
    return out


def test_views_cover_every_candidate_view_once(store, world):
    st = LatentStore(store)
    want = split_views(DataDir(world), "train")
    assert len(st.view_row) == st.n_views == len(want) == len(set(want))
    assert set(st.view_row) == set(want)
    assert st.splits == ["train", "val_seen"]
    assert st.view_latents([0, 1]).shape == (2, 32, st.d_model)
    assert st.view_latents([0]).dtype == np.float16


def test_view_rows_are_the_model_output(store, world, tiny_backbone):
    st, data = LatentStore(store), DataDir(world)
    vlm = FrozenVLM.load(tiny_backbone)
    scan, vp, ix = sorted(st.view_row)[5]
    all_ix = sorted({c.view_index for c in viewpoint_candidates(data.graph(scan), vp)})
    import h5py

    with h5py.File(world / "feats.h5") as f:
        feats = f[f"{scan}_{vp}"][[ix]]
    want = vlm.view_latents(None, vit_features=feats).numpy()[0]
    got = st.view_latents([st.view_row[(scan, vp, ix)]])[0].astype(np.float32)
    assert ix in all_ix
    np.testing.assert_allclose(got, want, rtol=2e-3, atol=2e-3)


def test_instruction_rows_are_the_tokens_between_markers(store, world, tiny_backbone):
    st, data = LatentStore(store), DataDir(world)
    vlm = FrozenVLM.load(tiny_backbone)
    episodes = data.episodes("train") + data.episodes("val_seen")
    assert set(st.instr_row) == {e.instr_id for e in episodes}
    ep = episodes[4]
    ids = vlm.instruction_token_ids([ep.instruction])[0]
    assert vlm.tokenizer.decode(ids).replace(" ", "") == ep.instruction.replace(" ", "")
    got = st.instruction_latents(ep.instr_id).astype(np.float32)
    assert got.shape == (len(ids), st.d_model)
    np.testing.assert_allclose(got, vlm.instruction_latents([ep.instruction])[0].numpy(), rtol=2e-3, atol=2e-3)
    lengths = np.diff(st.offsets)
    assert lengths.sum() == st.offsets[-1] and (lengths > 0).all()


def test_manifest_round_trip(store):
    st = LatentStore(store)
    on_disk = json.loads((store / MANIFEST_FILE).read_text())
    assert on_disk == st.manifest
    m = st.manifest
    assert m["backbone"]["name"] == "tiny" and m["backbone"]["d_model"] == 128
    assert m["aligned_latents"] is False  # a random `tiny-random` build: its views and words share no space
    assert m["storage_dtype"] == "float16" and m["compute_dtype"] == "fp32"
    assert m["prompts"]["instruction"].startswith("You are navigating in an indoor environment")
    assert m["image_source"]["kind"] == "hdf5"
    assert set(m["inputs"]) == {"annotations/R2R_train.json", "annotations/R2R_val_seen.json", "connectivity/zig"}
    assert m["shapes"]["views/latents"] == [st.n_views, 32, 128]


def test_other_prompt_or_dtype_is_refused(store, world, tiny_backbone):
    with pytest.raises(InputError, match="another prompts"):
        run_extract(_cfg(world, store, tiny_backbone, query_text="What is here?"))
    with pytest.raises(InputError, match="another compute_dtype"):
        run_extract(_cfg(world, store, tiny_backbone, dtype="bf16"))


def test_pending_store_is_refused_then_resumed_bit_identical(store, world, tiny_backbone, tmp_path, monkeypatch):
    """A crash after some units (the state a SIGKILL leaves) -> readers refuse; re-running finishes identically."""
    path = tmp_path / "crashed.zarr"
    real, calls = extract_units.run_unit, []

    def dying(unit, ctx, *inputs):
        if len(calls) == 1:
            raise KeyboardInterrupt("killed")
        calls.append(unit)
        return real(unit, ctx, *inputs)

    monkeypatch.setattr(extract_units, "run_unit", dying)
    threads = torch.get_num_threads()
    with pytest.raises(KeyboardInterrupt):
        run_extract(_cfg(world, path, tiny_backbone, "train", batch_size=4))
    assert torch.get_num_threads() == threads  # the loader's core is given back to torch
    with pytest.raises(InputError, match="interrupted"):
        LatentStore(path)
    monkeypatch.setattr(extract_units, "run_unit", real)
    summary = run_extract(_cfg(world, path, tiny_backbone, "train", batch_size=4))
    assert summary.resumed
    run_extract(_cfg(world, path, tiny_backbone, "val_seen"))
    assert _tree(path) == _tree(store)


def test_dask_cluster_writes_the_same_store(store, world, tiny_backbone, tmp_path):
    path = tmp_path / "dask.zarr"
    torch_threads = torch.get_num_threads()
    run_extract(_cfg(world, path, tiny_backbone, "train", workers=2))
    run_extract(_cfg(world, path, tiny_backbone, "val_seen", workers=2))
    assert torch.get_num_threads() == torch_threads
    a, b = LatentStore(path), LatentStore(store)
    np.testing.assert_array_equal(a.view_latents(np.arange(a.n_views)), b.view_latents(np.arange(b.n_views)))
    assert _tree(path) == _tree(store)


def test_rendered_views_loaded_ahead_are_the_sequential_bytes(tiny_world, tiny_backbone, tmp_path, monkeypatch):
    """The in-process run renders the next unit on a thread while the model runs this one (`_pipelined`); the
    store is the one a plain unit-after-unit loop writes, and torch gets its threads back."""
    monkeypatch.setattr(store_module, "CHUNK_BYTES", 32 * 128 * 2 * 24)  # 24 views per chunk: several units
    cfg = {"data_dir": tiny_world, "backbone_path": tiny_backbone, "dtype": "fp32", "images": "demo", "batch_size": 8}
    threads = torch.get_num_threads()
    ahead = run_extract(ExtractConfig(split="val_unseen", store=tmp_path / "ahead.zarr", **cfg))
    assert torch.get_num_threads() == threads
    loaded = []

    def one_by_one(units, ctx):  # the loop before `_pipelined`
        for u in units:
            loaded.append(u.kind)
            yield extract_units.run_unit(u, ctx)

    monkeypatch.setattr(extract_units, "_pipelined", one_by_one)
    plain = run_extract(ExtractConfig(split="val_unseen", store=tmp_path / "plain.zarr", **cfg))
    assert loaded.count("views") > 1 and ahead.units == plain.units == len(loaded)
    assert _tree(tmp_path / "ahead.zarr") == _tree(tmp_path / "plain.zarr")
