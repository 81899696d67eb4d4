"""The tiny InstructBLIP builder: one seed, one set of bytes."""

from __future__ import annotations

from pipeline.vlm.tiny import build_tiny_backbone


def test_tiny_build_is_byte_identical_for_a_seed(tiny_backbone, tmp_path):
    again = build_tiny_backbone(tmp_path / "again", seed=0)
    assert (again / "model.safetensors").read_bytes() == (tiny_backbone / "model.safetensors").read_bytes()
    other = build_tiny_backbone(tmp_path / "other", seed=1)
    assert (other / "model.safetensors").read_bytes() != (tiny_backbone / "model.safetensors").read_bytes()
