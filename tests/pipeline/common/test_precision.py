"""The compute-dtype default: bf16 only where the hardware multiplies it natively (pipeline.common.precision)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from pipeline.common.errors import InputError
from pipeline.common.precision import ENV_OVERRIDE, bf16_is_fast, cpu_has_native_bf16, default_compute_dtype
from pipeline.store.extract import ExtractConfig, resolved_dtype
from policy.config import TrainConfig


def test_native_bf16_needs_amx_or_avx512_bf16():
    assert cpu_has_native_bf16(frozenset({"avx2", "avx512f", "amx_bf16", "amx_tile"}))
    assert cpu_has_native_bf16(frozenset({"avx512f", "avx512_bf16"}))
    # plain AVX-512 emulates bf16 (measured ~3x slower than fp32 there) and AVX2 has nothing
    assert not cpu_has_native_bf16(frozenset({"avx2", "avx512f", "avx512bw", "avx512vl", "fma"}))
    assert not cpu_has_native_bf16(frozenset())


@pytest.mark.parametrize("value, fast", [("1", True), ("0", False)])
def test_env_override_decides(monkeypatch, value, fast):
    monkeypatch.setenv(ENV_OVERRIDE, value)
    assert bf16_is_fast() is fast
    assert default_compute_dtype() == ("bf16" if fast else "fp32")
    assert TrainConfig().bf16 is fast
    assert resolved_dtype(ExtractConfig(split="train", data_dir=Path("d"), store=Path("s")), None) == (
        "bf16" if fast else "fp32"
    )


def test_env_override_must_be_0_or_1(monkeypatch):
    monkeypatch.setenv(ENV_OVERRIDE, "yes")
    with pytest.raises(InputError, match="expected 0 or 1"):
        bf16_is_fast()


def test_without_override_the_cpu_flags_decide(monkeypatch):
    monkeypatch.delenv(ENV_OVERRIDE, raising=False)
    assert bf16_is_fast() is cpu_has_native_bf16()


def test_explicit_dtype_and_saved_configs_are_kept(monkeypatch):
    """A run's saved config and an explicit --dtype win over the machine: resume/evaluate compute alike."""
    monkeypatch.setenv(ENV_OVERRIDE, "0")
    from pipeline.common.config import to_dict
    from policy.config import saved_train_config

    saved = to_dict(TrainConfig(bf16=True))
    assert saved_train_config(saved, "config.json").bf16 is True
    assert (
        resolved_dtype(ExtractConfig(split="train", data_dir=Path("d"), store=Path("s"), dtype="bf16"), None) == "bf16"
    )
    with pytest.raises(InputError, match="expected one of auto, bf16, fp32"):
        ExtractConfig(split="train", data_dir=Path("d"), store=Path("s"), dtype="fp8")


def test_auto_extends_a_store_in_its_own_dtype(monkeypatch):
    """A store begun where bf16 is native is finished in bf16 on a machine where it is not (and vice versa)."""
    monkeypatch.setenv(ENV_OVERRIDE, "0")
    auto = ExtractConfig(split="train", data_dir=Path("d"), store=Path("s"))
    assert resolved_dtype(auto, {"compute_dtype": "bf16"}) == "bf16"
    assert resolved_dtype(dataclasses.replace(auto, dtype="fp32"), {"compute_dtype": "bf16"}) == "fp32"
    assert resolved_dtype(auto, {"compute_dtype": "none"}) == "fp32"  # a synthetic store: the machine decides
    assert resolved_dtype(auto, None) == "fp32"


def test_extract_auto_takes_the_stores_dtype(tiny_backbone, tmp_path, monkeypatch):
    """End to end: a store extracted in bf16 is extended with --dtype auto on an fp32 machine, not refused."""
    from pipeline.store.extract import run_extract
    from pipeline.store.latents import LatentStore
    from tests.conftest import write_feature_world

    world = write_feature_world(tmp_path / "world")
    store = tmp_path / "latents.zarr"
    kw = {
        "data_dir": world,
        "store": store,
        "backbone_path": tiny_backbone,
        "images": str(world / "feats.h5"),
        "batch_size": 8,
    }
    monkeypatch.setenv(ENV_OVERRIDE, "1")
    run_extract(ExtractConfig(split="train", **kw))
    monkeypatch.setenv(ENV_OVERRIDE, "0")
    run_extract(ExtractConfig(split="val_seen", **kw))
    assert LatentStore(store).manifest["compute_dtype"] == "bf16"


def test_a_bad_override_is_named_not_blamed_on_the_preset(monkeypatch, tmp_path):
    from pipeline.tuning.stage1 import Stage1Config

    monkeypatch.setenv(ENV_OVERRIDE, "yes")
    preset = tmp_path / "preset.json"
    preset.write_text("{}")
    from pipeline.common.config import load

    for cls in (TrainConfig, Stage1Config):
        with pytest.raises(InputError) as e:
            load(cls, preset)
        assert e.value.path == ENV_OVERRIDE
