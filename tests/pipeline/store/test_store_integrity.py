"""Damage, full disks and two writers: checksummed chunks, `extract --verify`, ENOSPC, the store's writer lock."""

from __future__ import annotations

import errno
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr.storage._local as zarr_local
from conftest import write_feature_world
from typer.testing import CliRunner

from cli import app
from pipeline.common.errors import InputError
from pipeline.store import latents as store_module
from pipeline.store import plan as plan_module
from pipeline.store.checksums import has_checksums
from pipeline.store.extract import ExtractConfig, run_extract
from pipeline.store.latents import LatentStore
from pipeline.store.lock import LOCK_FILE, store_lock

SMALL = 32 * 128 * 2 * 8  # 8 views, 8 tokens x 4 per chunk: several chunks in the feature world


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    return write_feature_world(tmp_path_factory.mktemp("world"))


def _args(world: Path, store: Path, backbone: Path, split: str) -> list[str]:
    feats, bb = str(world / "feats.h5"), str(backbone)
    return ["extract", "--split", split, "--data-dir", str(world), "--store", str(store), "--images", feats,
            "--backbone-path", bb, "--set", "dtype=fp32", "--set", "batch_size=8"]  # fmt: skip


def _extract(world, store, backbone, split):
    return run_extract(
        ExtractConfig(
            split=split,
            data_dir=world,
            store=store,
            backbone_path=backbone,
            images=str(world / "feats.h5"),
            dtype="fp32",
            batch_size=8,
        )  # fmt: skip
    )


