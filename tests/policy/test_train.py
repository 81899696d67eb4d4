"""BC + DAgger training: the config, the loss combination, learning on a tiny task, the run directory."""

from __future__ import annotations

import dataclasses
import json
import os

import pytest
import torch

from pipeline.common.config import build, override
from pipeline.common.errors import InputError
from pipeline.r2r.datadir import DataDir
from pipeline.store.latents import LatentStore
from pipeline.store.synthetic import write_random_store
from policy.config import PolicyConfig, TrainConfig, load_train_config
from policy.env import NavEnv
from policy.iteration import batch_at, dagger_rollout
from policy.model import GASAPolicy
from policy.rollout import rollout
from policy.train import train_policy
from tests.conftest import REPO

TINY = PolicyConfig(hidden=32, heads=2, ffn=64, pano_layers=1, graph_layers=2)
SPLITS = ["train", "val_seen", "val_unseen"]


def iteration_loss(model, env, batches, cfg: TrainConfig) -> tuple[torch.Tensor, int]:
    """The reference objective `iteration_backward` is held to: bc_weight * L_BC + L_DAgger from each rollout's
    own loss (L_DAgger alone with `official_loss`, whose teacher rollout still runs; L_BC alone in mode "bc")."""
    bc_eps, dagger_eps = batches
    kw = {"max_steps": cfg.max_steps, "bf16": cfg.bf16}
    if cfg.mode == "bc":
        return rollout(model, env, bc_eps, "teacher", **kw).loss / len(bc_eps), len(bc_eps)
    bc = rollout(model, env, bc_eps, "teacher", **kw).loss / len(bc_eps)
    if cfg.official_loss:
        bc = torch.zeros(())
    dagger = dagger_rollout(model, env, dagger_eps, cfg, **kw).loss / len(dagger_eps)
    return cfg.bc_weight * bc + dagger, len(bc_eps) + len(dagger_eps)


@pytest.fixture
def store(grid_dir, tmp_path):
    return write_random_store(tmp_path / "store", grid_dir, SPLITS, d_model=16, seed=0)


def test_config_presets_load_and_validate():
    demo = load_train_config("demo")
    official = load_train_config(REPO / "manifests" / "train_official.json")
    assert official == TrainConfig()
    assert (official.lr, official.batch_size, official.iterations, official.grad_clip) == (1e-5, 2, 200_000, 40.0)
    assert demo.batch_size >= 16 and demo.iterations < official.iterations
    assert load_train_config("demo", {"lr": 0.5}).lr == 0.5
    # the demo is the vision check's recipe: the views enter through the phrase-level match features alone, and
    # its DAgger fine-tune keeps that architecture (init_from needs the same one) at a tenth of the rate
    dagger = load_train_config("demo_dagger")
    match = {"match_bins": 8, "match_only": True, "match_window": 3}
    assert demo.policy == override(demo, {"policy": match}).policy
    assert dagger.policy == demo.policy and dagger.lr == demo.lr / 10
    assert dagger.mode == "bc+dagger" and dagger.bc_weight == 1.0
    assert dagger.dagger_feedback == "expl_sample"
    with pytest.raises(InputError, match="batch_size"):
        TrainConfig(batch_size=0)
    with pytest.raises(InputError, match="unknown field"):
        build(TrainConfig, {"learning_rate": 1.0})
    with pytest.raises(InputError, match="mode"):
        TrainConfig(mode="rl")
    with pytest.raises(InputError, match="dagger_feedback"):
        TrainConfig(dagger_feedback="argmax")
    with pytest.raises(InputError, match="expl_max_ratio"):
        TrainConfig(expl_max_ratio=1.5)
    # a preset's string where a number belongs names its field (it was a bare TypeError from the comparison)
    with pytest.raises(InputError, match=r"train_fraction.*fraction in \(0, 1\], got '0.5'"):
        build(TrainConfig, {"train_fraction": "0.5"}, lambda field: "preset.json")
    for bounds in (
        {"train_fraction": 0.0},
        {"expert_mix": True},
        {"lr": float("nan")},
        {"seed": -1},
        {"iterations": True},
    ):
        with pytest.raises(InputError, match=next(iter(bounds))):
            TrainConfig(**bounds)
    assert TrainConfig(train_fraction=1.0, expert_mix=1.0, expl_max_ratio=0.0).expert_mix == 1.0


