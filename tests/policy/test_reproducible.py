"""Reproducible numerics (`pipeline.common.numerics`): a short fixed training run has the same weights, bit for
bit, on every x86-64 machine kind; a changed hash means the numerics drifted (a kernel, a library, the code)."""

from __future__ import annotations

import hashlib
import os

import pytest
from safetensors.numpy import load_file

from pipeline.common import numerics
from pipeline.common.errors import InputError
from pipeline.store.synthetic import write_random_store
from policy.config import PolicyConfig, TrainConfig
from policy.train import train_policy

# sha256 (16 hex) of the weights below (BC + DAgger), by DAgger loss. The DAgger rollout draws from one generator
# per episode (policy.distributed.episode_draws) since issue 37 ("inline" trains on the rollout's own forwards):
# both seen on AMD EPYC with AVX2 only. The stream before gave 1b7209100e11c71e for
# "replay" there and on AMD EPYC with AVX-512 + AVX512-BF16.
GOLDEN = {"inline": "a98cd838b33c7ad6", "replay": "9089d668f48d0e6f"}


def _weights_hash(path) -> str:
    tensors = load_file(path)
    h = hashlib.sha256()
    for name in sorted(tensors):
        h.update(name.encode())
        h.update(tensors[name].tobytes())
    return h.hexdigest()[:16]


@pytest.mark.skipif(numerics.mode() != "reproducible", reason="needs NAVGPT2_NUMERICS=reproducible (make test)")
@pytest.mark.parametrize("dagger_loss", sorted(GOLDEN))
def test_a_fixed_run_has_the_golden_weights(grid_dir, tmp_path, dagger_loss):
    store = write_random_store(tmp_path / "store", grid_dir, ["train", "val_seen", "val_unseen"], d_model=16, seed=0)
    policy = PolicyConfig(hidden=32, heads=2, ffn=64, pano_layers=1, graph_layers=2)
    cfg = TrainConfig(
        iterations=4,
        batch_size=4,
        lr=1e-3,
        eval_every=4,
        eval_limit=4,
        threads=2,
        policy=policy,
        dagger_loss=dagger_loss,
    )
    train_policy(cfg, store, grid_dir, tmp_path / "run", progress=False)
    assert cfg.bf16 is False  # the reproducible mode's dtype
    record = numerics.record()
    assert record["aten_cpu_capability"] == "DEFAULT" and record["mkl_cbwr"] == "COMPATIBLE,STRICT", record
    assert _weights_hash(tmp_path / "run" / "last.safetensors") == GOLDEN[dagger_loss]


def test_bad_mode_is_one_line_and_torch_first_is_refused(monkeypatch):
    monkeypatch.setenv(numerics.ENV, "fast")
    with pytest.raises(InputError, match="NAVGPT2_NUMERICS: expected one of native, reproducible, got 'fast'"):
        numerics.apply()
    monkeypatch.setenv(numerics.ENV, "reproducible")
    monkeypatch.setenv("MKL_CBWR", "AUTO")  # torch is loaded here: the pins can no longer take effect
    with pytest.raises(InputError, match="MKL_CBWR=COMPATIBLE,STRICT before torch loads"):
        numerics.apply()
    assert os.environ["MKL_CBWR"] == "AUTO"


def test_runs_record_their_numerics_and_resume_only_under_the_same(grid_dir, tmp_path, monkeypatch):
    import json

    from policy.checkpoint import read_weights

    store = write_random_store(tmp_path / "store", grid_dir, ["train", "val_seen", "val_unseen"], d_model=16, seed=0)
    policy = PolicyConfig(hidden=32, heads=2, ffn=64, pano_layers=1, graph_layers=2)
    cfg = TrainConfig(iterations=2, batch_size=2, eval_every=2, eval_limit=1, mode="bc", policy=policy)
    train_policy(cfg, store, grid_dir, tmp_path / "run", progress=False)
    _, meta = read_weights(tmp_path / "run" / "last.safetensors")
    saved = json.loads((tmp_path / "run" / "config.json").read_text())["numerics"]
    assert meta.numerics == saved and set(saved) >= {"mode", "torch", "aten_cpu_capability", "threads"}
    other = "native" if saved["mode"] == "reproducible" else "reproducible"
    monkeypatch.setenv(numerics.ENV, other)
    longer = TrainConfig(iterations=4, batch_size=2, eval_every=2, eval_limit=1, mode="bc", policy=policy)
    with pytest.raises(InputError, match=f"was trained under NAVGPT2_NUMERICS={saved['mode']}"):
        train_policy(longer, store, grid_dir, tmp_path / "run", resume=True, progress=False)
