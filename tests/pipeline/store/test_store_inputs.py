"""Annotation texts and lost chunks (issue 39): a store never serves latents of another text, reads a deleted
chunk as zeros, replays a plan of texts the user has since fixed, or leaves a skeleton after a failed first run."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr
from conftest import write_feature_world
from typer.testing import CliRunner

from cli import app
from pipeline.common.errors import InputError
from pipeline.store import latents as store_module
from pipeline.store import units as units_module
from pipeline.store.extract import ExtractConfig, run_extract
from pipeline.store.latents import TEXT_HASH, LatentStore
from pipeline.store.plan import MAX_INSTRUCTION_TOKENS

SMALL = 32 * 128 * 2 * 8  # 8 views, 8 tokens x 4 per chunk: several chunks in the feature world


@pytest.fixture
def world(tmp_path) -> Path:
    return write_feature_world(tmp_path / "world")


def _args(world: Path, store: Path, backbone: Path, split: str = "train") -> list[str]:
    feats, bb = str(world / "feats.h5"), str(backbone)
    return ["extract", "--split", split, "--data-dir", str(world), "--store", str(store), "--images", feats,
            "--backbone-path", bb, "--set", "dtype=fp32", "--set", "batch_size=8"]  # fmt: skip


def _extract(world: Path, store: Path, backbone: Path, split: str = "train"):
    cfg = ExtractConfig(
        split=split,
        data_dir=world,
        store=store,
        backbone_path=backbone,
        images=str(world / "feats.h5"),
        dtype="fp32",
        batch_size=8,
    )
    return run_extract(cfg)


def _edit(world: Path, split: str, k: int, text: str, instr: int = 0) -> Path:
    path = world / "annotations" / f"R2R_{split}.json"
    eps = json.loads(path.read_text())
    eps[k]["instructions"][instr] = text
    path.write_text(json.dumps(eps))
    return path


def _one_line(r) -> str:
    assert "Traceback" not in r.stdout + r.stderr
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    return lines[0]


def _tree(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


# ---------------------------------------------------------------- case 2: stale instruction latents


def test_edited_instruction_text_is_refused_naming_file_and_instr_id(world, tiny_backbone, tmp_path):
    store = tmp_path / "s.zarr"
    assert CliRunner().invoke(app, _args(world, store, tiny_backbone)).exit_code == 0
    before = _tree(store)
    ann = _edit(world, "train", 1, "a much shorter text")
    line = _one_line(CliRunner().invoke(app, _args(world, store, tiny_backbone)))
    assert str(ann) in line and "record 1_0" in line and "text differs" in line and "new --store" in line
    assert _tree(store) == before


def test_split_reusing_a_path_id_with_other_text_is_refused(world, tiny_backbone, tmp_path):
    store = tmp_path / "s.zarr"
    _extract(world, store, tiny_backbone, "train")
    path = world / "annotations" / "R2R_val_seen.json"
    eps = json.loads(path.read_text())
    eps[0]["path_id"] = 0  # instr_ids 0_k, as train's, with other (upper-case) texts
    path.write_text(json.dumps(eps))
    with pytest.raises(InputError, match=r"R2R_val_seen.json: record 0_0: field 'instructions': text differs"):
        _extract(world, store, tiny_backbone, "val_seen")


def test_reader_refuses_latents_of_another_text(world, tiny_backbone, tmp_path):
    store = tmp_path / "s.zarr"
    _extract(world, store, tiny_backbone, "train")
    st = LatentStore(store)
    ep = json.loads((world / "annotations" / "R2R_train.json").read_text())[1]
    assert st.instruction_latents("1_0", ep["instructions"][0]).shape[0] > 0
    assert st.instruction_latents("1_0").shape[0] > 0  # no text: as before
    with pytest.raises(InputError, match=r"s.zarr: record 1_0: latents were extracted from another text"):
        st.instruction_latents("1_0", "a much shorter text")


def test_store_without_text_hashes_still_reads_and_extends(world, tiny_backbone, tmp_path):
    store = tmp_path / "old.zarr"
    _extract(world, store, tiny_backbone, "train")
    shutil.rmtree(store / TEXT_HASH)  # as made before text hashes
    zarr.consolidate_metadata(store)
    _extract(world, store, tiny_backbone, "val_seen")
    st = LatentStore(store)
    assert st.text_hashes is None and st.instruction_latents("1_0", "anything").shape[0] > 0


# ---------------------------------------------------------------- case 3: a deleted chunk read as zeros


@pytest.fixture
def small_store(world, tiny_backbone, tmp_path, monkeypatch) -> Path:
    monkeypatch.setattr(store_module, "CHUNK_BYTES", SMALL)
    store = tmp_path / "ref.zarr"
    _extract(world, store, tiny_backbone, "train")
    return store


def test_deleted_chunk_is_one_line_on_read(small_store):
    (small_store / "views" / "latents" / "c" / "1" / "0" / "0").unlink()
    (small_store / "instructions" / "latents" / "c" / "0" / "0").unlink()
    st = LatentStore(small_store)
    st.view_latents([0])  # chunk 0 is there
    with pytest.raises(InputError, match=r"ref.zarr/views/latents: chunk \(1, 0, 0\): missing; run `navgpt2 extract"):
        st.view_latents([8])
    with pytest.raises(InputError, match=r"ref.zarr/instructions/latents: chunk \(0, 0\): missing"):
        st.instruction_latents("0_0")


def test_verify_reports_a_deleted_chunk_and_extract_rewrites_it(small_store, world, tiny_backbone):
    key = "views/latents/c/1/0/0"
    kept = (small_store / key).read_bytes()
    (small_store / key).unlink()
    r = CliRunner().invoke(app, ["extract", "--verify", "--store", str(small_store)])
    assert r.exit_code == 0, r.output
    assert r.output.splitlines()[0] == f"{small_store}/views/latents: chunk (1, 0, 0): missing"
    assert "1 damaged; 1 units marked not done" in r.output
    summary = _extract(world, small_store, tiny_backbone, "val_seen")
    assert summary.repaired == 1 and (small_store / key).read_bytes() == kept


def test_extract_rewrites_a_deleted_chunk_without_verify(small_store, world, tiny_backbone):
    key = "instructions/latents/c/0/0"
    kept = (small_store / key).read_bytes()
    (small_store / key).unlink()
    summary = _extract(world, small_store, tiny_backbone, "train")
    assert summary.repaired == 1 and (small_store / key).read_bytes() == kept


def test_extension_into_a_deleted_chunk_keeps_the_older_rows(small_store, world, tiny_backbone, tmp_path):
    """val_seen's first tokens go into train's last, partial, token chunk: with that chunk deleted, the extension
    recomputes train's rows in it instead of writing val_seen's beside zeros."""
    intact = Path(shutil.copytree(small_store, tmp_path / "intact.zarr"))
    tok = zarr.open_group(small_store, mode="r")["instructions/latents"]
    last = (tok.shape[0] - 1) // tok.chunks[0]
    assert tok.shape[0] % tok.chunks[0]  # partial: shared with the extension
    (small_store / "instructions" / "latents" / "c" / str(last) / "0").unlink()
    _extract(world, small_store, tiny_backbone, "val_seen")
    _extract(world, intact, tiny_backbone, "val_seen")
    a, b = LatentStore(small_store), LatentStore(intact)
    for iid in b.instr_row:
        np.testing.assert_allclose(a.instruction_latents(iid), b.instruction_latents(iid), atol=2e-3, rtol=2e-3)


def test_repair_refuses_an_instruction_whose_text_changed(small_store, world, tiny_backbone):
    """Rewriting a deleted token chunk recomputes train's instructions from the data dir: not from edited texts."""
    (small_store / "instructions" / "latents" / "c" / "0" / "0").unlink()
    _edit(world, "train", 0, "a text edited since")
    with pytest.raises(InputError, match=r"ref.zarr: cannot recompute .* instruction 0_0 changed since"):
        _extract(world, small_store, tiny_backbone, "val_seen")


