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

from benchmarks.checkpoint_cli import fail  # noqa: E402


class FactSpace:
    """Fixed random N(0, 1) embeddings by name ("colour:pink", "word:turn", ...), drawn on first use from one
    seeded generator, so views and words that name the same fact share a vector."""

    def __init__(self, d: int, seed: int) -> None:
        self.d, self.rng, self.table = d, np.random.default_rng(seed), {}

    def __contains__(self, name: str) -> bool:
        return name in self.table

    def __call__(self, name: str) -> np.ndarray:
        if name not in self.table:
            self.table[name] = self.rng.standard_normal(self.d).astype(np.float32)
        return self.table[name]


def fact_tokens(labels, space: FactSpace, n_query: int) -> np.ndarray:
    """[n_query, d] float32: one token per fact of the view (destinations first, then objects), zeros after."""
    facts = [space("role:lead") + space(f"kind:{x.kind}") + space(f"room:{x.room}") for x in labels.leads]
    for obj in labels.objects:
        colour, kind = obj.split(" ", 1)
        facts.append(space("role:object") + space(f"colour:{colour}") + space(f"type:{kind}"))
    out = np.zeros((n_query, space.d), np.float32)
    for i, f in enumerate(facts[:n_query]):
        out[i] = f / np.sqrt(3.0)  # unit variance per dimension, like a normed LLM state
    return out


STAIRS = {"stairs", "steps", "staircase", "stairwell", "upstairs", "downstairs", "flight"}
DOORS = {"doorway", "door", "doorframe", "entrance"}


def word_tokens(text: str, space: FactSpace) -> np.ndarray:
    """[words, d] float32: the instruction as one token per word, in the views' fact space - a colour, object
    type, room type (first word of a two-word name), stairs or door word gets the embedding the view facts use,
    any other word its own fixed one - plus a fixed per-position embedding (word order, which LLM states carry)."""
    words = re.findall(r"[a-z]+", text.lower())
    out = np.zeros((max(1, len(words)), space.d), np.float32)
    for i, w in enumerate(words):
        nxt = words[i + 1] if i + 1 < len(words) else ""
        names = [f"{kind}:{name}" for kind in ("colour", "type", "room") for name in (w, f"{w} {nxt}")]
        known = next((n for n in names if n in space), None)  # colour first, then type, then room; one word first
        if known is None:
            known = "kind:stairs" if w in STAIRS else "kind:doorway" if w in DOORS else f"word:{w}"
        out[i] = (space(known) + 0.5 * space(f"position:{i}")) / np.sqrt(1.25)
    return out


def write_oracle_store(store: Path, data_dir: Path, out: Path, tmp: Path, seed: int, text: str) -> int:
    """Copy `store` to `tmp`, replace its latents (views; instructions too if `text` == "oracle"), rename it to
    `out`; returns the number of facts and words embedded. Raises InputError on bad input."""
    import zarr

    from pipeline.common.errors import InputError
    from pipeline.demo.captions import DemoLabeller
    from pipeline.r2r.datadir import DataDir
    from pipeline.store.latents import MANIFEST_FILE, LatentStore

    if out.exists():
        raise InputError(out, "already exists; choose a new path")
    source = LatentStore(store)  # a clear error for a missing or unfinished store
    labeller = DemoLabeller(data_dir)
    shutil.copytree(source.path, tmp)
    src = LatentStore(tmp)
    n, q, d = src._views.shape
    space = FactSpace(d, seed)
    latents = np.zeros((n, q, d), np.float16)
    done = 0
    for scan, vp in sorted({(scan, vp) for scan, vp, _ in src.view_row}):
        for lab in labeller.view_labels(scan, vp):
            row = src.view_row.get((scan, vp, lab.view_index))
            if row is not None:
                latents[row] = fact_tokens(lab, space, q)
                done += 1
    if done != n:
        raise InputError(store, f"{n - done} of {n} view rows have no demo-world label (is {data_dir} its world?)")
    group = zarr.open_group(tmp, mode="r+", use_consolidated=False)
    group["views/latents"][:] = latents
    if text == "oracle":
        data = DataDir(data_dir)
        texts = {ep.instr_id: ep.instruction for split in src.splits for ep in data.episodes(split)}
        ids = [str(x) for x in group["instructions/instr_id"][:]]
        missing = [i for i in ids if i not in texts]
        if missing:
            raise InputError(store, f"instruction {missing[0]} is not in the splits' annotations of {data_dir}")
        toks = [word_tokens(texts[i], space) for i in ids]
        offsets = np.concatenate([[0], np.cumsum([len(t) for t in toks])])
        arr = group["instructions/latents"]
        arr.resize((int(offsets[-1]), d))
        arr[:] = np.concatenate(toks).astype(np.float16)
        group["instructions/offsets"][:] = offsets
        group["instructions/done"].resize((-(-int(offsets[-1]) // arr.chunks[0]),))
        group["instructions/done"][:] = 1
    manifest = dict(src.manifest)
    manifest["backbone"] = {
        **manifest["backbone"],
        "name": "oracle",
        "oracle_seed": seed,
        "oracle_text": text,
        "d_model": d,
        "source": str(store),
    }
    group.attrs["manifest"] = manifest
    zarr.consolidate_metadata(tmp)
    (tmp / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2))
    tmp.rename(out)
    return len(space.table)


def main() -> None:
    from pipeline.common.errors import InputError

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--store", type=Path, default=REPO / "runs" / "demo" / "latents.zarr", help="extracted store to copy"
    )
    p.add_argument("--data-dir", type=Path, default=REPO / "demo")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "_work" / "oracle.zarr")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--text",
        choices=["store", "oracle"],
        default="store",
        help="instruction latents: the store's own (default), or one token per word in the views' fact space",
    )
    args = p.parse_args()
    t0 = time.perf_counter()
    tmp = args.out.with_name(args.out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        vocab = write_oracle_store(args.store, args.data_dir, args.out, tmp, args.seed, args.text)
    except InputError as e:  # one line, exit 2, no half-written copy left behind
        shutil.rmtree(tmp, ignore_errors=True)
        fail(e)
    print(json.dumps({"facts_vocab": vocab, "seconds": round(time.perf_counter() - t0, 1), "out": str(args.out)}))


if __name__ == "__main__":
    main()
