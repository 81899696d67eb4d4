"""SIGKILL `navgpt2 extract` at many moments, re-run the same command, and get the uninterrupted store byte for byte.

Each killed run is the real CLI in its own process, killed by a real SIGKILL. The moment is chosen without any
test hook in the product: a small bootstrap (`_BOOT`) wraps a library function in the child process, and that
wrapper sends SIGKILL to its own process at the chosen point, then runs `cli.app()` with the command's arguments.
The dask run is killed from outside (its whole process group) once the first chunk's flag is on disk.

The world is two scans of 8-neighbour grids: `train` needs two view chunks (256 rows each with the tiny backbone)
and a token chunk; `val_seen` adds a second scan, so its extension rewrites the last, partial view chunk.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, write_scan

from pipeline.common.errors import InputError
from pipeline.store.latents import LatentStore

pytestmark = pytest.mark.slow

_BOOT = r"""
import os, signal, sys, threading
mode, _, arg = os.environ["NAVGPT2_TEST_KILL_AT"].partition(":")

def die():
    os.kill(os.getpid(), signal.SIGKILL)

import zarr
import pipeline.store.extract as ex
import pipeline.store.units as eu

log_path = os.environ.get("NAVGPT2_TEST_UNIT_LOG")
if log_path:  # every unit's start and end, appended by whichever run computes it
    real_unit = eu.run_unit
    def logged(unit, ctx, *inputs):
        with open(log_path, "a") as f:
            f.write(f"start {unit.kind} {unit.chunk}\n")
        n = real_unit(unit, ctx, *inputs)
        with open(log_path, "a") as f:
            f.write(f"end {unit.kind} {unit.chunk}\n")
        return n
    eu.run_unit = logged

if mode == "run_units":  # plan written and arrays resized, no unit run
    eu.run_units = lambda *a, **k: die()
elif mode == "after_units":  # k whole units (chunk + flag) written
    real, done = eu.run_unit, [0]
    def run_unit(unit, ctx, *inputs):
        n = real(unit, ctx, *inputs)
        done[0] += 1
        if done[0] >= int(arg):
            die()
        return n
    eu.run_unit = run_unit
elif mode == "flag_write":  # a chunk written, its done flag not yet
    from zarr.core.array import Array
    real_set = Array.__setitem__
    def setitem(self, key, value):
        if self.path.endswith("done"):
            die()
        return real_set(self, key, value)
    Array.__setitem__ = setitem
elif mode == "timer":  # at a fixed time into the first unit: anywhere inside the forward passes or the write
    import time
    real, real_finalize = eu.run_unit, ex._finalize
    def run_unit(unit, ctx, *inputs):
        threading.Timer(float(arg), die).start()
        return real(unit, ctx, *inputs)
    def finalize(*a, **k):  # a fast machine may finish every unit first: the kill must still land before finalize
        time.sleep(60)
        return real_finalize(*a, **k)
    eu.run_unit = run_unit
    ex._finalize = finalize
elif mode == "attrs_put":  # finalize: root attributes replaced (one write), _pending.json still there
    from zarr.core.attributes import Attributes
    real_put = Attributes.put
    def put(self, d):
        real_put(self, d)
        die()
    Attributes.put = put
elif mode == "manifest_write":  # finalize: attributes final, manifest.json not written
    real_write = ex.atomic_write_json
    def write(path, obj, **kw):
        if str(path).endswith("manifest.json"):
            die()
        return real_write(path, obj, **kw)
    ex.atomic_write_json = write
elif mode == "create":  # a first extraction: the store's k-th array created, the others not
    from zarr.core.group import Group
    real_create, made = Group.create_array, [0]
    def create_array(self, *a, **k):
        made[0] += 1
        if made[0] > int(arg):
            die()
        return real_create(self, *a, **k)
    Group.create_array = create_array
elif mode == "tmp_json":  # inside an atomic JSON write: the temporary file written, not yet renamed
    import pipeline.common.jsonio as jio
    real_replace = jio.os.replace
    def replace(src, dst):
        if str(dst).endswith(arg):
            die()
        return real_replace(src, dst)
    jio.os.replace = replace
elif mode == "none":
    pass
elif mode == "consolidate":  # finalize: manifest.json written, metadata not consolidated, _pending.json kept
    zarr.consolidate_metadata = lambda *a, **k: die()
else:
    raise SystemExit(f"unknown kill mode {mode}")

