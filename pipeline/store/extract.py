"""`navgpt2 extract`: run the frozen VLM once over every candidate view and instruction of a split, into zarr.

The job is cut into units, one per zarr chunk (a chunk of view rows or of instruction-token rows). A unit is a
pure function of the plan, so it can run in this process or on any dask worker, be re-run after a crash, and
always write the same bytes into its own chunk: workers never share a chunk, so units need no locking. One
extraction at a time holds the store (`pipeline.store.lock`); a new store appears whole (`plan.create_store`).

Order of writes (why a SIGKILL at any moment is safe):
1. `_pending.json` (atomic) and the `pending` root attribute: from here on readers refuse the store;
2. arrays resized and the key tables of the new rows written (idempotent);
3. units whose `done` flag is unset are computed; each writes its chunk, then its flag (chunks are atomic);
4. manifest updated and `pending` removed, then metadata consolidated.
Re-running the same command finds `_pending.json`, redoes (2) and continues (3), skipping every unit a killed
run finished; a plan whose instruction texts no longer match the annotation file (the user fixed it) is rolled
back and made anew instead (`plan.roll_back`). A first extraction that fails before its plan is written leaves
no store behind. The finished store, arrays and manifest, depends only on the inputs and the completed commands.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.common import numerics
from pipeline.common.device import DEVICES, require_device
from pipeline.common.errors import InputError, check_int
from pipeline.common.jsonio import atomic_write_json, read_json
from pipeline.common.precision import default_compute_dtype
from pipeline.r2r.datadir import DataDir
from pipeline.store.latents import IDENTITY_KEYS, MANIFEST_FILE, N_QUERY, SCHEMA_VERSION, STORAGE_DTYPE
from pipeline.store.lock import LOCK_FILE, store_lock
from pipeline.store.plan import (  # noqa: F401 (split_views re-exported)
    create_store,
    make_plan,
    pending_units,
    roll_back,
    split_views,
    stale_plan,
)
from pipeline.store.provenance import backbone_fingerprint, code_version, file_sha256
from pipeline.vlm.presets import DEFAULT_BACKBONE
from pipeline.vlm.prompts import INSTRUCTION_TEMPLATE, VIEW_QUERY, view_prompt

log = logging.getLogger(__name__)
PENDING_FILE = "_pending.json"
DTYPES = ("auto", "bf16", "fp32")
WHERE = "extract config"  # what an InputError names; `pipeline.common.config.load` names the option


@dataclass(frozen=True)
class ExtractConfig:
    split: str  # annotation split whose scans and instructions are extracted
    data_dir: Path  # R2R-layout data dir
    store: Path  # zarr store to create or extend
    backbone: str = DEFAULT_BACKBONE  # preset name from manifests/backbones.json, or a backbone dir
    backbone_path: Path | None = None  # local HF directory of a real backbone (else the HF cache, offline)
    images: str = "demo"  # "demo" (render the demo world) | "mp3d:" + Matterport3D scans dir | image dir | .h5 | .lmdb
    workers: int = 0  # 0: this process; N: a dask LocalCluster of N single-thread workers
    scheduler: str | None = None  # address of an existing dask scheduler (multi-GPU, multi-node)
    device: str = "cpu"  # "cpu" | "cuda"
    # compute dtype of the frozen VLM; "auto" = the existing store's, else bf16 where it is native (AMX-BF16,
    # CUDA) and fp32 elsewhere (pipeline.common.precision); the manifest records the resolved one (`resolved_dtype`).
    # Latents are stored as float16 either way
    dtype: str = "auto"
    batch_size: int = 64  # views or instructions per forward pass
    query_text: str = VIEW_QUERY  # fixed Q-former text input for view latents

    def __post_init__(self) -> None:
        check_int(self.workers, WHERE, "workers", 0)
        check_int(self.batch_size, WHERE, "batch_size", 1)
        for name, allowed in (("dtype", DTYPES), ("device", DEVICES)):
            if getattr(self, name) not in allowed:
                raise InputError(
                    WHERE, f"expected one of {', '.join(allowed)}, got {getattr(self, name)!r}", field=name
                )


@dataclass
class ExtractSummary:
    split: str
    new_views: int
    new_instructions: int
    new_tokens: int
    n_views: int
    n_instructions: int
    n_tokens: int
    store_bytes: int
    seconds: float
    units: int
    resumed: bool = False
    skipped: int = 0  # planned units a killed run had finished (resume only)
    repaired: int = 0  # damaged chunks (marked by `--verify`) this run rewrote
    notes: list[str] = field(default_factory=list)

    def paragraph(self) -> str:
        rate = self.new_views / self.seconds if self.seconds > 0 else 0.0
        return (
            f"extract {self.split}: {self.new_views} new views and {self.new_instructions} new instructions "
            f"({self.new_tokens} tokens) in {self.seconds:.1f} s ({rate:.0f} views/s, {self.units} units"
            f"{f', resumed, {self.skipped} skipped as already done' if self.resumed else ''}"
            f"{f', {self.repaired} damaged chunks rewritten' if self.repaired else ''}); the store now holds {self.n_views} views and "
            f"{self.n_instructions} instructions ({self.n_tokens} tokens), {self.store_bytes / 1e6:.1f} MB on disk."
        )


def _open_rw(path: Path):
    import zarr

    return zarr.open_group(path, mode="r+", use_consolidated=False)


def resolved_dtype(cfg: ExtractConfig, old_manifest: dict | None) -> str:
    """`cfg.dtype`, with "auto" resolved: the compute dtype of the store being extended (`old_manifest`, so a
    store begun on a machine with native bf16 can be finished on one without), else `default_compute_dtype`."""
    if cfg.dtype != "auto":
        return cfg.dtype
    old = (old_manifest or {}).get("compute_dtype")
    return old if old in DTYPES[1:] else default_compute_dtype(cfg.device)


def _identity(cfg: ExtractConfig, fingerprint: dict, source_fp: dict, aligned: bool) -> dict:
    return {
        "schema_version": SCHEMA_VERSION,
        "backbone": fingerprint,
        "prompts": {"view": view_prompt(), "instruction": INSTRUCTION_TEMPLATE, "qformer_query": cfg.query_text},
        "compute_dtype": cfg.dtype,
        "image_source": source_fp,
        "numerics": numerics.record(),  # not part of the identity: the same latents up to rounding
        "aligned_latents": aligned,  # follows from the backbone, so no identity key: what the match features need
    }


def _check_identity(store: Path, old: dict, new: dict) -> None:
    for k in IDENTITY_KEYS:
        if old.get(k) != new.get(k):
            raise InputError(
                store,
                f"store was extracted with another {k} ({json.dumps(old.get(k))[:120]}); use a new --store for {json.dumps(new.get(k))[:120]}",
                field=k,
            )


def _remove_stale_partials(store: Path) -> None:
    """Delete the temporary files a writer killed mid-write leaves behind: zarr's LocalStore's `KEY.<uuid>.partial`
    and `atomic_write_json`'s `.NAME.<random>.tmp` (the plan, the manifest); without this a resumed store held more
    files than an uninterrupted one. Called at finalize, while the store is still pending and every unit has
    finished, so no write is in flight."""
    for path in [*store.rglob("*.partial"), *store.glob(".*.tmp")]:
        path.unlink(missing_ok=True)


def _finalize(
    store: Path, group, plan: dict, cfg: ExtractConfig, data: DataDir, old: dict | None, identity: dict
) -> dict:
    """Record the split in the manifest, drop `pending`, consolidate; the manifest is also written as JSON."""
    import zarr

    _remove_stale_partials(store)
    manifest = dict(old) if old else {**identity, "splits": [], "inputs": {}, "extractions": 0}
    manifest.update(identity)
    splits = list(manifest.get("splits", []))
    if cfg.split not in splits:
        splits.append(cfg.split)
    inputs = dict(manifest.get("inputs", {}))
    inputs[f"annotations/R2R_{cfg.split}.json"] = file_sha256(data.annotation_path(cfg.split))[:16]
    for scan in sorted({ep.scan for ep in data.episodes(cfg.split)}):
        inputs[f"connectivity/{scan}"] = file_sha256(data.connectivity_path(scan))[:16]
    from pipeline.store.units import make_source

    source = make_source(cfg.images, cfg.data_dir)
    if hasattr(source, "input_sha256"):  # the files rendered from (mp3d: skyboxes), by path under the scans dir
        read = source.input_sha256([(scan, vp) for scan, vp, _ in plan["views"]])
        inputs.update({f"skybox/{name}": sha for name, sha in read.items()})
    manifest.update(
        splits=splits,
        inputs=dict(sorted(inputs.items())),
        extractions=plan["epoch"],
        storage_dtype=STORAGE_DTYPE,
        n_query=N_QUERY,
        shapes={
            "views/latents": list(group["views/latents"].shape),
            "instructions/latents": list(group["instructions/latents"].shape),
        },
        code_version=code_version(),
    )
    attrs = dict(group.attrs)
    attrs.pop("pending", None)
    attrs["manifest"] = manifest
    group.attrs.put(attrs)  # one write of zarr.json: a kill never leaves the manifest half-replaced
    atomic_write_json(store / MANIFEST_FILE, manifest)
    zarr.consolidate_metadata(store)
    return manifest


def check_compute(cfg: ExtractConfig) -> None:
    """Refuse a device this machine lacks, and more local workers than its cores (or GPUs): a LocalCluster of
    100,000 processes would take the machine down rather than fail."""
    import torch

    require_device(cfg.device)
    if cfg.scheduler is None:
        have, unit = (
            (torch.cuda.device_count(), "GPUs") if cfg.device == "cuda" else (len(os.sched_getaffinity(0)), "cores")
        )
        if cfg.workers > have:
            raise InputError("--set workers", f"expected at most {have} (this machine's {unit}), got {cfg.workers}")


def run_extract(cfg: ExtractConfig) -> ExtractSummary:
    """Extract `cfg.split` into `cfg.store` (created if absent) under the store's writer lock; a full disk is one
    InputError, after which the store is pending and the same command resumes it."""
    from pipeline.vlm.presets import resolve_backbone

    t_start = time.perf_counter()
    check_compute(cfg)
    data = DataDir(cfg.data_dir)
    data.episodes(cfg.split)  # validate the split before touching the store
    backbone_dir = resolve_backbone(cfg.backbone, cfg.backbone_path)
    store = cfg.store
    if store.exists() and not (store / "zarr.json").is_file():
        raise InputError(store, "exists but is not a zarr store; choose another --store")
    from pipeline.store.units import source_fingerprint

    fingerprint = backbone_fingerprint(backbone_dir, cfg.backbone)
    source_fp = source_fingerprint(cfg.images, cfg.data_dir)  # validates --images before the store is touched
    created, drop = not store.exists(), False
    try:
        if created:
            create_store(store, fingerprint["d_model"])
        with store_lock(store):
            try:
                return _extract_locked(cfg, data, backbone_dir, (fingerprint, source_fp), t_start)
            except BaseException:
                drop = created and not (store / PENDING_FILE).exists()  # the empty skeleton this run made
                raise
    except OSError as e:
        if e.errno != errno.ENOSPC:
            raise
        raise InputError(
            store, "no space left on device; free some and re-run the same command to resume (finished units are kept)"
        ) from None
    finally:
        if drop:
            shutil.rmtree(store, ignore_errors=True)


def _extract_locked(cfg: ExtractConfig, data: DataDir, backbone_dir: Path, fps: tuple[dict, dict], t_start: float):
    from pipeline.store.units import WorkerContext, run_units

    store = cfg.store
    group = _open_rw(store)
    old_manifest = dict(group.attrs).get("manifest")
    cfg = dataclasses.replace(cfg, dtype=resolved_dtype(cfg, old_manifest))
    from pipeline.vlm.presets import aligned_latents

    identity = _identity(cfg, *fps, aligned_latents(backbone_dir))
    if old_manifest:
        _check_identity(store, old_manifest, identity)
    pending_path = store / PENDING_FILE
    resumed = pending_path.is_file()
    if resumed:
        plan = read_json(pending_path)
        if plan.get("split") != cfg.split or plan.get("identity") != identity:
            raise InputError(
                pending_path,
                f"an interrupted extraction of split {plan.get('split')!r} with other settings; re-run that command first",
            )
    if resumed and stale_plan(plan, data):
        log.info("%s: the annotations changed since the interrupted run planned; planning anew", store)
        roll_back(group, plan)
        resumed = False
    if not resumed:
        plan = make_plan(cfg.split, data, group, identity, backbone_dir)
        atomic_write_json(pending_path, plan, indent=None)
        group.attrs["pending"] = cfg.split
    units, skipped = pending_units(group, plan)
    ctx = WorkerContext(
        store=str(store),
        backbone_dir=str(backbone_dir),
        dtype=cfg.dtype,
        device=cfg.device,
        images=cfg.images,
        data_dir=str(cfg.data_dir),
        query_text=cfg.query_text,
        batch_size=cfg.batch_size,
    )
    n_new_views = len(plan["views"])
    run_units(units, ctx, workers=cfg.workers, scheduler=cfg.scheduler, total_views=n_new_views)
    _finalize(store, group, plan, cfg, data, old_manifest, identity)
    pending_path.unlink(missing_ok=True)
    g = _open_rw(store)
    return ExtractSummary(
        split=cfg.split,
        new_views=n_new_views,
        new_instructions=len(plan["instructions"]),
        new_tokens=sum(n for _, _, n in plan["instructions"]),
        n_views=int(g["views/latents"].shape[0]),
        n_instructions=int(g["instructions/instr_id"].shape[0]),
        n_tokens=int(g["instructions/latents"].shape[0]),
        store_bytes=sum(p.stat().st_size for p in store.rglob("*") if p.is_file() and p.name != LOCK_FILE),
        seconds=time.perf_counter() - t_start,
        units=len(units),
        resumed=resumed,
        skipped=skipped,
        repaired=sum(len(v) for v in plan.get("repair", {}).values()),
    )