def _tree(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture
def small_chunks(monkeypatch):
    monkeypatch.setattr(store_module, "CHUNK_BYTES", SMALL)


@pytest.fixture
def reference(world, tiny_backbone, tmp_path, small_chunks) -> Path:
    store = tmp_path / "ref.zarr"
    _extract(world, store, tiny_backbone, "train")
    _extract(world, store, tiny_backbone, "val_seen")
    return store


def test_every_array_of_a_new_store_is_checksummed(reference):
    import zarr

    g = zarr.open_group(reference, mode="r")
    arrays = [a for grp in ("views", "instructions") for _, a in g[grp].arrays()]
    assert len(arrays) == 10 and all(has_checksums(a) for a in arrays)
    assert LatentStore(reference).view_latents([0]).shape == (1, 32, 128)


def test_flipped_or_truncated_chunk_is_one_line_naming_array_and_chunk(reference):
    views = reference / "views" / "latents" / "c" / "1" / "0" / "0"
    raw = bytearray(views.read_bytes())
    raw[len(raw) // 2] ^= 0x10
    views.write_bytes(bytes(raw))
    tokens = reference / "instructions" / "latents" / "c" / "0" / "0"
    tokens.write_bytes(tokens.read_bytes()[:-9])
    st = LatentStore(reference)
    st.view_latents([0])  # chunk 0 is intact
    with pytest.raises(InputError, match=r"ref.zarr/views/latents: chunk \(1, 0, 0\): checksum mismatch"):
        st.view_latents([8])
    iid = next(iter(st.instr_row))
    with pytest.raises(InputError, match=r"ref.zarr/instructions/latents: chunk \(0, 0\): checksum mismatch"):
        st.instruction_latents(iid)


def test_verify_lists_damage_and_extract_rewrites_exactly_those(reference, world, tiny_backbone, small_chunks):
    before, intact = _tree(reference), shutil.copytree(reference, reference.parent / "intact.zarr")
    damaged = ["views/latents/c/0/0/0", "views/latents/c/1/0/0", "instructions/done/c/0"]
    for key in damaged:
        path = reference / key
        path.write_bytes(path.read_bytes()[:-1] + bytes([path.read_bytes()[-1] ^ 1]))
    r = CliRunner().invoke(app, ["extract", "--verify", "--store", str(reference)])
    assert r.exit_code == 0, r.output
    lines = r.output.strip().splitlines()
    assert lines[:3] == [
        f"{reference}/views/latents: chunk (0, 0, 0): checksum mismatch",
        f"{reference}/views/latents: chunk (1, 0, 0): checksum mismatch",
        f"{reference}/instructions/done: chunk (0,): checksum mismatch",
    ]
    assert "3 damaged; 3 units marked not done" in lines[3]
    with pytest.raises(InputError, match="checksum mismatch"):
        LatentStore(reference).view_latents([0])
    summary = _extract(world, reference, tiny_backbone, "val_seen")
    assert summary.units == summary.repaired == 3 and summary.new_views == 0
    after = _tree(reference)
    changed = {k for k in before if before[k] != after.get(k)}
    # the rewritten chunks hold the same latents; their flags hold this run's epoch, the manifest its count
    # the token chunk whose flag was damaged mixes two extensions' rows: recomputed in one pass, equal to rounding
    assert {k for k in changed if "latents/c" in k} <= {*damaged, "instructions/latents/c/0/0"}
    a, b = LatentStore(reference), LatentStore(intact)
    np.testing.assert_array_equal(a.view_latents(np.arange(a.n_views)), b.view_latents(np.arange(b.n_views)))
    for iid in b.instr_row:
        np.testing.assert_allclose(a.instruction_latents(iid), b.instruction_latents(iid), atol=2e-3, rtol=2e-3)
    for key in damaged[:2]:
        assert after[key] == before[key]  # rows of one extension each: recomputed bit for bit
    r = CliRunner().invoke(app, ["extract", "--verify", "--store", str(reference)])
    assert r.exit_code == 0 and "0 damaged." in r.output


def test_store_without_checksums_still_reads(world, tiny_backbone, tmp_path, monkeypatch):
    from zarr.codecs import ZstdCodec

    monkeypatch.setattr(plan_module, "compressors", lambda: [ZstdCodec(level=0, checksum=False)])
    store = tmp_path / "old.zarr"
    _extract(world, store, tiny_backbone, "train")
    monkeypatch.undo()
    _extract(world, store, tiny_backbone, "val_seen")  # extending an old store keeps its codecs
    st = LatentStore(store)
    assert not has_checksums(st._views) and st.view_latents(np.arange(st.n_views)).shape[0] == st.n_views


def test_damaged_chunk_met_by_an_extension_is_one_cli_line(world, tiny_backbone, tmp_path):
    store = tmp_path / "s.zarr"
    assert CliRunner().invoke(app, _args(world, store, tiny_backbone, "train")).exit_code == 0
    chunk = store / "instructions" / "latents" / "c" / "0" / "0"  # val_seen adds rows to this partial chunk
    chunk.write_bytes(chunk.read_bytes()[:50])
    r = CliRunner().invoke(app, _args(world, store, tiny_backbone, "val_seen"))
    assert r.exit_code == 2
    assert r.stderr.strip().splitlines() == [
        f"error: {store}/instructions/latents: chunk (0, 0): checksum mismatch; run `navgpt2 extract --verify "
        f"--store {store}`, then re-run extract"
    ]


def test_full_disk_is_one_line_keeps_the_store_and_resumes(world, tiny_backbone, tmp_path, small_chunks, reference):
    store = tmp_path / "full.zarr"
    _extract(world, store, tiny_backbone, "train")
    kept = _tree(store)
    real, writes = zarr_local._put, []

    def put(path, value, exclusive=False):
        if "latents/c/" in str(path):
            writes.append(path)
            if len(writes) == 1:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(path, value, exclusive)

    zarr_local._put = put
    try:
        r = CliRunner().invoke(app, _args(world, store, tiny_backbone, "val_seen"))
    finally:
        zarr_local._put = real
    assert r.exit_code == 2
    assert r.stderr.strip().splitlines() == [
        f"error: {store}: no space left on device; free some and re-run the same command to resume (finished "
        "units are kept)"
    ]
    now = _tree(store)
    assert all(now[k] == v for k, v in kept.items() if "latents/c/" in k)  # the complete chunks are untouched
    assert not (store / LOCK_FILE).exists()
    with pytest.raises(InputError, match="interrupted"):
        LatentStore(store)
    r = CliRunner().invoke(app, _args(world, store, tiny_backbone, "val_seen"))
    assert r.exit_code == 0 and "resumed, 0 skipped as already done" in r.output
    assert _tree(store) == _tree(reference)


def test_tmpfs_full_disk(tmp_path):
    mnt = tmp_path / "tmpfs"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"mount -t tmpfs is not allowed here ({r.stderr.decode().strip()[:80]})")
    try:
        world = write_feature_world(tmp_path / "w")
        from pipeline.vlm.tiny import build_tiny_backbone

        bb = build_tiny_backbone(tmp_path / "bb", seed=0)
        r = CliRunner().invoke(app, _args(world, mnt / "s.zarr", bb, "train"))
        assert r.exit_code == 2 and "no space left on device" in r.stderr and len(r.stderr.splitlines()) == 1
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


_HOLD = r"""
import fcntl, json, os, socket, sys, time
fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT)
fcntl.flock(fd, fcntl.LOCK_EX)
os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname()}).encode())
print("held", flush=True)
time.sleep(60)
"""


def test_second_writer_refuses_naming_the_holder(world, tiny_backbone, tmp_path):
    store = tmp_path / "s.zarr"
    assert CliRunner().invoke(app, _args(world, store, tiny_backbone, "train")).exit_code == 0
    before = _tree(store)
    holder = subprocess.Popen([sys.executable, "-c", _HOLD, str(store / LOCK_FILE)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        r = CliRunner().invoke(app, _args(world, store, tiny_backbone, "val_seen"))
        assert r.exit_code == 2
        assert r.stderr.strip().splitlines() == [
            f"error: {store}: another extraction holds this store (pid {holder.pid} on host {socket.gethostname()}, "
            f"lock file {LOCK_FILE}); wait for it to finish"
        ]
        r = CliRunner().invoke(app, ["extract", "--verify", "--store", str(store)])
        assert r.exit_code == 2 and f"pid {holder.pid}" in r.stderr
    finally:
        holder.kill()
        holder.wait()
    assert {k: v for k, v in _tree(store).items() if k != LOCK_FILE} == before


def test_stale_lock_of_a_dead_pid_is_taken_over(world, tiny_backbone, tmp_path, caplog):
    store = tmp_path / "s.zarr"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)
    store.mkdir()
    (store / LOCK_FILE).write_text(f'{{"pid": {pid}, "host": "{socket.gethostname()}"}}')
    with caplog.at_level("INFO"), store_lock(store):
        assert f'"pid": {os.getpid()}' in (store / LOCK_FILE).read_text()
    assert f"took over a stale lock of pid {pid}" in caplog.text and "(not running)" in caplog.text
    assert not (store / LOCK_FILE).exists()
    shutil.rmtree(store)


def test_two_extract_processes_at_once_one_refuses(world, tiny_backbone, tmp_path):
    """Two real CLI processes start together on a new store: one extracts, the other exits 2 naming it."""
    from conftest import REPO

    store = tmp_path / "s.zarr"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "cli", *_args(world, store, tiny_backbone, "train")]
    procs = [subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]  # fmt: skip
    outs = [(p.wait(timeout=300), *p.communicate()) for p in procs]
    codes = sorted(rc for rc, _, _ in outs)
    if codes == [0, 0]:  # the first finished before the second took the lock: then it added nothing
        assert any("0 new views" in out for _, out, _ in outs)
    else:
        assert codes == [0, 2], outs
        err = next(e for rc, _, e in outs if rc == 2).strip().splitlines()
        winner = next(p.pid for p, (rc, _, _) in zip(procs, outs, strict=True) if rc == 0)
        assert len(err) == 1 and f"another extraction holds this store (pid {winner} on host" in err[0]
    one = tmp_path / "one.zarr"
    subprocess.run([*cmd[:3], *_args(world, one, tiny_backbone, "train")], cwd=REPO, env=env, check=True)
    assert _tree(store) == _tree(one)
