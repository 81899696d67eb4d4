"""Diagnostic: how much can vision add on the demo world if the view latents were perfect?

Copies an extracted demo store and replaces every view latent with an *oracle* encoding of what the view shows,
from the world's own labels (`pipeline.demo.captions.DemoLabeller`, the renderer's ray caster): one token per
fact - each destination of the view's candidates (kind + room type) and each visible object (colour + type) -
as sums of fixed random N(0, 1) embeddings, the remaining tokens zero. The instruction latents are the store's
own (the backbone's LLM), so a policy trained on the oracle store still has to learn which instruction words
name which facts, but never has to decode them from pixels. With `--text oracle` the instruction latents are
replaced too: one token per word, in the *same* fact space (a colour word gets the colour embedding the view
facts use, and so on), plus a fixed position embedding - what a VLM whose text and view latents share one
space would give.

A policy trained on it bounds the vision gap from above: if even oracle views add little over a `--blind`
policy on val_unseen, the limit is the policy's budget or the text side, not the frozen VLM's view latents
(README, "Where the vision gap is lost", has the measured table).
The store's manifest names an "oracle" backbone, so its identity never equals the source store's.

Run: .venv/bin/python benchmarks/oracle_views.py --store runs/demo/latents.zarr --data-dir demo \
         --out benchmarks/_work/oracle.zarr [--text oracle]
then train/evaluate on it with `navgpt2 train-policy --store benchmarks/_work/oracle.zarr ...`.
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def fact_tokens(labels, d: int, table: dict[str, np.ndarray], rng: np.random.Generator, n_query: int) -> np.ndarray:
    """[n_query, d] float32: one token per fact of the view (destinations first, then objects), zeros after."""

    def emb(name: str) -> np.ndarray:
        if name not in table:
            table[name] = rng.standard_normal(d).astype(np.float32)
        return table[name]

    facts = [emb("role:lead") + emb(f"kind:{x.kind}") + emb(f"room:{x.room}") for x in labels.leads]
    for obj in labels.objects:
        colour, kind = obj.split(" ", 1)
        facts.append(emb("role:object") + emb(f"colour:{colour}") + emb(f"type:{kind}"))
    out = np.zeros((n_query, d), np.float32)
    for i, f in enumerate(facts[:n_query]):
        out[i] = f / np.sqrt(3.0)  # unit variance per dimension, like a normed LLM state
    return out


STAIRS = {"stairs", "steps", "staircase", "stairwell", "upstairs", "downstairs", "flight"}
DOORS = {"doorway", "door", "doorframe", "entrance"}


def word_tokens(text: str, d: int, table: dict[str, np.ndarray], rng: np.random.Generator) -> np.ndarray:
    """[words, d] float32: the instruction as one token per word, in the views' fact space - a colour, object
    type, room type (first word of a two-word name), stairs or door word gets the embedding the view facts use,
    any other word its own fixed one - plus a fixed per-position embedding (word order, which LLM states carry)."""

    def emb(name: str) -> np.ndarray:
        if name not in table:
            table[name] = rng.standard_normal(d).astype(np.float32)
        return table[name]

    words = re.findall(r"[a-z]+", text.lower())
    out = np.empty((max(1, len(words)), d), np.float32)
    out[0] = 0.0
    for i, w in enumerate(words):
        nxt = words[i + 1] if i + 1 < len(words) else ""
        if f"colour:{w}" in table:
            fact = emb(f"colour:{w}")
        elif f"type:{w}" in table or f"type:{w} {nxt}" in table:
            fact = emb(f"type:{w}" if f"type:{w}" in table else f"type:{w} {nxt}")
        elif f"room:{w}" in table or f"room:{w} {nxt}" in table:
            fact = emb(f"room:{w}" if f"room:{w}" in table else f"room:{w} {nxt}")
        elif w in STAIRS:
            fact = emb("kind:stairs")
        elif w in DOORS:
            fact = emb("kind:doorway")
        else:
            fact = emb(f"word:{w}")
        out[i] = (fact + 0.5 * emb(f"position:{i}")) / np.sqrt(1.25)
    return out


def main() -> None:
    import zarr

    from pipeline.demo.captions import DemoLabeller
    from pipeline.store import MANIFEST_FILE, LatentStore

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--store", type=Path, default=REPO / "runs" / "demo" / "latents.zarr", help="extracted store to copy")
    p.add_argument("--data-dir", type=Path, default=REPO / "demo")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "_work" / "oracle.zarr")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--text", choices=["store", "oracle"], default="store",
                   help="instruction latents: the store's own (default), or one token per word in the views' fact space")
    args = p.parse_args()
    if args.out.exists():
        sys.exit(f"{args.out}: already exists; choose a new path")
    t0 = time.perf_counter()
    tmp = args.out.with_name(args.out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(LatentStore(args.store).path, tmp)  # LatentStore: a clear error for a missing/unfinished store
    src = LatentStore(tmp)
    labeller = DemoLabeller(args.data_dir)
    rng, table = np.random.default_rng(args.seed), {}
    n, _, d = src._views.shape
    scan_vps = sorted({(scan, vp) for scan, vp, _ in src.view_row})
    latents = np.zeros((n, src._views.shape[1], d), np.float16)
    done = 0
    for scan, vp in scan_vps:
        for lab in labeller.view_labels(scan, vp):
            row = src.view_row.get((scan, vp, lab.view_index))
            if row is not None:
                latents[row] = fact_tokens(lab, d, table, rng, src._views.shape[1])
                done += 1
    if done != n:
        sys.exit(f"{args.store}: {n - done} of {n} view rows have no demo-world label (is --data-dir its world?)")
    group = zarr.open_group(tmp, mode="r+", use_consolidated=False)
    group["views/latents"][:] = latents
    if args.text == "oracle":
        from pipeline.datadir import DataDir

        data = DataDir(args.data_dir)
        texts = {ep.instr_id: ep.instruction for split in src.splits for ep in data.episodes(split)}
        ids = [str(x) for x in group["instructions/instr_id"][:]]
        missing = [i for i in ids if i not in texts]
        if missing:
            sys.exit(f"{args.store}: instruction {missing[0]} is not in the splits' annotations of {args.data_dir}")
        toks = [word_tokens(texts[i], d, table, rng) for i in ids]
        offsets = np.concatenate([[0], np.cumsum([len(t) for t in toks])])
        arr = group["instructions/latents"]
        arr.resize((int(offsets[-1]), d))
        arr[:] = np.concatenate(toks).astype(np.float16)
        group["instructions/offsets"][:] = offsets
        group["instructions/done"].resize((-(-int(offsets[-1]) // arr.chunks[0]),))
        group["instructions/done"][:] = 1
    manifest = dict(src.manifest)
    manifest["backbone"] = {**manifest["backbone"], "name": "oracle", "oracle_seed": args.seed, "oracle_text": args.text,
                          "d_model": d, "source": str(args.store)}
    group.attrs["manifest"] = manifest
    zarr.consolidate_metadata(tmp)
    (tmp / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2))
    tmp.rename(args.out)
    print(json.dumps({"views": done, "facts_vocab": len(table), "seconds": round(time.perf_counter() - t0, 1), "out": str(args.out)}))


if __name__ == "__main__":
    main()
