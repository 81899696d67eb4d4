"""The LAVIS -> transformers mapping of `import-official qformer`, checked against outputs of the official code.

The fixture (data/lavis_qformer, README there) holds a LAVIS state dict and the outputs that the official
NavGPT-2 vendored LAVIS code computed from it; the tests convert the state dict with our mapping, load it into
transformers' InstructBLIP at the fixture's config and compare the outputs in fp32.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from transformers import (
    InstructBlipConfig,
    InstructBlipForConditionalGeneration,
    InstructBlipQFormerConfig,
    InstructBlipVisionConfig,
    T5Config,
)

from pipeline.common.errors import InputError
from pipeline.vlm.official_qformer import LN_VISION_EPS, POSITION_IDS, convert, lavis_names

DATA = Path(__file__).parent / "data" / "lavis_qformer"
TOL = 1e-5  # fp32, absolute


@pytest.fixture(scope="module")
def fixture():
    meta = json.loads((DATA / "fixture.json").read_text())
    return meta, load_file(DATA / "state_dict.safetensors"), load_file(DATA / "io.safetensors")


def _model(meta: dict) -> InstructBlipForConditionalGeneration:
    """transformers' InstructBLIP at the fixture's config (a 1-layer T5 stands in for the LLM: only its width,
    the projection's output, matters here)."""
    q, v = meta["config"]["qformer"], meta["config"]["vision"]
    vision = InstructBlipVisionConfig(
        hidden_size=v["hidden_size"],
        intermediate_size=v["intermediate_size"],
        num_hidden_layers=v["num_hidden_layers"],
        num_attention_heads=v["num_attention_heads"],
        image_size=v["image_size"],
        patch_size=v["patch_size"],
        layer_norm_eps=v["layer_norm_eps"],
        qkv_bias=True,
    )
    qformer = InstructBlipQFormerConfig(hidden_dropout_prob=0.0, attention_probs_dropout_prob=0.0, **q)
    text = T5Config(vocab_size=8, d_model=meta["config"]["llm_width"], d_ff=8, num_layers=1, num_heads=2, d_kv=4)
    config = InstructBlipConfig(
        vision_config=vision.to_dict(),
        qformer_config=qformer.to_dict(),
        text_config=text.to_dict(),
        num_query_tokens=meta["config"]["num_query_tokens"],
    )
    return InstructBlipForConditionalGeneration(config).eval()


@pytest.fixture(scope="module")
def converted(fixture):
    meta, state, _ = fixture
    model = _model(meta)
    tensors = convert(DATA / "state_dict.safetensors", state, dict(model.named_parameters()), "t5", "fixture")
    missing, unexpected = model.load_state_dict(tensors, strict=False)
    assert not unexpected
    assert all(not k.startswith(("qformer.", "vision_model.", "query_tokens", "language_projection")) for k in missing)
    return model, tensors


def _qformer(model, io: dict, image_embeds: torch.Tensor) -> torch.Tensor:
    """The official call (blip2_t5_instruct_nav.py `forward`), through transformers. [B, Q + T, H]"""
    queries = model.query_tokens.expand(image_embeds.shape[0], -1, -1)
    ones = torch.ones(queries.shape[:2], dtype=torch.long)
    return model.qformer(
        input_ids=io["qformer_input_ids"],
        attention_mask=torch.cat([ones, io["qformer_attention_mask"]], 1),
        query_embeds=queries,
        encoder_hidden_states=image_embeds,
        encoder_attention_mask=torch.ones(image_embeds.shape[:2], dtype=torch.long),
    ).last_hidden_state


def _err(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max())


def test_fixture_is_the_official_code_at_a_tiny_config(fixture):
    meta, state, io = fixture
    assert meta["official"]["commit"] == "1f535cbeedfe2aad0a94925a0f9a613fe857f211"
    assert io["query_output"].shape == (2, 8, 32) and io["language_projection"].shape == (2, 8, 20)
    assert "Qformer.bert.encoder.layer.0.crossattention.self.key.weight" in state  # cross-attention every 2nd
    assert not any(k.startswith("Qformer.bert.encoder.layer.1.crossattention") for k in state)
    assert not any(k.startswith(("Qformer.cls", "t5_model")) for k in state)  # removed / frozen, not saved


def test_every_lavis_key_is_used_once(fixture, converted):
    _, state, _ = fixture
    _, tensors = converted
    used = [n for k in tensors for n in lavis_names(k, "t5")]
    assert sorted(used) == sorted(k for k in state if k != POSITION_IDS)


def test_query_outputs_equal_the_official_ones(fixture, converted):
    _, _, io = fixture
    model, _ = converted
    with torch.no_grad():
        hidden = _qformer(model, io, io["image_embeds"])
        proj = model.language_projection(hidden[:, :8])
    assert _err(hidden[:, :8], io["query_output"]) <= TOL
    assert _err(hidden, io["last_hidden_state"]) <= TOL  # the instruction tokens' outputs too
    assert _err(proj, io["language_projection"]) <= TOL
    assert float(io["query_output"].abs().max()) > 0.5  # not a trivially small output


def test_vit_and_ln_vision_equal_the_official_ones(fixture, converted):
    """The ViT (EVA names) and `ln_vision` -> `post_layernorm` at LAVIS's eps equal the official ones, pixels to
    queries; at transformers' eps (the ViT's 1e-6) `post_layernorm` is measurably off, hence the import's eps."""
    _, _, io = fixture
    model, _ = converted
    vm = model.vision_model
    with torch.no_grad():
        vit = vm.encoder(inputs_embeds=vm.embeddings(io["pixel_values"])).last_hidden_state
        hf_eps = vm(pixel_values=io["pixel_values"]).last_hidden_state
        vm.post_layernorm.eps = LN_VISION_EPS
        embeds = vm(pixel_values=io["pixel_values"]).last_hidden_state
        hidden = _qformer(model, io, embeds)
    assert _err(vit, io["vit_features"]) <= TOL
    assert _err(embeds, io["image_embeds"]) <= TOL
    assert _err(hidden[:, :8], io["query_output"]) <= TOL
    assert _err(hf_eps, io["image_embeds"]) > 5e-5


def test_a_wrong_name_would_be_caught(fixture):
    """The check can fail: swapping the query and text FFNs (a plausible mis-mapping) moves the outputs."""
    meta, state, io = fixture
    ffn = re.compile(r"(layer\.\d+)\.(intermediate|output)(_query)?\.")
    swapped = {ffn.sub(lambda m: f"{m[1]}.{m[2]}{'' if m[3] else '_query'}.", k): v for k, v in state.items()}
    assert swapped.keys() == state.keys() and any(not torch.equal(swapped[k], state[k]) for k in state)
    model = _model(meta)
    model.load_state_dict(convert(DATA, swapped, dict(model.named_parameters()), "t5", "fixture"), strict=False)
    with torch.no_grad():
        hidden = _qformer(model, io, io["image_embeds"])
    assert _err(hidden[:, :8], io["query_output"]) > 1e-2


def test_shape_mismatch_names_the_base_and_both_shapes(fixture):
    meta, state, _ = fixture
    model = _model(meta)
    bad = dict(state)
    bad["t5_proj.weight"] = torch.zeros(21, 32)
    with pytest.raises(InputError, match=r"t5_proj.weight \[21, 32\] \(base language_projection.weight \[20, 32\]\)"):
        convert(DATA, bad, dict(model.named_parameters()), "t5", "fixture")