def test_batches_cover_each_epoch_once():
    seen = [i for k in range(5) for i in batch_at(10, 2, k, seed=1, stream=0)]
    assert sorted(seen) == list(range(10))
    assert batch_at(10, 3, 4, 1, 0) == batch_at(10, 3, 4, 1, 0)


def test_official_loss_keeps_only_the_dagger_term(grid_dir, store):
    data, latents = DataDir(grid_dir), LatentStore(store)
    env = NavEnv(data, latents)
    torch.manual_seed(0)
    model = GASAPolicy(TINY, latents.d_model).train()
    bc_eps, dagger_eps = data.episodes("train")[:4], data.episodes("train")[4:8]
    torch.manual_seed(5)
    bc = rollout(model, env, bc_eps, "teacher").loss.item() / 4
    dagger = rollout(model, env, dagger_eps, "sample").loss.item() / 4
    cfg = TrainConfig(policy=TINY)
    torch.manual_seed(5)
    combined, n = iteration_loss(model, env, (bc_eps, dagger_eps), cfg)
    torch.manual_seed(5)
    official, _ = iteration_loss(model, env, (bc_eps, dagger_eps), dataclasses.replace(cfg, official_loss=True))
    assert n == 8
    assert combined.item() == pytest.approx(0.2 * bc + dagger, rel=1e-5)
    assert official.item() == pytest.approx(dagger, rel=1e-5)
    torch.manual_seed(5)
    bc_only, n = iteration_loss(model, env, (bc_eps, dagger_eps), dataclasses.replace(cfg, mode="bc"))
    assert bc_only.item() == pytest.approx(bc, rel=1e-5) and n == 4


def test_training_lowers_the_loss_and_writes_the_run(grid_dir, store, tmp_path):
    cfg = TrainConfig(iterations=150, batch_size=8, lr=1e-3, mode="bc", eval_every=50, eval_batch_size=8, policy=TINY)
    summary = train_policy(cfg, store, grid_dir, tmp_path / "run", progress=False)
    rows = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [50, 100, 150]
    assert rows[-1]["loss"] < 0.6 * rows[0]["loss"]
    for name in ("last.safetensors", "last.opt.pt", "best.safetensors", "config.json", "learning_curve.png"):
        assert (tmp_path / "run" / name).is_file(), name
    assert summary.best_iteration in (50, 100, 150)
    assert "val_unseen" in summary.table()
    assert summary.train_episodes_per_s > 0


def test_train_fraction_and_blind_are_applied(grid_dir, store, tmp_path):
    from policy.train import _train_episodes

    cfg = TrainConfig(train_fraction=0.25, policy=TINY)
    assert len(_train_episodes(cfg, DataDir(grid_dir))) == 4  # 16 episodes
    blind = TrainConfig(iterations=2, batch_size=2, eval_every=2, blind=True, eval_limit=2, policy=TINY)
    train_policy(blind, store, grid_dir, tmp_path / "blind", progress=False)
    saved = json.loads((tmp_path / "blind" / "config.json").read_text())
    assert saved["train"]["blind"] is True and saved["d_model"] == 16


def test_augmentation_file_is_mixed_in(grid_dir, tmp_path):
    aug = tmp_path / "aug.json"
    aug.write_text(
        json.dumps(
            [
                {
                    "scan": "grid",
                    "path_id": "aug0",
                    "path": ["g00", "g01"],
                    "heading": 0.0,
                    "instructions": ["go one step"],
                }
            ]
        )
    )
    store = write_random_store(tmp_path / "s2", grid_dir, SPLITS, d_model=16, extra_annotations=[aug])
    cfg = TrainConfig(iterations=2, batch_size=2, eval_every=2, eval_limit=1, aug_path=str(aug), policy=TINY)
    summary = train_policy(cfg, store, grid_dir, tmp_path / "run", progress=False)
    assert summary.iterations == 2
    with pytest.raises(InputError, match="no instruction latents"):
        bare = write_random_store(tmp_path / "s3", grid_dir, SPLITS, d_model=16)
        train_policy(cfg, bare, grid_dir, tmp_path / "run2", progress=False)


