"""The one config path: presets as diffs with bases, `--set` overrides typed by the dataclass, named flags."""

from __future__ import annotations

import json

import pytest

from pipeline.common.config import build, field_docs, from_cli, load, parse_sets, read_preset, to_dict
from pipeline.common.errors import InputError
from policy.config import PolicyConfig, TrainConfig, load_train_config, saved_train_config


def _write(path, obj):
    path.write_text(json.dumps(obj))
    return path


def test_a_preset_is_a_diff_over_its_base_and_nested_objects_merge(tmp_path):
    _write(tmp_path / "base.json", {"lr": 0.1, "policy": {"hidden": 64, "heads": 4}, "about": "x"})
    child = _write(tmp_path / "child.json", {"base": "base.json", "iterations": 7, "policy": {"heads": 8}})
    cfg = load(TrainConfig, child)
    assert (cfg.lr, cfg.iterations, cfg.policy.hidden, cfg.policy.heads) == (0.1, 7, 64, 8)
    merged, origin = read_preset(child, "train")
    assert merged["policy"] == {"hidden": 64, "heads": 8} and ("iterations", child) in origin
    assert load(TrainConfig, _write(tmp_path / "empty.json", {})) == TrainConfig()


def test_set_overrides_are_typed_by_the_dataclass():
    sets = ["lr=1e-4", "policy.match_bins=8", "blind=true", "eval_splits=val_seen,val_unseen", "aug_path=none"]
    assert parse_sets(TrainConfig, sets) == {
        "lr": 1e-4,
        "policy": {"match_bins": 8},
        "blind": True,
        "eval_splits": ("val_seen", "val_unseen"),
        "aug_path": None,
    }


def test_set_false_beats_a_presets_true(tmp_path):
    """The old CLI mapped booleans as `x or None`, so `--no-match-only` was ignored when the preset set it."""
    assert load_train_config("demo").policy.match_only is True
    sets = ["policy.match_only=false", "policy.match_bins=0", "policy.match_window=1", "official_loss=false"]
    cfg = from_cli(TrainConfig, sets, "demo", "train")
    assert cfg.policy.match_only is False and cfg.policy.match_bins == 0
    preset = _write(tmp_path / "blind.json", {"blind": True})
    assert from_cli(TrainConfig, ["blind=false"], str(preset), "train").blind is False


def test_named_flags_win_and_are_named_in_errors():
    cfg = from_cli(TrainConfig, ["lr=0.5"], "demo", "train", iterations=9, seed=None)
    assert cfg.iterations == 9 and cfg.seed == 0 and cfg.lr == 0.5  # None = the flag was not given
    with pytest.raises(InputError, match=r"^--set iterations: is the option --iterations"):  # not one in silence
        from_cli(TrainConfig, ["iterations=5"], "demo", "train", iterations=9)
    with pytest.raises(InputError, match=r"^--iterations: expected a positive int, got 0$"):
        from_cli(TrainConfig, [], "demo", "train", iterations=0)
    with pytest.raises(InputError, match=r"^--set lr: expected a positive number, got -1.0$"):
        from_cli(TrainConfig, ["lr=-1"], "demo", "train")
    with pytest.raises(InputError, match=r"^--set policy.heads: hidden=256 is not a multiple of heads=7$"):
        from_cli(TrainConfig, ["policy.heads=7"], "demo", "train")


def test_unknown_keys_are_refused_with_the_file_or_option_and_the_known_fields(tmp_path):
    known = ", ".join(f.name for f in __import__("dataclasses").fields(PolicyConfig))
    with pytest.raises(InputError) as e:
        parse_sets(TrainConfig, ["policy.match_binz=8"])
    assert str(e.value) == f"--set policy.match_binz: unknown field (PolicyConfig has: {known})"
    bad = _write(tmp_path / "bad.json", {"policy": {"match_binz": 8}})
    with pytest.raises(InputError, match=r"bad\.json: field 'policy\.match_binz': unknown field \(PolicyConfig has"):
        load(TrainConfig, bad)
    with pytest.raises(InputError, match=r"field 'policy': expected an object of PolicyConfig fields"):
        build(TrainConfig, {"policy": 3})


def test_saved_configs_accept_a_removed_knob_only_at_its_remaining_value():
    saved = {**to_dict(TrainConfig()), "expert_cost": "full", "sap_warmup": 0, "geometry_ensemble": False}
    assert saved_train_config(saved, "ck.safetensors") == TrainConfig()
    with pytest.raises(InputError, match=r"ck\.safetensors: field 'sap_warmup': was trained with sap_warmup"):
        saved_train_config({**saved, "sap_warmup": 100}, "ck.safetensors")
    assert build(TrainConfig, to_dict(load_train_config("demo_dagger"))) == load_train_config("demo_dagger")


def test_every_field_is_documented():
    docs = field_docs(TrainConfig)
    names = [name for name, _, _ in docs]
    assert "lr" in names and "policy.match_bins" in names and "policy" not in names
    undocumented = [name for name, _, comment in docs if not comment]
    assert not undocumented, undocumented
