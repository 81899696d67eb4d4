"""A finished latent store of random float16 latents, in exactly the `LatentStore` layout, without a VLM.

For tests (tiny widths on hand-made graphs) and benchmarks (XL width 2048 on the 90 real R2R scans: 38,794
views, ~5 GB). The store is written chunk by chunk, so memory stays at one chunk (~2 MB) whatever its size. Its
manifest names a "synthetic" backbone with the width and seed, so its identity hash never equals that of an
extracted store (a policy trained on random latents is refused against real ones, and vice versa).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipeline.common.errors import InputError
from pipeline.common.jsonio import atomic_write_json
from pipeline.r2r.datadir import DataDir
from pipeline.store.extract import _open_rw
from pipeline.store.latents import MANIFEST_FILE, N_QUERY, SCHEMA_VERSION, STORAGE_DTYPE, TEXT_HASH, text_hash
from pipeline.store.plan import create_store, split_views

log = logging.getLogger(__name__)
EXTRA_TOKENS = 3  # a tokenizer splits words into a few more pieces than whitespace does


def _token_count(text: str, fixed: int | None) -> int:
    return fixed if fixed is not None else len(text.split()) + EXTRA_TOKENS


def write_random_store(
    path: str | Path,
    data_dir: str | Path,
    splits: Sequence[str],
    d_model: int,
    seed: int = 0,
    tokens_per_instruction: int | None = None,
    extra_annotations: Sequence[str | Path] = (),
    aligned: bool = True,
) -> Path:
    """Write a new store at `path` holding every candidate view and instruction of `splits`.

    `extra_annotations`: augmentation files (PREVALENT format) whose instructions are added too. `aligned`: the
    manifest's `aligned_latents` (views and words drawn from one distribution, so the match features are defined). Latents are
    N(0, 1) float16, a pure function of (seed, chunk), so the same call writes the same bytes.
    """
    import zarr

    path, data = Path(path), DataDir(data_dir)
    if d_model < 1:
        raise InputError("d_model", f"expected a positive width, got {d_model}")
    if tokens_per_instruction is not None and tokens_per_instruction < 1:
        raise InputError("tokens_per_instruction", f"expected >= 1, got {tokens_per_instruction}")
    if path.exists():
        raise InputError(path, "already exists; choose a new path for the synthetic store")
    views: dict[tuple[str, str, int], None] = {}
    instructions: dict[str, int] = {}
    texts: dict[str, str] = {}
    episodes = [ep for s in splits for ep in data.episodes(s)]
    episodes += [ep for f in extra_annotations for ep in data.episodes_from_file(f)]
    for split in splits:
        views.update(dict.fromkeys(split_views(data, split)))
    for ep in episodes:
        instructions.setdefault(ep.instr_id, _token_count(ep.instruction, tokens_per_instruction))
        texts.setdefault(ep.instr_id, ep.instruction)
    keys = list(views)
    create_store(path, d_model)
    g = _open_rw(path)
    n_views, n_tokens = len(keys), sum(instructions.values())
    g["views/latents"].resize((n_views, N_QUERY, d_model))
    g["instructions/latents"].resize((n_tokens, d_model))
    for name, col in (("views/scan", 0), ("views/viewpoint", 1), ("views/view_index", 2)):
        g[name].resize((n_views,))
        if keys:
            values = [k[col] for k in keys]
            g[name][:] = np.array(values, dtype=np.uint8) if col == 2 else np.array(values)
    g["instructions/instr_id"].resize((len(instructions),))
    g["instructions/offsets"].resize((len(instructions) + 1,))
    g[TEXT_HASH].resize((len(instructions),))
    if instructions:
        g["instructions/instr_id"][:] = np.array(list(instructions))
        g[TEXT_HASH][:] = np.array([text_hash(texts[i]) for i in instructions])
        g["instructions/offsets"][:] = np.concatenate([[0], np.cumsum(list(instructions.values()))])
    for kind, name, done, total in (
        (0, "views/latents", "views/done", n_views),
        (1, "instructions/latents", "instructions/done", n_tokens),
    ):
        arr = g[name]
        cs = arr.chunks[0]
        n_chunks = -(-total // cs)
        g[done].resize((n_chunks,))
        for c in range(n_chunks):
            rng = np.random.default_rng([seed, kind, c])
            rows = min(cs, total - c * cs)
            block = rng.standard_normal((rows, *arr.shape[1:]), dtype=np.float32).astype(STORAGE_DTYPE)
            arr[c * cs : c * cs + rows] = block
        if n_chunks:
            g[done][:] = np.ones(n_chunks, dtype=np.uint8)
    manifest = {
        "schema_version": SCHEMA_VERSION,
        "backbone": {"name": "synthetic", "family": "random", "d_model": d_model, "seed": seed},
        "prompts": {"synthetic": True},
        "compute_dtype": "none",
        "image_source": {"kind": "synthetic", "seed": seed},
        "splits": list(splits),
        "inputs": {},
        "extractions": 1,
        "storage_dtype": STORAGE_DTYPE,
        "n_query": N_QUERY,
        "shapes": {"views/latents": [n_views, N_QUERY, d_model], "instructions/latents": [n_tokens, d_model]},
        "code_version": "synthetic",
        "aligned_latents": aligned,
    }
    g.attrs.update({"manifest": manifest})
    atomic_write_json(path / MANIFEST_FILE, manifest)
    zarr.consolidate_metadata(path)
    log.info("synthetic store %s: %d views, %d instructions, d=%d", path, n_views, len(instructions), d_model)
    return path
