"""Backbone presets: where a preset's directory is looked for, and the error when it is nowhere."""

from __future__ import annotations

import json

import pytest

from pipeline.common.errors import InputError
from pipeline.vlm.presets import resolve_backbone


def test_missing_real_backbone_is_one_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    with pytest.raises(InputError, match="backbone 'flant5-xl' not found; looked in") as e:
        resolve_backbone("flant5-xl", tmp_path / "nowhere")
    assert "Salesforce/instructblip-flan-t5-xl" in str(e.value)


def test_aligned_latents_follows_the_backbones_recipe(tmp_path, tiny_backbone):
    """The match features need views and words in one space: the aligned tiny backbones and real InstructBLIP
    dirs have it; the plain `tiny` (no alignment loss) and a random build do not; a stage-1 dir is its base."""
    from pipeline.store.provenance import STAGE1_FILE
    from pipeline.vlm.presets import DEFAULT_BACKBONE, aligned_latents, store_has_aligned_latents

    assert aligned_latents(resolve_backbone("tiny-aligned-1800")) is True
    assert aligned_latents(resolve_backbone("tiny-aligned")) is True
    assert aligned_latents(resolve_backbone("tiny")) is False
    assert aligned_latents(tiny_backbone) is False
    real = tmp_path / "instructblip"
    real.mkdir()
    (real / "config.json").write_text("{}")
    assert aligned_latents(real) is True
    stage1 = tmp_path / "stage1"
    stage1.mkdir()
    (stage1 / STAGE1_FILE).write_text(json.dumps({"base": {"path": str(resolve_backbone("tiny"))}}))
    assert aligned_latents(stage1) is False
    # a manifest records it; one from before that field is judged by its preset's name
    assert store_has_aligned_latents({"aligned_latents": False, "backbone": {"name": DEFAULT_BACKBONE}}) is False
    assert store_has_aligned_latents({"backbone": {"name": "tiny-aligned-1800"}}) is True
    assert store_has_aligned_latents({"backbone": {"name": "flant5-xl"}}) is True
    assert store_has_aligned_latents({"backbone": {"name": "tiny"}}) is False
    assert store_has_aligned_latents({"backbone": {"name": "tiny-random"}}) is False
    assert store_has_aligned_latents({"backbone": {"name": str(tmp_path / "gone")}}) is False