from cli import app
sys.argv = ["navgpt2", *sys.argv[1:]]
app()
"""


def _grid(root: Path, scan: str, n: int) -> None:
    nodes = {f"{scan}{r}_{c}": (2.0 * c, 2.0 * r, 1.5) for r in range(n) for c in range(n)}
    steps = ((0, 1), (1, 0), (1, 1), (1, -1))
    edges = [
        (f"{scan}{r}_{c}", f"{scan}{r + dr}_{c + dc}")
        for r in range(n)
        for c in range(n)
        for dr, dc in steps
        if 0 <= r + dr < n and 0 <= c + dc < n
    ]
    write_scan(root, scan, nodes, edges)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """Scans 'big' (8x8) for train and 'small' (5x5) for val_seen, with HDF5 features of the candidate views only."""
    import h5py

    from pipeline.r2r.candidates import viewpoint_candidates
    from pipeline.r2r.datadir import DataDir

    root = tmp_path_factory.mktemp("killworld")
    _grid(root, "big", 8)
    _grid(root, "small", 5)
    ann = root / "annotations"
    ann.mkdir()
    for split, scan, n in (("train", "big", 8), ("val_seen", "small", 5)):
        recs = [
            {
                "distance": 2.0,
                "scan": scan,
                "path_id": f"{split}{k}",
                "path": [f"{scan}{k}_0", f"{scan}{k}_1"],
                "heading": 0.1 * k,
                "instructions": [f"walk ahead to door {k}", f"stop by lamp {k}"],
            }
            for k in range(n)
        ]
        (ann / f"R2R_{split}.json").write_text(json.dumps(recs))
    data, rng = DataDir(root), np.random.default_rng(0)
    with h5py.File(root / "feats.h5", "w") as f:
        for scan in ("big", "small"):
            g = data.graph(scan)
            for vp in g.viewpoints:
                ix = sorted({c.view_index for c in viewpoint_candidates(g, vp)})
                f[f"{scan}_{vp}"] = rng.standard_normal((len(ix), 257, 96)).astype(np.float16)
    return root


def _args(world: Path, store: Path, backbone: Path, split: str, workers: int = 0) -> list[str]:
    return [
        "extract",
        "--split",
        split,
        "--data-dir",
        str(world),
        "--store",
        str(store),
        "--images",
        str(world / "feats.h5"),
        "--backbone-path",
        str(backbone),
        "--set",
        "dtype=fp32",
        "--set",
        "batch_size=32",
        "--set",
        f"workers={workers}",
    ]


def _env(**extra: str) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), **extra}


def _run(args: list[str]) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "cli", *args], cwd=REPO, env=_env(), capture_output=True, text=True, timeout=300
    )
    assert r.returncode == 0, r.stderr[-3000:]


def _killed(args: list[str], at: str) -> None:
    """Run the CLI with the bootstrap; it must die by SIGKILL at `at`."""
    r = subprocess.run(
        [sys.executable, "-c", _BOOT, *args],
        cwd=REPO,
        env=_env(NAVGPT2_TEST_KILL_AT=at),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == -signal.SIGKILL, f"{at}: rc {r.returncode}\n{r.stderr[-3000:]}"


def _tree(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def _assert_refused(store: Path) -> None:
    """A reader never accepts an interrupted store."""
    with pytest.raises(InputError, match="interrupted|not a zarr store"):
        LatentStore(store)


@pytest.fixture(scope="module")
def reference(world, tiny_backbone, tmp_path_factory) -> dict[str, bytes]:
    """The uninterrupted store (train, then val_seen), same commands, never killed."""
    store = tmp_path_factory.mktemp("ref") / "latents.zarr"
    _run(_args(world, store, tiny_backbone, "train"))
    _run(_args(world, store, tiny_backbone, "val_seen"))
    assert LatentStore(store).n_views > 256 * 2  # three view chunks
    return _tree(store)


def test_killed_at_every_stage_then_rerun_is_byte_identical(world, tiny_backbone, reference, tmp_path):
    store = tmp_path / "latents.zarr"
    train, val = _args(world, store, tiny_backbone, "train"), _args(world, store, tiny_backbone, "val_seen")
    for at in ("run_units", "after_units:1", "flag_write", "timer:0.7"):
        _killed(train, at)
        _assert_refused(store)
    # what zarr leaves when a writer dies between its temporary file and the rename (seen once in CI, dask run)
    (store / "views" / "done" / "c").mkdir(parents=True, exist_ok=True)
    (store / "views" / "done" / "c" / "0.eb0409b1510d403fa366b64a54266ed7.partial").write_bytes(b"")
    _run(train)
    for at in ("after_units:1", "manifest_write", "consolidate"):
        _killed(val, at)
        _assert_refused(store)
    _run(val)
    assert _tree(store) == reference


def test_killed_while_finalize_rewrites_attributes(world, tiny_backbone, reference, tmp_path):
    store = tmp_path / "latents.zarr"
    _run(_args(world, store, tiny_backbone, "train"))
    val = _args(world, store, tiny_backbone, "val_seen")
    _killed(val, "attrs_put")
    _assert_refused(store)
    _run(val)
    assert _tree(store) == reference


def test_killed_dask_run_then_rerun_is_byte_identical(world, tiny_backbone, reference, tmp_path):
    """`--workers 2`: the scheduler process and its workers all die (one process group) after the first chunk."""
    store = tmp_path / "latents.zarr"
    train = _args(world, store, tiny_backbone, "train", workers=2)
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli", *train],
        cwd=REPO,
        env=_env(),
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    flags = store / "views" / "done" / "c"
    deadline = time.monotonic() + 240
    try:
        while not (flags.is_dir() and any(flags.iterdir())) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        assert proc.poll() is None, "extraction ended before the kill"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    _assert_refused(store)
    _run(train)
    _run(_args(world, store, tiny_backbone, "val_seen"))
    assert _tree(store) == reference


def _log(path: Path) -> list[tuple[str, str, int]]:
    return (
        [(w[0], w[1], int(w[2])) for w in (ln.split() for ln in path.read_text().splitlines())] if path.exists() else []
    )


def _killed_logged(args: list[str], at: str, log: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-c", _BOOT, *args],
        cwd=REPO,
        env=_env(NAVGPT2_TEST_KILL_AT=at, NAVGPT2_TEST_UNIT_LOG=str(log)),
        capture_output=True,
        text=True,
        timeout=300,
    )
    return r


def _kill_then_finish(args, store, tmp_path, rng, n_units, first_kills=()) -> list[int]:
    """Kill the command at seeded random moments until every unit is done, then run it to the end. Asserts that
    no run computes a unit a killed predecessor finished; returns the units left done after each kill."""
    finished: set[tuple[str, int]] = set()
    skipped_after_kill = []
    kills = list(first_kills)
    for k in range(4):
        log = tmp_path / f"{args[2]}.{len(skipped_after_kill)}.log"
        left = n_units - len(finished)
        if k < len(kills):
            at = kills[k]
        elif left and rng.random() < 0.5:
            at = f"after_units:{int(rng.integers(1, left + 1))}"
        elif left:
            at = f"timer:{rng.uniform(0.05, 1.5):.2f}"
        else:
            at = "tmp_json:manifest.json"
        r = _killed_logged(args, at, log)
        assert r.returncode == -signal.SIGKILL, f"{at}: rc {r.returncode}\n{r.stderr[-3000:]}"
        _assert_refused(store)
        events = _log(log)
        started = {(kd, c) for e, kd, c in events if e == "start"}
        assert not started & finished, f"{at}: recomputed {started & finished}"
        finished |= {(kd, c) for e, kd, c in events if e == "end"}
        skipped_after_kill.append(len(finished))
    log = tmp_path / f"{args[2]}.final.log"
    r = subprocess.run(
        [sys.executable, "-c", _BOOT, *args],
        cwd=REPO,
        env=_env(NAVGPT2_TEST_KILL_AT="none", NAVGPT2_TEST_UNIT_LOG=str(log)),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert not {(kd, c) for e, kd, c in _log(log)} & finished
    assert f"resumed, {len(finished)} skipped as already done" in r.stdout
    return skipped_after_kill


def test_random_kills_never_redo_finished_units_and_end_identical(world, tiny_backbone, reference, tmp_path):
    """Kills at seeded random moments of a first extraction (store creation included) and of an extension, plus
    one inside an atomic JSON write: no finished unit is recomputed, and the store equals the uninterrupted one."""
    rng = np.random.default_rng(33)
    store = tmp_path / "latents.zarr"
    train, val = _args(world, store, tiny_backbone, "train"), _args(world, store, tiny_backbone, "val_seen")
    first = (f"create:{int(rng.integers(1, 9))}", "tmp_json:_pending.json")
    skipped_train = _kill_then_finish(train, store, tmp_path, rng, 3, first)
    skipped_val = _kill_then_finish(val, store, tmp_path, rng, 3)
    print(f"units done (skipped by the next run) after each kill: train {skipped_train}, val_seen {skipped_val}")
    assert _tree(store) == reference
    assert not list(tmp_path.glob(".latents.zarr.creating-*"))
