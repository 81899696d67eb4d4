"""Where the policy computes (`TrainConfig.device`, `evaluate --device`): the CPU path is unchanged and a
missing GPU is one line; on CUDA, training, greedy evaluation and the tiny VLM agree with the CPU (these skip
without a GPU)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.common.device import NO_CUDA, require_device
from pipeline.common.errors import InputError
from pipeline.r2r.datadir import DataDir
from pipeline.store.latents import LatentStore
from pipeline.store.synthetic import write_random_store
from policy.batch import InstructionBatch, PanoramaBatch, to_device
from policy.checkpoint import BEST, LAST, load_policy, read_weights
from policy.config import PolicyConfig, TrainConfig
from policy.env import NavEnv
from policy.predict import predict
from policy.train import train_policy

SPLITS = ["train", "val_seen", "val_unseen"]
# no dropout: the GPU draws its masks from its own generator, the CPU from numpy (`policy.layers.dropout`)
TINY = PolicyConfig(hidden=32, heads=2, ffn=64, pano_layers=1, graph_layers=2, dropout=0.0, feat_dropout=0.0)
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@pytest.fixture
def store(grid_dir, tmp_path):
    return write_random_store(tmp_path / "store", grid_dir, SPLITS, d_model=16, seed=0)


def _cfg(**kw) -> TrainConfig:
    base = {"iterations": 3, "batch_size": 2, "lr": 1e-3, "eval_every": 3, "eval_limit": 2, "bf16": False}
    return TrainConfig(policy=TINY, **(base | kw))


def test_an_unknown_device_names_the_field():
    with pytest.raises(InputError, match=r"device.*cpu, cuda.*'tpu'"):
        TrainConfig(device="tpu")
    with pytest.raises(InputError, match=r"--device.*'gpu'"):
        require_device("gpu", "--device")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
def test_cuda_without_a_gpu_is_one_line_before_anything_is_written(grid_dir, store, tmp_path):
    assert require_device("cpu") == torch.device("cpu")
    with pytest.raises(InputError, match="no CUDA device") as e:
        train_policy(_cfg(device="cuda"), store, grid_dir, tmp_path / "run", progress=False)
    assert str(e.value).count("\n") == 0 and NO_CUDA in str(e.value)
    assert not (tmp_path / "run").exists()
    # a run trained on cuda still loads here: the config refuses no device, train_policy does
    assert TrainConfig(device="cuda").device == "cuda"


def test_on_the_cpu_a_batch_keeps_its_tensors():
    instr = InstructionBatch(torch.zeros(2, 3, 4), torch.ones(2, 3, dtype=torch.bool))
    pano = PanoramaBatch(None, torch.zeros(2, 4, 14), torch.ones(2, 4, dtype=torch.bool))
    moved_instr, moved_pano = to_device(instr, torch.device("cpu")), to_device(pano, torch.device("cpu"))
    assert all(a is b for a, b in zip(moved_instr, instr, strict=True))
    assert moved_pano.view_latents is None and moved_pano.loc_features is pano.loc_features


def _weights(path):
    tensors, _ = read_weights(path)
    return tensors


@cuda
def test_training_on_cuda_follows_the_cpu_run(grid_dir, store, tmp_path, monkeypatch):
    """Same seed, fp32, no dropout: the same sampled actions (drawn on the CPU from the scores), so the weights
    differ by reduction order alone; the CUDA run's files load on the CPU."""
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)  # the 1x1 Conv1d merge: TF32 by default
    monkeypatch.setattr(torch.backends.cuda.matmul, "allow_tf32", False)
    runs = {}
    for device in ("cpu", "cuda"):
        summary = train_policy(_cfg(device=device), store, grid_dir, tmp_path / device, progress=False)
        runs[device] = summary
    assert runs["cuda"].final_loss == pytest.approx(runs["cpu"].final_loss, rel=1e-3)
    cpu, gpu = _weights(tmp_path / "cpu" / LAST), _weights(tmp_path / "cuda" / LAST)
    assert all(t.device.type == "cpu" for t in gpu.values())
    for name, w in cpu.items():  # Adam moves a weight by ~lr per step: a sign flip of a ~0 gradient is 2 lr
        torch.testing.assert_close(gpu[name], w, atol=2e-3 * 3, rtol=0, msg=name)
    state = torch.load(tmp_path / "cuda" / "last.opt.pt", weights_only=True, map_location="cpu")
    assert "cuda_rng" in state and "cuda_rng" not in torch.load(tmp_path / "cpu" / "last.opt.pt", weights_only=True)


@cuda
def test_greedy_predictions_on_cuda_equal_the_cpu(grid_dir, store, tmp_path, monkeypatch):
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)
    train_policy(_cfg(), store, grid_dir, tmp_path / "run", progress=False)
    latents, data = LatentStore(store), DataDir(grid_dir)
    model, _ = load_policy(tmp_path / "run" / BEST, latents)
    env = NavEnv(data, latents)
    eps = data.episodes("val_unseen")
    cpu = predict(model, env, eps, bf16=False)
    gpu = predict(model.to("cuda"), env, eps, bf16=False)
    assert [p["trajectory"] for p in gpu] == [p["trajectory"] for p in cpu]
    bf16 = predict(model, env, eps, bf16=True)  # the GPU's training dtype runs too
    assert len(bf16) == len(eps)


@cuda
def test_the_tiny_vlm_on_cuda_gives_the_cpu_latents(monkeypatch):
    from pipeline.vlm.backbone import FrozenVLM
    from pipeline.vlm.presets import resolve_backbone

    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)  # the ViT's patch embedding is a Conv2d
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (168, 224, 3), dtype=np.uint8) for _ in range(4)]
    out = {}
    for device in ("cpu", "cuda"):
        vlm = FrozenVLM.load(resolve_backbone("tiny"), device=device)
        assert vlm.model.config._attn_implementation == "sdpa"
        out[device] = (vlm.view_latents(vlm.preprocess(images)), vlm.instruction_latents(["walk to the door"])[0])
    for gpu, cpu in zip(out["cuda"], out["cpu"], strict=True):
        assert gpu.device.type == "cpu"
        torch.testing.assert_close(gpu, cpu, atol=1e-4, rtol=1e-4)


def test_the_config_saved_by_a_run_names_its_device(grid_dir, store, tmp_path):
    train_policy(_cfg(iterations=1, eval_every=1), store, grid_dir, tmp_path / "run", progress=False)
    _, meta = read_weights(tmp_path / "run" / LAST)
    assert meta.train.device == "cpu" and meta.train == _cfg(iterations=1, eval_every=1)