@pytest.mark.parametrize("mode", ["bc+dagger", "bc", "official", "expl_sample", "dynamic_fusion"])
def test_chunked_backward_gives_the_gradients_of_the_whole_loss(grid_dir, store, mode):
    from policy.iteration import iteration_backward

    data, latents = DataDir(grid_dir), LatentStore(store)
    env = NavEnv(data, latents)
    torch.manual_seed(0)
    pc = PolicyConfig(
        hidden=32,
        heads=2,
        ffn=64,
        pano_layers=1,
        graph_layers=2,
        dropout=0.0,
        feat_dropout=0.0,
        dynamic_fusion=mode == "dynamic_fusion",
    )
    model = GASAPolicy(pc, 16).train()
    cfg = TrainConfig(
        policy=model.cfg,
        bf16=False,
        mode="bc" if mode == "bc" else "bc+dagger",
        official_loss=mode == "official",
        dagger_feedback="expl_sample" if mode == "expl_sample" else "sample",
    )
    batches = (data.episodes("train")[:5], data.episodes("train")[5:10])
    torch.manual_seed(7)
    whole, _ = iteration_loss(model, env, batches, cfg)
    whole.backward()
    want = [p.grad.clone() for p in model.parameters()]
    model.zero_grad(set_to_none=True)
    torch.manual_seed(7)
    value, _ = iteration_backward(model, env, batches, cfg, max_slots=64)  # several chunks
    assert value == pytest.approx(whole.item(), rel=1e-5)
    for p, g in zip(model.parameters(), want, strict=True):
        torch.testing.assert_close(p.grad, g, rtol=1e-4, atol=1e-6)


def test_bc_warmup_runs_teacher_rollouts_only_then_the_mode(grid_dir, store, tmp_path, monkeypatch):
    import policy.iteration as iteration_mod

    feedbacks: list[str] = []
    real = iteration_mod.rollout

    def spy(model, env, episodes, feedback, **kw):
        feedbacks.append(feedback)
        return real(model, env, episodes, feedback, **kw)

    monkeypatch.setattr(iteration_mod, "rollout", spy)
    cfg = TrainConfig(iterations=3, batch_size=2, eval_every=3, eval_limit=1, bc_warmup=2, policy=TINY)
    summary = train_policy(cfg, store, grid_dir, tmp_path / "run", progress=False)
    # iterations 1-2: one teacher rollout each (2 episodes); iteration 3: teacher + sample (4 episodes)
    assert feedbacks[:4] == ["teacher", "teacher", "teacher", "sample"]
    assert summary.train_episodes_per_s > 0
    with pytest.raises(InputError, match="bc_warmup"):
        TrainConfig(bc_warmup=-1)


def test_cosine_lr_schedule_holds_then_anneals_to_lr_final(grid_dir, store, tmp_path, monkeypatch):
    import policy.train as train_mod

    cfg = TrainConfig(iterations=5, lr=1e-3, lr_schedule="cosine", lr_decay_start=1, lr_final=1e-4)
    # held at lr through lr_decay_start, then 1e-4 + 9e-4 * (1 + cos(pi * t)) / 2 for t = 1/4, 2/4, 3/4, 1
    want = [1e-3, 1e-4 + 9e-4 * (1 + 0.5**0.5) / 2, 5.5e-4, 1e-4 + 9e-4 * (1 - 0.5**0.5) / 2, 1e-4]
    assert [cfg.lr_at(i) for i in range(1, 6)] == pytest.approx(want, rel=1e-12)
    assert TrainConfig(lr=2e-3).lr_at(7) == 2e-3  # the official schedule: constant
    for bad, field in (
        ({"lr_schedule": "step"}, "lr_schedule"),
        ({"lr_final": 2e-3}, "lr_final"),
        ({"lr_decay_start": 5}, "lr_decay_start"),
        ({"lr_final": -1.0}, "lr_final"),
    ):
        with pytest.raises(InputError, match=field):
            override(cfg, bad)
    seen: list[float] = []
    real = train_mod.apply_gradients

    def spy(model, opt, clip):
        seen.append(opt.param_groups[0]["lr"])
        real(model, opt, clip)

    monkeypatch.setattr(train_mod, "apply_gradients", spy)
    run = dataclasses.replace(cfg, batch_size=2, eval_every=5, eval_limit=1, mode="bc", policy=TINY)
    train_policy(run, store, grid_dir, tmp_path / "run", progress=False)
    assert seen == pytest.approx(want, rel=1e-12)


