"""Analytic backbone FLOPs against the published figures and a hand-worked layer."""

import pytest

from pipeline.vlm.flops import Transformer, layer_flops, llm_flops, view_flops, vit_flops


def test_hand_worked_layer():
    # 2 tokens, width 4, inner 4, FFN 8 (plain): proj 2*2*4*4*4=256, scores 4*2*2*4=64, ffn 2*2*2*4*8=256
    assert layer_flops(Transformer(layers=1, width=4, ffn=8, ffn_mats=2, attn_inner=4), tokens=2) == 576


def test_real_presets_match_published_figures():
    assert vit_flops() / 1e9 == pytest.approx(521, rel=0.01)  # EVA-CLIP ViT-g/14, 224 px
    assert llm_flops("flant5-xl", 40) / 1e9 == pytest.approx(93, rel=0.01)  # FlanT5-XL encoder, 40 tokens
    assert view_flops("flant5-xxl")["llm"] > 3.5 * view_flops("flant5-xl")["llm"]


def test_a_config_of_the_xl_architecture_counts_what_the_preset_counts():
    from benchmarks.gpu_check import XL_SPEC
    from pipeline.vlm.flops import config_view_flops
    from pipeline.vlm.tiny import _model_config

    config = _model_config("t5", XL_SPEC, 32128, 30522)  # a config only: no weights are drawn
    got, want = config_view_flops(config, 37), view_flops("flant5-xl", 37)
    assert got == pytest.approx(want, rel=1e-12)
