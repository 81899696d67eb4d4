"""The worker side of extraction: one unit = one zarr chunk of view rows or instruction-token rows.

A unit reads its rows' keys from the store and the instruction texts from `_pending.json`, runs the frozen VLM
and writes its chunk, then its `done` flag. The model is loaded once per process (`_worker_state`). Units run
in this process or as tasks of a dask.distributed cluster; both paths call `run_unit`, so the bytes are the
same (dask workers run torch with one thread each). In this process the next view unit's images are loaded on a
thread while the model runs the current one (`_pipelined`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from pipeline.common import numerics
from pipeline.common.errors import InputError
from pipeline.common.jsonio import read_json
from pipeline.r2r.candidates import viewpoint_candidates
from pipeline.r2r.datadir import DataDir
from pipeline.store.checksums import chunk_error, chunk_present, missing_chunk_error

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class WorkerContext:
    store: str
    backbone_dir: str
    dtype: str
    device: str
    images: str
    data_dir: str
    query_text: str
    batch_size: int


def make_source(images: str, data_dir: str | Path):
    """The image source named by `--images`: demo renderer, Matterport3D skyboxes (`mp3d:DIR`), image dir, HDF5 or
    LMDB features."""
    from pipeline.store import images as img

    if images == "demo":
        from pipeline.demo.render import DemoRenderer

        return img.RendererSource(DemoRenderer(Path(data_dir)).render)
    if images.startswith(img.SkyboxSource.PREFIX):
        return img.SkyboxSource(images[len(img.SkyboxSource.PREFIX) :], data_dir)
    path = Path(images)
    if path.suffix in (".h5", ".hdf5"):
        return img.HDF5FeatureSource(path)
    if path.suffix == ".lmdb":
        return img.LMDBFeatureSource(path)
    if path.is_dir():
        return img.ImageDirSource(path)
    raise InputError(
        path,
        "expected 'demo', 'mp3d:' + a Matterport3D scans dir, a directory of view images, an .h5/.hdf5 or an .lmdb feature file",
    )


def source_fingerprint(images: str, data_dir: str | Path) -> dict:
    src = make_source(images, data_dir)
    return {"kind": src.kind, "fingerprint": src.fingerprint()}


@cache
def _worker_state(ctx: WorkerContext):
    """Model, image source and data dir, loaded once per process."""
    import torch

    from pipeline.vlm.backbone import FrozenVLM

    dtype = torch.bfloat16 if ctx.dtype == "bf16" else torch.float32
    model = FrozenVLM.load(Path(ctx.backbone_dir), device=ctx.device, dtype=dtype)
    return model, make_source(ctx.images, ctx.data_dir), DataDir(ctx.data_dir)


@cache
def _read_plan(path: str, stamp: tuple[int, int]) -> dict:
    """The plan of the extraction under way; keyed by the file's mtime and size, so a new run is re-read."""
    return read_json(path)


def _plan(ctx: WorkerContext) -> dict:
    path = Path(ctx.store) / "_pending.json"
    st = path.stat()
    return _read_plan(str(path), (st.st_mtime_ns, st.st_size))


def _open(ctx: WorkerContext):
    import zarr

    return zarr.open_group(ctx.store, mode="r+", use_consolidated=False)


@dataclass
class ViewInputs:
    """What a view unit feeds the model: rows lo..hi of the store, as preprocessed pixel batches or ViT features.

    Loading (rendering or reading images, resizing) is the half of a unit that does not need the model, so the
    in-process path prepares the next unit's inputs on a thread while the model runs this one (`_pipelined`)."""

    chunk: int
    lo: int
    hi: int
    batches: list  # torch pixel batches [b, 3, 224, 224], or numpy ViT feature batches [b, 257, Dv]
    features: bool  # True: `batches` hold precomputed ViT features


