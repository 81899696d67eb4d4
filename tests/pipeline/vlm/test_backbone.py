"""The frozen VLM: loading, NavGPT-2 tokens, latents, and real MP3D pixels through the same code."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import real_data

from pipeline.vlm import prompts
from pipeline.vlm.backbone import FrozenVLM
from pipeline.vlm.loading import instruction_token_counts
from pipeline.vlm.tiny import build_tiny_backbone


@pytest.fixture(scope="module")
def vlm(tiny_backbone) -> FrozenVLM:
    return FrozenVLM.load(tiny_backbone)


def test_new_token_rows_are_the_mean_of_the_old_rows(vlm):
    emb = vlm.model.language_model.get_input_embeddings().weight
    assert len(vlm.new_token_ids) == len(prompts.NAV_TOKENS)
    old = [i for i in range(emb.shape[0]) if i not in vlm.new_token_ids]
    torch.testing.assert_close(emb[vlm.new_token_ids[0]], emb[old].mean(0), rtol=1e-5, atol=1e-6)
    for tok in prompts.NAV_TOKENS:  # each marker is one token, never split
        assert len(vlm.tokenizer(tok, add_special_tokens=False)["input_ids"]) == 1


def test_view_latents_shape_and_batch_independence(vlm):
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (168, 224, 3), dtype=np.uint8) for _ in range(3)]
    px = vlm.preprocess(images)
    assert px.shape == (3, 3, 224, 224)
    z = vlm.view_latents(px)
    assert z.shape == (3, 32, vlm.d_model) and z.dtype == torch.float32
    torch.testing.assert_close(vlm.view_latents(px[1:2])[0], z[1], rtol=1e-4, atol=1e-4)
    assert not torch.allclose(z[0], z[1])  # the image matters
    assert not torch.allclose(vlm.view_latents(px[:1], query_text="Where is the door?"), z[:1])  # the query too


def test_instruction_latents_match_counts_and_are_padding_free(vlm, tiny_backbone):
    texts = ["walk past the sofa", "turn left at the kitchen and stop next to the blue fridge by the window"]
    lat = vlm.instruction_latents(texts)
    assert [x.shape[0] for x in lat] == instruction_token_counts(tiny_backbone, texts)
    torch.testing.assert_close(vlm.instruction_latents(texts[:1])[0], lat[0], rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match=r"\[INST\]"):
        vlm.instruction_latents(["go [INST] twice"])


def test_vicuna_family_takes_last_decoder_layer(tmp_path):
    path = build_tiny_backbone(tmp_path / "llama", seed=0, family="llama")
    vlm = FrozenVLM.load(path)
    assert vlm.family == "llama"
    lat = vlm.instruction_latents(["walk past the sofa"])[0]
    assert lat.shape[1] == vlm.d_model and torch.isfinite(lat).all()


@pytest.mark.realdata
def test_forward_on_real_mp3d_views(vlm):
    from PIL import Image

    files = sorted(real_data("mp3d_views").glob("*.png"))
    assert len(files) == 8
    images = [np.asarray(Image.open(f).convert("RGB")) for f in files]
    assert images[0].shape == (480, 640, 3)
    z = vlm.view_latents(vlm.preprocess(images))
    assert z.shape == (8, 32, vlm.d_model) and torch.isfinite(z).all()
    spread = torch.cdist(z.mean(1), z.mean(1))
    assert (spread + torch.eye(8) * 1e9).min() > 0  # eight different views, eight different latents
