"""`navgpt2 import-official qformer` end to end: a LAVIS-layout checkpoint over the tiny backbone's shapes ->
a stage-1 backbone dir that loads with the checkpoint's tensors, and that `extract` and `tune-qformer` take."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import lavis_state_dict, write_lavis_checkpoint
from typer.testing import CliRunner

from cli import app
from pipeline.store.latents import LatentStore
from pipeline.store.provenance import STAGE1_FILE, backbone_fingerprint
from pipeline.vlm.backbone import FrozenVLM
from pipeline.vlm.backbone_dir import STAGE1_PREFIXES, STAGE1_WEIGHTS
from pipeline.vlm.official_qformer import LN_VISION_EPS, MARKER, lavis_names


def _ok(*args: str) -> str:
    r = CliRunner().invoke(app, list(args))
    assert r.exit_code == 0, r.output
    return r.output


@pytest.fixture(scope="module")
def imported(tiny_backbone, tmp_path_factory):
    root = tmp_path_factory.mktemp("import_qformer")
    state = lavis_state_dict(tiny_backbone)
    ckpt = write_lavis_checkpoint(root / "NavGPT-InstructBLIP-tiny.pth", state)
    out = root / "imported"
    text = _ok("import-official", "qformer", "--checkpoint", str(ckpt), "--base", str(tiny_backbone), "--out", str(out))
    return out, state, text


def test_the_dir_loads_with_the_checkpoint_tensors_over_the_base(imported, tiny_backbone):
    out, state, text = imported
    assert sorted(p.name for p in out.iterdir()) == sorted([STAGE1_FILE, STAGE1_WEIGHTS, MARKER])
    assert f"{len(state)} LAVIS tensors" in text
    base, vlm = FrozenVLM.load(tiny_backbone), FrozenVLM.load(out)
    assert vlm.stage1_of == tiny_backbone
    a, b = dict(base.model.named_parameters()), dict(vlm.model.named_parameters())
    for k in b:
        if k.startswith(STAGE1_PREFIXES):
            (name,) = lavis_names(k, "t5")
            assert torch.equal(b[k], state[name]), k
        else:
            assert torch.equal(a[k], b[k]), k
    assert vlm.model.vision_model.post_layernorm.eps == LN_VISION_EPS  # LAVIS ln_vision, not the ViT's 1e-6
    assert base.model.vision_model.post_layernorm.eps == 1e-6
    assert vlm.config_hash != base.config_hash


def test_extract_takes_the_imported_dir(imported, tiny_world, tmp_path):
    out, _, _ = imported
    store = tmp_path / "s.zarr"
    _ok(
        "extract", "--split", "val_unseen", "--data-dir", str(tiny_world), "--store", str(store), "--backbone", str(out)
    )
    m = LatentStore(store).manifest["backbone"]
    assert m["name"] == str(out) and m["d_model"] == 128
    base = backbone_fingerprint(FrozenVLM.load(out).stage1_of, "base")
    assert m["weights_hash"] != base["weights_hash"] and m["config_hash"] != base["config_hash"]


def test_tune_qformer_tunes_on_from_the_imported_dir(imported, tiny_world, tiny_backbone, tmp_path):
    from pipeline.tuning.stage1 import Stage1Config, tune_qformer

    out, _, _ = imported
    cfg = Stage1Config(epochs=1, lr=1e-3, warmup_steps=2, batch_size=4, micro_batch=2, train_limit=8, val_limit=2)
    tuned = tmp_path / "tuned"
    tune_qformer(cfg, tiny_world, str(out), tuned, echo=lambda *_: None)
    meta = json.loads((tuned / STAGE1_FILE).read_text())
    assert meta["post_layernorm_eps"] == LN_VISION_EPS
    vlm, start = FrozenVLM.load(tuned), FrozenVLM.load(out)
    assert vlm.stage1_of == tiny_backbone and vlm.model.vision_model.post_layernorm.eps == LN_VISION_EPS
    a, b = dict(start.model.named_parameters()), dict(vlm.model.named_parameters())
    assert any(not torch.equal(a[k], b[k]) for k in a if k.startswith("qformer."))  # it trained from there


def test_a_tuned_vit_is_imported_and_carried_by_tune_qformer(tiny_backbone, tmp_path):
    """`visual_encoder.*` (freeze_vit=False) replaces the base's whole vision tower, EVA's q/v biases in one
    qkv bias with a zero key part; a tune-qformer output from there keeps that tower."""
    from pipeline.tuning.stage1 import _write_output
    from pipeline.vlm.official_qformer import import_qformer

    base = FrozenVLM.load(tiny_backbone)
    state, g = lavis_state_dict(tiny_backbone), torch.Generator().manual_seed(1)
    for k, p in base.model.named_parameters():
        if k.startswith("vision_model.") and not k.startswith("vision_model.post_layernorm"):
            names = lavis_names(k, "t5")
            moved = p.detach() + 0.05 * torch.randn(p.shape, generator=g)
            state |= dict(zip(names, moved.chunk(3)[::2] if len(names) == 2 else [moved], strict=True))
    ckpt = write_lavis_checkpoint(tmp_path / "vit.pth", state)
    assert "and the ViT" in import_qformer(ckpt, str(tiny_backbone), tmp_path / "imported")
    vlm = FrozenVLM.load(tmp_path / "imported")
    b = dict(vlm.model.named_parameters())
    assert torch.equal(b["vision_model.embeddings.class_embedding"], state["visual_encoder.cls_token"])
    qkv = b["vision_model.encoder.layers.1.self_attn.qkv.bias"].chunk(3)
    assert torch.equal(qkv[0], state["visual_encoder.blocks.1.attn.q_bias"]) and not qkv[1].any()
    assert torch.equal(qkv[2], state["visual_encoder.blocks.1.attn.v_bias"])
    _write_output(tmp_path / "tuned", vlm, tiny_backbone, {})
    again = dict(FrozenVLM.load(tmp_path / "tuned").model.named_parameters())
    assert all(torch.equal(again[k], b[k]) for k in b if k.startswith("vision_model."))


def test_lavis_names_of_both_llm_families():
    assert lavis_names("language_projection.weight", "t5") == ("t5_proj.weight",)
    assert lavis_names("language_projection.bias", "llama") == ("llm_proj.bias",)
    assert lavis_names("qformer.encoder.layer.3.crossattention.attention.key.bias", "t5") == (
        "Qformer.bert.encoder.layer.3.crossattention.self.key.bias",
    )
    assert lavis_names("qformer.encoder.layer.0.attention.output.LayerNorm.weight", "t5") == (
        "Qformer.bert.encoder.layer.0.attention.output.LayerNorm.weight",
    )
    assert lavis_names("language_model.shared.weight", "t5") == ()  # the LLM comes from the base
