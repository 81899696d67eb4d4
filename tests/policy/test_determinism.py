"""Same seed -> the same run: checkpoint tensors and metadata, training state and metrics.jsonl; another seed
differs. (Same-seed demo worlds are byte-identical: tests/pipeline/demo/test_demo_world.py.)"""

from __future__ import annotations

import pytest
from test_train_kill import canonical

from pipeline.store.synthetic import write_random_store
from policy.config import PolicyConfig, TrainConfig
from policy.train import train_policy

TINY = PolicyConfig(hidden=32, heads=2, ffn=64, pano_layers=1, graph_layers=2, dropout=0.0, feat_dropout=0.0)
FILES = ("last.safetensors", "best.safetensors", "last.opt.pt", "metrics.jsonl")


@pytest.fixture
def store(grid_dir, tmp_path):
    return write_random_store(tmp_path / "store", grid_dir, ["train", "val_seen", "val_unseen"], d_model=16, seed=0)


def _run(store, grid_dir, out, seed: int) -> dict[str, object]:
    cfg = TrainConfig(
        iterations=4,
        batch_size=2,
        lr=1e-3,
        eval_every=2,
        eval_limit=2,
        eval_batch_size=4,
        seed=seed,
        threads=1,
        policy=TINY,
    )
    train_policy(cfg, store, grid_dir, out, progress=False)
    return {name: canonical(name, (out / name).read_bytes()) for name in FILES}


def test_same_seed_same_run_other_seed_differs(grid_dir, store, tmp_path):
    a = _run(store, grid_dir, tmp_path / "a", seed=5)
    b = _run(store, grid_dir, tmp_path / "b", seed=5)
    c = _run(store, grid_dir, tmp_path / "c", seed=6)
    for name in FILES:
        assert a[name] == b[name], name
    assert a["last.safetensors"][1] != c["last.safetensors"][1]  # the weights' bytes
    assert a["metrics.jsonl"] != c["metrics.jsonl"]
