"""Data-parallel training (`policy.distributed`, `train-policy --nproc`) on CPU: 2 ranks x 1 thread train the
single process's policy, a killed rank ends the run with one line, and `--resume` continues it bit for bit.

The runs are BC + DAgger with dropout and feature dropout 0: dropout masks depend on the shard's tensor shapes,
so with dropout on N ranks train a policy of the same distribution as one process, not the same bits
(`policy.distributed.rank_rng`); sampled DAgger actions are per-episode streams and do not depend on the shard.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import REPO, write_grid_dir
from safetensors.torch import load_file
from test_train_kill import PRESET as KILL_PRESET
from test_train_kill import RUN_FILES, canonical

from pipeline.store.synthetic import write_random_store
from policy.config import load_train_config
from policy.distributed import Shard, episode_draws
from policy.train import train_policy

# the kill-and-resume test's tiny run (dropout 0), with a batch that 2 ranks split and a checkpoint per iteration
PRESET = {**KILL_PRESET, "iterations": 6, "batch_size": 4, "eval_every": 1}


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ddp")
    write_grid_dir(root / "data")
    write_random_store(root / "store", root / "data", ["train", "val_seen", "val_unseen"], d_model=16, seed=0)
    (root / "preset.json").write_text(json.dumps(PRESET))
    return root


def _cmd(world: Path, out: Path, *extra: str) -> list[str]:
    paths = ["--store", str(world / "store"), "--data-dir", str(world / "data"), "--out", str(out)]
    return [sys.executable, "-m", "cli", "train-policy", *paths, "--preset", str(world / "preset.json"), *extra]


ENV = {**os.environ, "PYTHONPATH": str(REPO)}


@pytest.fixture(scope="module")
def two_ranks(world) -> Path:
    """The uninterrupted run on 2 ranks x 1 thread."""
    out = world / "two"
    r = subprocess.run(_cmd(world, out, "--nproc", "2"), cwd=REPO, env=ENV, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "trained 6 iterations" in r.stdout
    return out


def _losses(run: Path) -> list[float]:
    return [json.loads(x)["loss"] for x in (run / "metrics.jsonl").read_text().splitlines()]


def _close_fraction(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> float:
    """The fraction of weights of `b` within 1e-6 of their tensor's largest |a|."""
    close = sum(int(((x - b[k]).abs() <= 1e-6 * x.abs().max()).sum()) for k, x in a.items())
    return close / sum(x.numel() for x in a.values())


def test_two_ranks_train_the_single_process_policy(world, two_ranks, tmp_path):
    """Same episodes in the same order: every iteration's loss within 1e-6 relative of one process's, and 99% of
    the weights within 1e-6 of their tensor's largest. Not all: AdamW divides each gradient by its own RMS, so
    where the exact gradient is zero (the score head's output bias and the LayerNorm bias before it, attention
    key biases, the sprel bias: a softmax ignores shifts) it turns rounding residue into steps of the learning
    rate's size; one process with 2 threads instead of 1 moves those weights as far (docs/performance.md)."""
    cfg = load_train_config(world / "preset.json")
    before = torch.get_num_threads()
    try:
        train_policy(cfg, world / "store", world / "data", tmp_path / "one", progress=False)
    finally:
        torch.set_num_threads(before)
    one, ranks = _losses(tmp_path / "one"), _losses(two_ranks)
    assert len(one) == len(ranks) == 6
    assert max(abs(a - b) / abs(a) for a, b in zip(one, ranks, strict=True)) <= 1e-6
    close = _close_fraction(load_file(tmp_path / "one" / "last.safetensors"), load_file(two_ranks / "last.safetensors"))
    assert close >= 0.99, close


def _rank_pid(launcher: subprocess.Popen, rank: int) -> int | None:
    """The pid of `launcher`'s worker of `rank` (its RANK in /proc/PID/environ), or None while not started."""
    try:
        kids = Path(f"/proc/{launcher.pid}/task/{launcher.pid}/children").read_text().split()
    except OSError:
        return None
    for pid in kids:
        try:
            env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if f"RANK={rank}".encode() in env:
            return int(pid)
    return None


def test_a_killed_rank_ends_the_run_in_one_line_and_resume_completes_it(world, two_ranks, tmp_path):
    """SIGKILL rank 1 once the first checkpoint is on disk: one `error:` line naming it, no traceback, exit code
    1; `--resume` on 2 ranks then gives the uninterrupted run's files."""
    out = tmp_path / "run"
    proc = subprocess.Popen(
        _cmd(world, out, "--nproc", "2"), cwd=REPO, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    deadline = time.monotonic() + 240
    try:
        while not (out / "last.opt.pt").exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        pid = _rank_pid(proc, 1)
        assert proc.poll() is None and pid is not None, "training ended before the kill"
        os.kill(pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    errors = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert errors == [f"error: rank 1 of 2 exited (signal 9, SIGKILL); the run in {out} can continue with --resume"]
    assert "Traceback" not in err and proc.returncode == 1
    assert not list(out.glob(".*.tmp"))
    r = subprocess.run(_cmd(world, out, "--nproc", "2", "--resume"), cwd=REPO, env=ENV, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    for name in RUN_FILES:
        got, want = ((run / name).read_bytes() for run in (out, two_ranks))
        assert canonical(name, got) == canonical(name, want), name


def test_shards_tile_the_batch_in_order_and_draws_depend_on_position_only():
    batch = list(range(7))
    assert [x for r in range(3) for x in Shard(r, 3).take(batch)] == batch
    assert [len(Shard(r, 3).take(batch)) for r in range(3)] == [2, 2, 3]
    whole = [g.random() for g in episode_draws(3, 0, 5, 4)]
    part = [g.random() for g in Shard(1, 2).take(episode_draws(3, 0, 5, 4))]
    assert part == whole[2:]
    assert whole != [g.random() for g in episode_draws(3, 0, 6, 4)]  # another batch, other draws
