"""What an extraction computes: the store's empty layout, the plan of new rows, and the units still to run.

A plan (written to `_pending.json` before any array changes) holds the split, the store identity, the epoch (the
number of completed extractions + 1), the rows present before it and the keys and texts of the new rows, and the
chunks marked damaged (`done` flag 0, see `pipeline.store.checksums.verify_store`) that it rewrites. A resumed run
reads the same plan, so it computes the same units and skips the ones a killed predecessor finished.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import NamedTuple

import numpy as np

from pipeline.common.errors import InputError
from pipeline.r2r.candidates import viewpoint_candidates
from pipeline.r2r.datadir import DataDir
from pipeline.store.checksums import chunk_present, compressors
from pipeline.store.latents import N_QUERY, STORAGE_DTYPE, TEXT_HASH, text_hash, token_chunk_rows, view_chunk_rows
from pipeline.vlm.prompts import NAV_TOKENS

KEY_CHUNK = 1 << 16
# Most latent rows (LLM tokens between the markers) one instruction may have; R2R's longest has under 200. A
# longer one is refused before anything is written: the LLM's attention over it would not fit in memory.
MAX_INSTRUCTION_TOKENS = 512


class Unit(NamedTuple):
    kind: str  # "views" | "tokens"
    chunk: int
    lo: int  # first row it computes: the chunk's start, or the plan's first new row inside it


def split_views(data: DataDir, split: str) -> list[tuple[str, str, int]]:
    """(scan, viewpoint, view_index) of every distinct candidate view of every scan the split uses."""
    scans = sorted({ep.scan for ep in data.episodes(split)})
    keys = []
    for scan in scans:
        g = data.graph(scan)
        for vp in g.viewpoints:
            keys.extend((scan, vp, ix) for ix in sorted({c.view_index for c in viewpoint_candidates(g, vp)}))
    return keys


def create_store(path: Path, d_model: int) -> None:
    """The empty store, built beside `path` and renamed into place: it appears whole or not at all. If another
    process created `path` first, its store is kept."""
    import zarr

    from pipeline.store.lock import pid_alive

    blocker = next((p for p in (path.parent, *path.parent.parents) if p.exists() and not p.is_dir()), None)
    if blocker is not None:
        raise InputError(blocker, f"is a file, not a directory: cannot create the store {path} inside it")
    path.parent.mkdir(parents=True, exist_ok=True)
    for old in path.parent.glob(f".{path.name}.creating-*"):  # left by a creator killed before its rename
        pid = old.name.rpartition("-")[2]
        if pid.isdigit() and not pid_alive(int(pid)):
            shutil.rmtree(old, ignore_errors=True)
    tmp = path.parent / f".{path.name}.creating-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    g = zarr.open_group(tmp, mode="w-")
    vc, tc, comp = view_chunk_rows(d_model), token_chunk_rows(d_model), compressors()
    g.create_array(
        "views/latents",
        shape=(0, N_QUERY, d_model),
        chunks=(vc, N_QUERY, d_model),
        dtype=STORAGE_DTYPE,
        compressors=comp,
    )
    for name, dtype in (
        ("views/scan", str),
        ("views/viewpoint", str),
        ("instructions/instr_id", str),
        (TEXT_HASH, str),
    ):
        g.create_array(name, shape=(0,), chunks=(KEY_CHUNK,), dtype=dtype, compressors=comp)
    g.create_array("views/view_index", shape=(0,), chunks=(KEY_CHUNK,), dtype="uint8", compressors=comp)
    g.create_array("views/done", shape=(0,), chunks=(1,), dtype="uint8", compressors=comp)
    g.create_array(
        "instructions/latents", shape=(0, d_model), chunks=(tc, d_model), dtype=STORAGE_DTYPE, compressors=comp
    )
    g.create_array("instructions/offsets", shape=(1,), chunks=(KEY_CHUNK,), dtype="int64", compressors=comp)
    g.create_array("instructions/done", shape=(0,), chunks=(1,), dtype="uint8", compressors=comp)
    try:
        os.rename(tmp, path)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
        if not (path / "zarr.json").is_file():
            raise


def _damaged(group, latents: str, done: str, n_rows: int) -> list[int]:
    """Chunks holding rows below `n_rows` whose flag is 0 (marked damaged by `--verify`) or whose latent chunk
    is absent from disk (deleted: zarr would read it as zeros)."""
    arr, flags = group[latents], group[done][:]
    root = group.store.root
    n = min(len(flags), -(-n_rows // arr.chunks[0]))
    return [c for c in range(n) if flags[c] == 0 or not chunk_present(root, arr, (c,) + (0,) * (arr.ndim - 1))]


def _repair_texts(group, data: DataDir, splits: list[str], chunks: list[int], cs: int) -> dict[str, str]:
    """Instruction texts of every instruction overlapping the token chunks to repair, from the store's splits;
    refuses one whose text is not the one extracted (its stored text hash differs)."""
    if not chunks:
        return {}
    offsets, ids = group["instructions/offsets"][:], group["instructions/instr_id"][:]
    want = set()
    for c in chunks:
        first = int(np.searchsorted(offsets, c * cs, side="right")) - 1
        last = int(np.searchsorted(offsets, (c + 1) * cs, side="left"))
        want.update(str(i) for i in ids[first:last])
    texts = {ep.instr_id: ep.instruction for s in splits for ep in data.episodes(s) if ep.instr_id in want}
    missing = sorted(want - set(texts))
    if missing:
        raise InputError(
            group.store.root,
            f"cannot recompute damaged token chunks: instruction {missing[0]} is in no split of the data dir",
        )
    if TEXT_HASH in group:
        stored = dict(zip((str(i) for i in ids), (str(h) for h in group[TEXT_HASH][:]), strict=True))
        changed = sorted(i for i, t in texts.items() if stored[i] not in ("", text_hash(t)))
        if changed:
            raise InputError(
                group.store.root,
                f"cannot recompute damaged token chunks: the text of instruction {changed[0]} changed since it was "
                "extracted; re-extract into a new --store",
            )
    return texts


def _checked_texts(split: str, data: DataDir, group) -> list[tuple[str, str]]:
    """(instr_id, text) of the split's instructions not yet in the store. Refuses, naming the annotation file and
    the instr_id, a text holding one of NavGPT-2's special tokens (it would break the prompt's markers) and an
    instr_id already in the store with another text (its latents would be stale; a store without text hashes,
    made before them, cannot tell)."""
    ann = data.annotation_path(split)
    ids = [str(i) for i in group["instructions/instr_id"][:]]
    hashes = [str(h) for h in group[TEXT_HASH][:]] if TEXT_HASH in group else [""] * len(ids)
    have = dict(zip(ids, hashes, strict=True))
    new = []
    for ep in data.episodes(split):
        bad = [t for t in NAV_TOKENS if t in ep.instruction]
        if bad:
            raise InputError(
                ann, f"instruction holds the reserved token {bad[0]!r}", record=ep.instr_id, field="instructions"
            )
        if ep.instr_id not in have:
            new.append((ep.instr_id, ep.instruction))
        elif have[ep.instr_id] and have[ep.instr_id] != text_hash(ep.instruction):
            raise InputError(
                ann,
                f"text differs from the one extracted into {group.store.root} under this instr_id; use a new --store",
                record=ep.instr_id,
                field="instructions",
            )
    return new


def make_plan(split: str, data: DataDir, group, identity: dict, backbone_dir: Path) -> dict:
    """The plan of extracting `split` into `group` (see the module docstring); refuses bad instruction texts
    (`_checked_texts`) and one of more than `MAX_INSTRUCTION_TOKENS` tokens before anything is written."""
    from pipeline.vlm.loading import instruction_token_counts

    have_views = set(
        zip(
            group["views/scan"][:].tolist(),
            group["views/viewpoint"][:].tolist(),
            group["views/view_index"][:].tolist(),
            strict=True,
        )
    )
    new_views = [k for k in split_views(data, split) if k not in have_views]
    new_instr = _checked_texts(split, data, group)
    lengths = instruction_token_counts(backbone_dir, [t for _, t in new_instr]) if new_instr else []
    for (iid, _), n in zip(new_instr, lengths, strict=True):
        if n > MAX_INSTRUCTION_TOKENS:
            raise InputError(
                data.annotation_path(split),
                f"instruction of {n} tokens, at most {MAX_INSTRUCTION_TOKENS}; shorten it",
                record=iid,
                field="instructions",
            )
    n_views0 = int(group["views/latents"].shape[0])
    offsets0 = group["instructions/offsets"][:]
    manifest = dict(group.attrs).get("manifest") or {}
    repair = {
        "views": _damaged(group, "views/latents", "views/done", n_views0),
        "tokens": _damaged(group, "instructions/latents", "instructions/done", int(offsets0[-1])),
    }
    texts = _repair_texts(
        group, data, manifest.get("splits", []), repair["tokens"], group["instructions/latents"].chunks[0]
    )
    return {
        "split": split,
        "identity": identity,
        "epoch": int(manifest.get("extractions", 0)) + 1,
        "views_before": n_views0,
        "views": [list(k) for k in new_views],
        "tokens_before": int(offsets0[-1]),
        "instructions_before": len(offsets0) - 1,
        "instructions": [[i, t, int(n)] for (i, t), n in zip(new_instr, lengths, strict=True)],
        "repair": repair,
        "repair_texts": texts,
    }


def stale_plan(plan: dict, data: DataDir) -> bool:
    """Whether a saved plan's instruction texts differ from the annotation file's now (it was edited since)."""
    texts = {ep.instr_id: ep.instruction for ep in data.episodes(plan["split"])}
    return any(texts.get(i) != t for i, t, _ in plan["instructions"])


def roll_back(group, plan: dict) -> None:
    """Undo what `pending_units` did for `plan`: arrays back to the rows before it, the flags of its new chunks
    dropped and the flag of a chunk it shared with older rows set to an older epoch, so that a new plan of the
    same epoch recomputes every row the old one planned. Idempotent; rows before the plan are untouched."""
    epoch = plan["epoch"]
    v0, t0, i0 = plan["views_before"], plan["tokens_before"], plan["instructions_before"]
    for name, n in (
        ("views/latents", v0),
        ("views/scan", v0),
        ("views/viewpoint", v0),
        ("views/view_index", v0),
        ("instructions/latents", t0),
        ("instructions/instr_id", i0),
        ("instructions/offsets", i0 + 1),
        (TEXT_HASH, i0),
    ):
        if name in group:
            arr = group[name]
            arr.resize((n, *arr.shape[1:]))
    for done, n_rows, cs in (
        ("views/done", v0, group["views/latents"].chunks[0]),
        ("instructions/done", t0, group["instructions/latents"].chunks[0]),
    ):
        flags = group[done]
        n_chunks = -(-n_rows // cs)
        flags.resize((min(n_chunks, flags.shape[0]),))
        if n_rows % cs and n_chunks <= flags.shape[0] and flags[n_chunks - 1] == epoch:
            flags[n_chunks - 1] = epoch - 1  # >= 1: rows before the plan mean an earlier extraction


def pending_units(group, plan: dict) -> tuple[list[Unit], int]:
    """Resize arrays, write the new rows' keys (idempotent), and list the units not yet done in this epoch, with
    the number of planned units skipped because their flag already holds this epoch (finished by a killed run).

    A unit's `done` flag holds the epoch (extension number) that wrote it, so the chunk that already held rows
    before this extension (flag = an older epoch) is redone for its new rows, and chunks finished before a
    crash (flag = this epoch) are not. A chunk to repair is recomputed from its first row.
    """
    v0, views = plan["views_before"], plan["views"]
    t0, instr = plan["tokens_before"], plan["instructions"]
    i0, epoch = plan["instructions_before"], plan["epoch"]
    repair = plan.get("repair", {})
    n_views = v0 + len(views)
    n_tok = t0 + sum(n for _, _, n in instr)
    lat, tok = group["views/latents"], group["instructions/latents"]
    lat.resize((n_views, *lat.shape[1:]))
    tok.resize((n_tok, tok.shape[1]))
    for name, col in (("views/scan", 0), ("views/viewpoint", 1), ("views/view_index", 2)):
        arr = group[name]
        arr.resize((n_views,))
        if views:
            values = [k[col] for k in views]
            arr[v0:n_views] = np.array(values, dtype=np.uint8) if col == 2 else np.array(values)
    ids, offs = group["instructions/instr_id"], group["instructions/offsets"]
    ids.resize((i0 + len(instr),))
    offs.resize((i0 + len(instr) + 1,))
    if TEXT_HASH in group:  # absent in stores made before text hashes
        group[TEXT_HASH].resize((i0 + len(instr),))
        if instr:
            group[TEXT_HASH][i0:] = np.array([text_hash(t) for _, t, _ in instr])
    if instr:
        ids[i0:] = np.array([i for i, _, _ in instr])
        offs[i0 + 1 :] = t0 + np.cumsum([n for _, _, n in instr])
    units, skipped = [], 0
    for kind, done, lo, hi, cs in (
        ("views", "views/done", v0, n_views, lat.chunks[0]),
        ("tokens", "instructions/done", t0, n_tok, tok.chunks[0]),
    ):
        flags = group[done]
        n_chunks = -(-hi // cs)
        flags.resize((n_chunks,))
        fixes = set(repair.get(kind, []))
        chunks = sorted(fixes | set(range(lo // cs, n_chunks) if hi > lo else ()))
        state = flags[:]
        for c in chunks:
            if state[c] == epoch:
                skipped += 1
            else:
                units.append(Unit(kind, c, c * cs if c in fixes else max(c * cs, lo)))
    return units, skipped
