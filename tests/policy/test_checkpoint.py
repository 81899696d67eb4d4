"""Checkpoints: bit-identical resume, refusal of a mismatched store, evaluation from a checkpoint."""

from __future__ import annotations

import dataclasses

import pytest
from safetensors.torch import load_file

from pipeline.common.errors import InputError
from pipeline.r2r.datadir import DataDir
from pipeline.r2r.predictions import read_predictions
from pipeline.r2r.scoring import score_trajectories
from pipeline.store.synthetic import write_random_store
from policy.config import PolicyConfig, TrainConfig
from policy.predict import evaluate_checkpoint
from policy.train import train_policy

TINY = PolicyConfig(hidden=32, heads=2, ffn=64, pano_layers=1, graph_layers=2)
SPLITS = ["train", "val_seen", "val_unseen"]


@pytest.fixture
def store(grid_dir, tmp_path):
    return write_random_store(tmp_path / "store", grid_dir, SPLITS, d_model=16, seed=0)


def _cfg(iterations: int) -> TrainConfig:
    return TrainConfig(iterations=iterations, batch_size=3, lr=1e-3, eval_every=2, eval_limit=2, policy=TINY)


def test_resume_is_bit_identical(grid_dir, store, tmp_path):
    train_policy(_cfg(4), store, grid_dir, tmp_path / "a", progress=False)
    train_policy(_cfg(2), store, grid_dir, tmp_path / "b", progress=False)
    train_policy(_cfg(4), store, grid_dir, tmp_path / "b", resume=True, progress=False)
    a, b = load_file(tmp_path / "a" / "last.safetensors"), load_file(tmp_path / "b" / "last.safetensors")
    assert a.keys() == b.keys()
    assert all((a[k] == b[k]).all() for k in a)
    assert (tmp_path / "a" / "metrics.jsonl").read_text() == (tmp_path / "b" / "metrics.jsonl").read_text()
    with pytest.raises(InputError, match="already holds"):
        train_policy(_cfg(4), store, grid_dir, tmp_path / "b", progress=False)
    with pytest.raises(InputError, match="lr"):
        train_policy(dataclasses.replace(_cfg(6), lr=0.1), store, grid_dir, tmp_path / "b", resume=True, progress=False)


def test_resume_of_a_killed_cosine_run_is_bit_identical(grid_dir, store, tmp_path, monkeypatch):
    """The learning rate is a pure function of the iteration, so a resumed run anneals exactly as an unbroken one."""
    import policy.train as train_mod

    cfg = dataclasses.replace(_cfg(4), lr_schedule="cosine", lr_decay_start=1, lr_final=1e-4)
    train_policy(cfg, store, grid_dir, tmp_path / "a", progress=False)
    real, calls = train_mod.apply_gradients, []

    def killed_after_the_checkpoint(model, opt, clip):
        calls.append(1)
        if len(calls) == 3:  # iteration 3, after iteration 2's checkpoint
            raise KeyboardInterrupt
        real(model, opt, clip)

    monkeypatch.setattr(train_mod, "apply_gradients", killed_after_the_checkpoint)
    with pytest.raises(KeyboardInterrupt):
        train_policy(cfg, store, grid_dir, tmp_path / "b", progress=False)
    monkeypatch.setattr(train_mod, "apply_gradients", real)
    with pytest.raises(InputError, match="anneals its learning rate over 4 iterations"):
        train_policy(
            dataclasses.replace(cfg, iterations=6), store, grid_dir, tmp_path / "b", resume=True, progress=False
        )
    train_policy(cfg, store, grid_dir, tmp_path / "b", resume=True, progress=False)
    a, b = load_file(tmp_path / "a" / "last.safetensors"), load_file(tmp_path / "b" / "last.safetensors")
    assert all((a[k] == b[k]).all() for k in a)
    assert (tmp_path / "a" / "metrics.jsonl").read_text() == (tmp_path / "b" / "metrics.jsonl").read_text()


def test_checkpoint_refuses_another_store(grid_dir, store, tmp_path):
    train_policy(_cfg(2), store, grid_dir, tmp_path / "run", progress=False)
    ckpt = tmp_path / "run" / "best.safetensors"
    other = write_random_store(tmp_path / "other", grid_dir, SPLITS, d_model=16, seed=1)
    with pytest.raises(InputError, match="store_identity") as e:
        evaluate_checkpoint(ckpt, other, grid_dir, "val_seen")
    assert str(ckpt) in str(e.value)
    wide = write_random_store(tmp_path / "wide", grid_dir, SPLITS, d_model=8, seed=0)
    with pytest.raises(InputError, match="d_model"):
        evaluate_checkpoint(ckpt, wide, grid_dir, "val_seen")


def test_evaluate_checkpoint_agrees_with_its_predictions_file(grid_dir, store, tmp_path):
    train_policy(_cfg(2), store, grid_dir, tmp_path / "run", progress=False)
    report = evaluate_checkpoint(
        tmp_path / "run" / "best.safetensors", store, grid_dir, "val_unseen", out_dir=tmp_path / "ev"
    )
    data = DataDir(grid_dir)
    eps = data.episodes("val_unseen")
    preds, _ = read_predictions(tmp_path / "ev" / "val_unseen_predictions.json", eps, data.graph)
    again = score_trajectories("val_unseen", preds, eps, data)
    assert report.episodes == len(eps) == again.episodes
    assert report.metrics == again.metrics
    assert (tmp_path / "ev" / "val_unseen_metrics.json").is_file()
