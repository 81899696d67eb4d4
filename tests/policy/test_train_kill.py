"""SIGKILL `navgpt2 train-policy` at several moments, re-run it with `--resume`, and get the uninterrupted run's
checkpoints and metrics.jsonl byte for byte.

As in `test_extract_kill`, each killed run is the real CLI in its own process, killed by a real SIGKILL chosen
without any hook in the product: a bootstrap (`_BOOT`) wraps a library function in the child and kills its own
process at the chosen point. One run is killed from outside as soon as its first checkpoint is on disk.
After every kill, a last.safetensors that exists must load (writes are atomic), and after the resume no temp
file is left in the run directory.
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
from conftest import REPO, write_grid_dir

from pipeline.store.synthetic import write_random_store
from policy.checkpoint import read_weights

pytestmark = pytest.mark.slow

PRESET = {
    "iterations": 12,
    "batch_size": 2,
    "lr": 1e-3,
    "eval_every": 4,
    "eval_limit": 2,
    "eval_batch_size": 4,
    "threads": 1,
    "seed": 3,
    "policy": {
        "hidden": 32,
        "heads": 2,
        "ffn": 64,
        "pano_layers": 1,
        "graph_layers": 2,
        "dropout": 0.0,
        "feat_dropout": 0.0,
    },
}
RUN_FILES = ("last.safetensors", "last.opt.pt", "best.safetensors", "metrics.jsonl", "config.json")

_BOOT = r"""
import os, signal, sys
mode, _, arg = os.environ["NAVGPT2_TEST_KILL_AT"].partition(":")

def die():
    os.kill(os.getpid(), signal.SIGKILL)

import policy.checkpoint as ck
import policy.train as tr
import pipeline.common.jsonio as jio

if mode == "after_checkpoint":  # k whole checkpoints (weights + training state) written
    real, done = tr.save_checkpoint, [0]
    def save_checkpoint(*a, **k):
        real(*a, **k)
        done[0] += 1
        if done[0] >= int(arg):
            die()
    tr.save_checkpoint = save_checkpoint
elif mode == "between_halves":  # checkpoint k: last.safetensors replaced, last.opt.pt not yet
    real, done = ck.atomic_write_bytes, [0]
    def write(path, data):
        if str(path).endswith("last.opt.pt"):
            done[0] += 1
            if done[0] >= int(arg):
                die()
        return real(path, data)
    ck.atomic_write_bytes = write
elif mode == "mid_write":  # checkpoint k: last.safetensors' temp file written, not yet renamed
    real_fsync, done = os.fsync, [0]
    def fsync(fd):
        name = os.readlink(f"/proc/self/fd/{fd}")
        if ".last.safetensors." in name:
            done[0] += 1
            if done[0] >= int(arg):
                die()
        return real_fsync(fd)
    jio.os.fsync = fsync
elif mode == "before_checkpoint":  # eval k done, metrics line + curve written, no checkpoint of it yet
    real, done = tr.save_checkpoint, [0]
    def save_checkpoint(*a, **k):
        done[0] += 1
        if done[0] >= int(arg):
            die()
        real(*a, **k)
    tr.save_checkpoint = save_checkpoint
else:
    raise SystemExit(f"unknown kill mode {mode}")

from cli import app
sys.argv = ["navgpt2", *sys.argv[1:]]
app()
"""


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("trainkill")
    write_grid_dir(root / "data")
    write_random_store(root / "store", root / "data", ["train", "val_seen", "val_unseen"], d_model=16, seed=0)
    (root / "preset.json").write_text(json.dumps(PRESET))
    return root


def _args(world: Path, out: Path, *extra: str) -> list[str]:
    return [
        "train-policy",
        "--store",
        str(world / "store"),
        "--data-dir",
        str(world / "data"),
        "--out",
        str(out),
        "--preset",
        str(world / "preset.json"),
        *extra,
    ]


def _env(**extra: str) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1", **extra}


def _run(args: list[str]) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "cli", *args],
        cwd=REPO,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]


def _killed(args: list[str], at: str) -> None:
    r = subprocess.run(
        [sys.executable, "-c", _BOOT, *args],
        cwd=REPO,
        env=_env(NAVGPT2_TEST_KILL_AT=at),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == -signal.SIGKILL, f"{at}: rc {r.returncode}\n{r.stderr[-3000:]}"


def canonical(name: str, raw: bytes):
    """A safetensors file as (parsed header, data bytes): safetensors writes its `__metadata__` map in a
    per-process random (hash) order, so equal checkpoints differ in raw bytes; everything else is compared raw."""
    if not name.endswith(".safetensors"):
        return raw
    n = int.from_bytes(raw[:8], "little")
    return json.loads(raw[8 : 8 + n]), raw[8 + n :]


def _files(run: Path) -> dict[str, object]:
    return {name: canonical(name, (run / name).read_bytes()) for name in RUN_FILES}


def _assert_loadable(run: Path) -> None:
    """What a kill leaves is never half a file: a present last.safetensors loads and names its iteration."""
    if (run / "last.safetensors").exists():
        _, meta = read_weights(run / "last.safetensors")
        assert meta.iteration in (4, 8, 12)
    if (run / "metrics.jsonl").exists():
        for line in (run / "metrics.jsonl").read_text().splitlines():
            json.loads(line)


@pytest.fixture(scope="module")
def reference(world, tmp_path_factory) -> dict[str, object]:
    run = tmp_path_factory.mktemp("ref") / "run"
    _run(_args(world, run))
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [4, 8, 12]
    assert not list(run.glob(".*.tmp"))
    return _files(run)


@pytest.mark.parametrize(
    "at",
    [
        "after_checkpoint:1",
        "after_checkpoint:2",
        "between_halves:1",
        "between_halves:2",
        "mid_write:2",
        "before_checkpoint:2",
    ],
)
def test_killed_then_resumed_equals_uninterrupted(world, reference, tmp_path, at):
    run = tmp_path / "run"
    _killed(_args(world, run), at)
    _assert_loadable(run)
    _run(_args(world, run, "--resume"))
    assert not list(run.glob(".*.tmp")), "a temp file was left behind"
    got = _files(run)
    for name in RUN_FILES:
        assert got[name] == reference[name], name


def test_killed_from_outside_after_first_checkpoint(world, reference, tmp_path):
    """A real external SIGKILL at whatever moment follows the first last.safetensors (no bootstrap)."""
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli", *_args(world, run)],
        cwd=REPO,
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.monotonic() + 240
    try:
        while not (run / "last.safetensors").exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.005)
        assert proc.poll() is None, "training ended before the kill"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    _assert_loadable(run)
    _run(_args(world, run, "--resume"))
    assert not list(run.glob(".*.tmp"))
    assert _files(run) == reference