def load_view_inputs(ctx: WorkerContext, chunk: int, lo: int) -> ViewInputs:
    """The inputs of view rows `lo` .. the chunk's end, keyed by the store's key arrays (written before any unit)."""
    model, source, data = _worker_state(ctx)
    g = _open(ctx)
    lat = g["views/latents"]
    hi = min((chunk + 1) * lat.chunks[0], lat.shape[0])
    cols = (g["views/scan"][lo:hi], g["views/viewpoint"][lo:hi], g["views/view_index"][lo:hi])
    keys = [(str(s), str(v), int(i)) for s, v, i in zip(*cols, strict=True)]
    pixels, feats = [], []
    k = 0
    while k < len(keys):
        scan, vp = keys[k][0], keys[k][1]
        j = k
        while j < len(keys) and keys[j][0] == scan and keys[j][1] == vp:
            j += 1
        all_ix = sorted({c.view_index for c in viewpoint_candidates(data.graph(scan), vp)})
        batch = source.load(scan, vp, all_ix)
        pick = [all_ix.index(int(key[2])) for key in keys[k:j]]
        if batch.vit_features is not None:
            shape = tuple(batch.vit_features.shape[1:])
            if shape != (model.n_patches, model.vision_hidden):
                raise InputError(
                    ctx.images,
                    f"features of shape {shape}, expected ({model.n_patches}, {model.vision_hidden}) for backbone "
                    f"{model.name} (tokens x ViT width)",
                    record=f"{scan}_{vp}",
                )
            feats.extend(batch.vit_features[pick])
        else:
            pixels.extend(batch.pixels[pick])
        k = j
    bs = ctx.batch_size
    if feats:
        return ViewInputs(chunk, lo, hi, [np.stack(feats[b : b + bs]) for b in range(0, len(feats), bs)], True)
    batches = [model.preprocess(list(pixels[b : b + bs])) for b in range(0, len(pixels), bs)]
    return ViewInputs(chunk, lo, hi, batches, False)


def write_view_unit(ctx: WorkerContext, inputs: ViewInputs) -> int:
    """Run the model on a unit's inputs and write its chunk, then its `done` flag."""
    (model, _, _), plan = _worker_state(ctx), _plan(ctx)
    g = _open(ctx)
    if inputs.features:
        out = [model.view_latents(None, query_text=ctx.query_text, vit_features=x) for x in inputs.batches]
    else:
        out = [model.view_latents(x, query_text=ctx.query_text) for x in inputs.batches]
    g["views/latents"][inputs.lo : inputs.hi] = np.concatenate([o.float().cpu().numpy() for o in out]).astype(
        np.float16
    )
    g["views/done"][inputs.chunk] = plan["epoch"]
    return inputs.hi - inputs.lo


def _token_unit(ctx: WorkerContext, chunk: int, lo: int) -> int:
    """Token rows `lo` .. the chunk's end: every instruction overlapping them, in batches from the first one."""
    (model, _, _), plan = _worker_state(ctx), _plan(ctx)
    g = _open(ctx)
    tok = g["instructions/latents"]
    hi = min((chunk + 1) * tok.chunks[0], tok.shape[0])
    starts = g["instructions/offsets"][:]  # [n_instr + 1]
    first = int(np.searchsorted(starts, lo, side="right")) - 1
    last = int(np.searchsorted(starts, hi, side="left"))
    texts = {i: t for i, t, _ in plan["instructions"]} | plan.get("repair_texts", {})
    ids = [str(i) for i in g["instructions/instr_id"][first:last]]
    instr = [(i, texts[i], int(starts[first + k + 1] - starts[first + k])) for k, i in enumerate(ids)]
    todo = instr
    rows = []
    for b in range(0, len(todo), ctx.batch_size):
        part = todo[b : b + ctx.batch_size]
        for (iid, _, n), lat in zip(part, model.instruction_latents([t for _, t, _ in part]), strict=True):
            if lat.shape[0] != n:
                raise InputError(
                    ctx.store, f"instruction {iid}: {lat.shape[0]} latent tokens, planned {n} (tokenizer changed?)"
                )
            rows.append(lat.float().cpu().numpy())
    block = np.concatenate(rows)  # tokens starts[first] .. starts[last]
    a = lo - int(starts[first])
    tok[lo:hi] = block[a : a + (hi - lo)].astype(np.float16)
    g["instructions/done"][chunk] = plan["epoch"]
    return 0