def test_init_from_starts_from_another_runs_weights(grid_dir, store, tmp_path):
    from policy.checkpoint import read_weights

    base = TrainConfig(iterations=2, batch_size=2, eval_every=2, eval_limit=1, mode="bc", policy=TINY)
    train_policy(base, store, grid_dir, tmp_path / "bc", progress=False)
    start, _ = read_weights(tmp_path / "bc" / "last.safetensors")
    tune = TrainConfig(
        iterations=1,
        batch_size=2,
        eval_every=1,
        eval_limit=1,
        lr=1e-12,
        policy=TINY,
        init_from=str(tmp_path / "bc" / "last.safetensors"),
    )
    train_policy(tune, store, grid_dir, tmp_path / "dagger", progress=False)
    after, meta = read_weights(tmp_path / "dagger" / "last.safetensors")
    assert meta.train.init_from == str(tmp_path / "bc" / "last.safetensors")
    for name, w in start.items():  # lr 1e-12: one step leaves the initial weights
        torch.testing.assert_close(after[name], w, rtol=0, atol=1e-6)
    other = override(tune, {"policy": {"hidden": 16, "heads": 2}})
    with pytest.raises(InputError, match="architecture.*hidden"):
        train_policy(other, store, grid_dir, tmp_path / "bad", progress=False)
    assert not (tmp_path / "bad").exists()  # refused before the run directory is made


def test_loss_chunks_fit_the_slot_budget():
    import numpy as np

    from policy.iteration import loss_chunks
    from policy.replay import DecisionLog

    log = DecisionLog()
    # episode: (decisions, nodes incl. STOP at its largest map)
    shape = {0: (2, 5), 1: (3, 4), 2: (15, 61), 3: (1, 3), 4: (2, 9)}
    for e, (n, k) in shape.items():
        for s in range(n):
            log.episode.append(e)
            log.action_mask.append(np.ones(k - (n - 1 - s), bool))  # the map grows; the last decision is largest
    chunks = loss_chunks(log, 5, max_slots=40)
    # [0, 1]: 2 eps x 3 decisions x 5 nodes = 30 <= 40; episode 2 alone (915 > 40); [3, 4]: 2 x 2 x 9 = 36
    assert chunks == [(0, 2), (2, 3), (3, 5)]
    assert loss_chunks(log, 5, max_slots=10_000) == [(0, 5)]
    assert loss_chunks(log, 5, max_slots=1) == [(i, i + 1) for i in range(5)]


def test_heap_trimmer_trims_only_when_the_rss_creeps_above_its_level_after_a_trim(monkeypatch):
    import pipeline.common.memory as memory

    rss, trims = [1000], []
    monkeypatch.setattr(memory, "rss_bytes", lambda: rss[0])
    monkeypatch.setattr(memory, "release_free_memory", lambda: trims.append(rss[0]) or True)
    trim = memory.HeapTrimmer(slack=100)
    assert not trim() and trim.base == 1000  # the first call takes the baseline
    rss[0] = 1100
    assert not trim() and trims == []  # crept by exactly the slack: no trim
    rss[0] = 1101
    assert trim() and trims == [1101] and trim.base is None
    rss[0] = 1090  # the iteration after the trim faults its activations back in: that level is the new baseline
    assert not trim() and trim.base == 1090 and trims == [1101]
    rss[0] = 1190
    assert not trim() and trims == [1101]
    rss[0] = 1191
    assert trim() and trims == [1101, 1191]


def test_thread_count_follows_the_config_then_omp_num_threads(monkeypatch):
    from policy.train import _threads

    before = torch.get_num_threads()
    try:
        monkeypatch.setenv("OMP_NUM_THREADS", "1")
        _threads(TrainConfig(threads=0))
        assert torch.get_num_threads() == 1
        _threads(TrainConfig(threads=2))
        assert torch.get_num_threads() == 2
        monkeypatch.setenv("OMP_NUM_THREADS", "not-a-number")  # ignored: every core we may run on
        _threads(TrainConfig(threads=0))
        assert torch.get_num_threads() == len(os.sched_getaffinity(0))
    finally:
        torch.set_num_threads(before)
