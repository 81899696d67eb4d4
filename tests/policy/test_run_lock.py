"""A training run holds its directory's writer lock: a dead holder's lock is taken over, and the lock is released
on every exit (the live-holder refusals are cases of tests/test_cli_bad_inputs_policy.py)."""

from __future__ import annotations

import json
import socket
import subprocess
import sys

import pytest

from pipeline.store.lock import LOCK_FILE
from pipeline.store.synthetic import write_random_store
from policy.config import load_train_config
from policy.train import train_policy
from tests.conftest import write_grid_dir

TINY = {
    "iterations": 1,
    "batch_size": 2,
    "eval_every": 1,
    "eval_limit": 2,
    "eval_batch_size": 4,
    "policy": {"hidden": 32, "heads": 2, "ffn": 64, "pano_layers": 1, "graph_layers": 1},
}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("lock")
    write_grid_dir(root / "data")
    write_random_store(root / "store", root / "data", ["train", "val_seen", "val_unseen"], d_model=16, seed=0)
    (root / "preset.json").write_text(json.dumps(TINY))
    return root, load_train_config(root / "preset.json")


def test_a_dead_holders_lock_is_taken_over_and_released(world, tmp_path, caplog):
    root, cfg = world
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    run = tmp_path / "run"
    run.mkdir()
    (run / LOCK_FILE).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname()}))
    with caplog.at_level("INFO", logger="pipeline.store.lock"):
        train_policy(cfg, root / "store", root / "data", run, progress=False)
    assert f"took over a stale lock of pid {dead.pid}" in caplog.text
    assert not (run / LOCK_FILE).exists() and (run / "last.safetensors").is_file()


def test_the_lock_is_released_when_a_run_fails(world, tmp_path, monkeypatch):
    root, cfg = world
    run = tmp_path / "run"

    def boom(*args, **kwargs):
        raise RuntimeError("killed mid-run")

    monkeypatch.setattr("policy.train._train_loop", boom)
    with pytest.raises(RuntimeError, match="killed mid-run"):
        train_policy(cfg, root / "store", root / "data", run, progress=False)
    assert sorted(p.name for p in run.iterdir()) == ["metrics.jsonl"]
    monkeypatch.undo()
    train_policy(cfg, root / "store", root / "data", run, progress=False)
    assert not (run / LOCK_FILE).exists()