def run_unit(unit, ctx: WorkerContext, inputs: ViewInputs | None = None) -> int:
    """Compute and write one unit; returns the number of views it wrote (0 for token units). A view unit's
    inputs may come already loaded (`_pipelined`), else they are loaded here. Rewriting part of a chunk reads it
    first: a damaged one is the one-line `chunk_error`, an absent one (it would read as zeros)
    `missing_chunk_error`."""
    arr = _open(ctx)["views/latents" if unit.kind == "views" else "instructions/latents"]
    coords = (unit.chunk,) + (0,) * (arr.ndim - 1)
    if unit.lo > unit.chunk * arr.chunks[0] and not chunk_present(ctx.store, arr, coords):
        raise missing_chunk_error(ctx.store, arr, coords)
    try:
        if unit.kind != "views":
            return _token_unit(ctx, unit.chunk, unit.lo)
        return write_view_unit(ctx, inputs if inputs is not None else load_view_inputs(ctx, unit.chunk, unit.lo))
    except ValueError as e:
        if "checksum" not in str(e):
            raise
        raise chunk_error(ctx.store, arr, coords, e) from None


def _dask_unit(unit, ctx: WorkerContext) -> int:
    import torch

    torch.set_num_threads(1)
    return run_unit(unit, ctx)


def run_units(units, ctx: WorkerContext, *, workers: int, scheduler: str | None, total_views: int) -> None:
    """All units, in this process or on dask, with a progress bar in views/s."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    if not units:
        return
    t0 = time.perf_counter()
    done_views = 0
    columns = (
        TextColumn("extract"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"),
        TimeRemainingColumn(),
    )
    with Progress(*columns, transient=True) as bar:
        task = bar.add_task("units", total=len(units), rate="")

        def tick(n_views: int) -> None:
            nonlocal done_views
            done_views += n_views
            bar.update(task, advance=1, rate=f"{done_views / max(time.perf_counter() - t0, 1e-9):.0f} views/s")

        if workers == 0 and scheduler is None:
            import torch

            # reproducible numerics: the model runs on one thread, as a dask worker does, on any machine (the
            # thread count changes the last bits of the latents)
            threads = torch.get_num_threads()
            if numerics.mode() == "reproducible":
                torch.set_num_threads(1)
            try:
                for n_views in _pipelined(units, ctx):
                    tick(n_views)
            finally:
                torch.set_num_threads(threads)
            return
        from dask.distributed import Client, LocalCluster, as_completed

        cluster = (
            None
            if scheduler
            else LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
        )
        try:
            try:
                client = Client(scheduler or cluster)
            except OSError as e:  # an address that answers nothing: name the option, not "output"
                if not scheduler:
                    raise
                raise InputError("--set scheduler", f"cannot reach a dask scheduler at {scheduler} ({e})") from None
            with client:
                futures = client.map(_dask_unit, units, ctx=ctx, pure=False)
                for f in as_completed(futures):
                    tick(f.result())
        finally:
            if cluster is not None:
                cluster.close()


def _pipelined(units, ctx: WorkerContext):
    """Run units in this process, loading the next view unit's inputs on a thread while the model runs this one.

    Why: loading is most of a demo unit. On the 2-core AVX2 machine, val_unseen of the default demo world
    (1,320 views) spent 15.5 s rendering and resizing and 8-10 s in the model, one after the other (28 s). With
    one loader thread and the model on the other cores it takes 17-18 s; the demo's three splits, 138 s -> 107 s.
    The model gets one thread less than torch's default while the loader runs: sharing both cores with it was
    slower (24 s), and so were two loader threads (21 s: the renderer holds the GIL between its numpy kernels).
    The bytes written are the same: each unit's inputs and model calls are unchanged (tested). Yields the views
    written per unit.
    """
    from concurrent.futures import ThreadPoolExecutor

    import torch

    views = [u for u in units if u.kind == "views"]
    _worker_state(ctx)  # load the model here, not in two threads at once
    threads = torch.get_num_threads()
    torch.set_num_threads(max(1, threads - 1) if views else threads)
    try:
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="load-views") as pool:
            ahead = pool.submit(load_view_inputs, ctx, views[0].chunk, views[0].lo) if views else None
            for u in units:  # token units need no loading: they run while the first view unit loads
                if u.kind != "views":
                    yield run_unit(u, ctx)
            for i in range(len(views)):
                inputs = ahead.result()
                ahead = (
                    pool.submit(load_view_inputs, ctx, views[i + 1].chunk, views[i + 1].lo)
                    if i + 1 < len(views)
                    else None
                )
                yield run_unit(views[i], ctx, inputs)
    finally:
        torch.set_num_threads(threads)
