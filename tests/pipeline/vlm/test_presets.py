"""Backbone presets: where a preset's directory is looked for, and the error when it is nowhere."""

from __future__ import annotations

import pytest

from pipeline.common.errors import InputError
from pipeline.vlm.presets import resolve_backbone


def test_missing_real_backbone_is_one_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))
    with pytest.raises(InputError, match="backbone 'flant5-xl' not found; looked in") as e:
        resolve_backbone("flant5-xl", tmp_path / "nowhere")
    assert "Salesforce/instructblip-flan-t5-xl" in str(e.value)