# ---------------------------------------------------------------- case 4: an over-long instruction


def test_over_long_instruction_is_refused_and_a_fixed_file_extracts(world, tiny_backbone, tmp_path):
    store = tmp_path / "s.zarr"
    ann = _edit(world, "train", 2, "walk " * 50_000)
    line = _one_line(CliRunner().invoke(app, _args(world, store, tiny_backbone)))
    assert str(ann) in line and "record 2_0" in line and f"at most {MAX_INSTRUCTION_TOKENS}" in line
    assert not store.exists()  # a failed first extraction leaves nothing
    _edit(world, "train", 2, "walk past the sofa")
    assert CliRunner().invoke(app, _args(world, store, tiny_backbone)).exit_code == 0
    assert LatentStore(store).instruction_latents("2_0", "walk past the sofa").shape[0] > 0


def test_plan_of_texts_fixed_since_is_made_anew(world, tiny_backbone, tmp_path, monkeypatch):
    """A run dies inside its units (out of memory, say); the user fixes an annotation; the re-run must extract
    the fixed text, equal to a clean run of it, not replay the old plan."""
    store, clean = tmp_path / "s.zarr", tmp_path / "clean.zarr"
    _extract(world, store, tiny_backbone, "train")
    _edit(world, "val_seen", 1, "AN ODD TEXT THAT KILLS THE MODEL")
    real = units_module._token_unit

    def dies(ctx, chunk, lo):
        raise MemoryError("simulated")

    monkeypatch.setattr(units_module, "_token_unit", dies)
    with pytest.raises(MemoryError):
        _extract(world, store, tiny_backbone, "val_seen")
    assert (store / "_pending.json").is_file()
    monkeypatch.setattr(units_module, "_token_unit", real)
    _edit(world, "val_seen", 1, "A FIXED TEXT")
    _extract(world, store, tiny_backbone, "val_seen")
    _extract(world, clean, tiny_backbone, "train")
    _extract(world, clean, tiny_backbone, "val_seen")
    a, b = LatentStore(store), LatentStore(clean)
    assert a.instr_row == b.instr_row and a.text_hashes == b.text_hashes
    np.testing.assert_array_equal(a.offsets, b.offsets)
    for iid in b.instr_row:
        np.testing.assert_allclose(a.instruction_latents(iid), b.instruction_latents(iid), atol=2e-3, rtol=2e-3)


# ---------------------------------------------------------------- case 8: NavGPT-2's markers in a text


@pytest.mark.parametrize("token", ["[INST]", "[/INST]", "[IMG]", "<image>"])
def test_reserved_token_in_an_instruction_is_one_line_and_no_store(world, tiny_backbone, tmp_path, token):
    store = tmp_path / "s.zarr"
    ann = _edit(world, "train", 3, f"walk {token} to the door", instr=1)
    line = _one_line(CliRunner().invoke(app, _args(world, store, tiny_backbone)))
    assert str(ann) in line and "record 3_1" in line and f"reserved token {token!r}" in line
    assert not store.exists() and not list(tmp_path.glob(".s.zarr*"))


def test_failed_extension_keeps_the_existing_store(world, tiny_backbone, tmp_path):
    store = tmp_path / "s.zarr"
    _extract(world, store, tiny_backbone, "train")
    before = _tree(store)
    _edit(world, "val_seen", 0, "go [/INST] now")
    line = _one_line(CliRunner().invoke(app, _args(world, store, tiny_backbone, "val_seen")))
    assert "record 100_0" in line and _tree(store) == before
