"""Diagnostic: are a store's view latents and instruction latents in one space, word by word?

For every ground-truth step of a demo split (the view in which the next path node is seen from the current one),
the cosine similarity between the view's latent (mean of its 32 tokens) and each token of the episode's
instruction latents; a step counts as grounded when the most similar token is a word that names the step's target
(`DemoLabeller.target_words`: its room type, "doorway", "stairs", or the type of an object shown in the view;
"room" itself does not count); a word the tiny tokenizer splits ("Ġp" "ink") counts at each of its tokens.
`chance` is the share of instruction tokens that are such words (the expected score of a random token).
A policy's cross-attention from a node to the instruction can only find "the pink sofa" by similarity if
something like this holds after its learned projections; this measures it before any projection.

Second figure, `next_node_top1`: a parameter-free reading of `policy.match`. At each ground-truth step
t of an episode of L tokens, every candidate scores max_j w_j s_cj, with s_cj its contrast similarity to token j
(minus the candidates' mean) and w_j a Gaussian window around the step's expected place in the instruction,
(t + 1) / T L, width L / 4, T = the mean number of steps of a training path; the step counts when the top-scoring
candidate leads to the next path node. `next_node_chance` is the mean of 1 / candidates. `--match-window N` reads
the tokens as `phrase_means` of N (the policy's `--match-window`).

Run: .venv/bin/python benchmarks/latent_grounding.py --store runs/demo/latents.zarr --data-dir demo
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.checkpoint_cli import fail  # noqa: E402


def token_words(tokens: list[str]) -> list[str]:
    """The whole word each (byte-level BPE) token belongs to, lower case: ["Ġp", "ink"] -> ["pink", "pink"]."""
    groups: list[list[int]] = []
    for i, t in enumerate(tokens):
        if not groups or t.startswith("Ġ") or not t.isalpha() or not tokens[i - 1][-1:].isalpha():
            groups.append([])
        groups[-1].append(i)
    out = [""] * len(tokens)
    for g in groups:
        word = "".join(tokens[i] for i in g).lstrip("Ġ").lower()
        for i in g:
            out[i] = word
    return out


def step_scores(view: np.ndarray, tokens: np.ndarray, words: list[str], target: set[str]) -> tuple[bool, float]:
    """(is the token nearest to the pooled view a target word, share of target words among the tokens)."""
    v = view.astype(np.float32).mean(0)
    toks = tokens.astype(np.float32)
    sim = toks @ v / (np.linalg.norm(toks, axis=1) * np.linalg.norm(v) + 1e-8)
    is_target = np.array([any(name in w for name in target) for w in words])  # "downstairs" names the stairs
    return bool(is_target[int(sim.argmax())]), float(is_target.mean())


def next_node_hit(views: np.ndarray, text: np.ndarray, step: int, mean_steps: float, target: int) -> bool:
    """Is the candidate with the best windowed contrast similarity (see the module docstring) the target?

    text: [L, D] unit instruction latents, `unit_rows(phrase_means(tokens, window))`, computed once per episode."""
    from policy.match import contrast_similarity, unit_rows

    sim = contrast_similarity(unit_rows(views.astype(np.float32).mean(1)), text)  # [C, L]
    length = len(text)
    centre = (step + 1) / mean_steps * length
    window = np.exp(-0.5 * ((np.arange(length) - centre) / (0.25 * length)) ** 2)
    return int((sim * window).max(axis=1).argmax()) == target


def grounding(store_path: Path, data_dir: Path, split: str, backbone: str, limit: int, phrase_window: int = 1) -> dict:
    from pipeline.common.errors import InputError
    from pipeline.demo.captions import DemoLabeller
    from pipeline.r2r.candidates import viewpoint_candidates
    from pipeline.store.latents import LatentStore
    from pipeline.vlm.backbone import FrozenVLM
    from pipeline.vlm.presets import resolve_backbone
    from policy.match import phrase_means, unit_rows

    store = LatentStore(store_path)
    store.require_split(split)
    labeller = DemoLabeller(data_dir)
    vlm = FrozenVLM.load(resolve_backbone(backbone))
    episodes = labeller.data.episodes(split)[: limit or None]
    ids = vlm.instruction_token_ids([ep.instruction for ep in episodes])
    hits, chance, n = 0, 0.0, 0
    next_hits, next_chance = 0, 0.0
    mean_steps = float(np.mean([len(ep.path) - 1 for ep in labeller.data.episodes("train")]))
    for ep, tids in zip(episodes, ids, strict=True):
        tokens = store.instruction_latents(ep.instr_id)
        if len(tids) != len(tokens):
            raise InputError(
                store_path,
                f"{ep.instr_id}: {len(tokens)} latent tokens, the {backbone} tokenizer gives "
                f"{len(tids)} (a store of another tokenizer?)",
            )
        words = token_words(vlm.tokenizer.convert_ids_to_tokens(tids))
        text = unit_rows(phrase_means(tokens, phrase_window))
        graph = labeller.data.graph(ep.scan)
        for t, (a, b) in enumerate(zip(ep.path[:-1], ep.path[1:], strict=True)):
            cands = viewpoint_candidates(graph, a)
            views = store.view_latents([store.view_row[(ep.scan, a, c.view_index)] for c in cands])
            target_index = next(i for i, c in enumerate(cands) if c.viewpoint == b)
            next_hits += next_node_hit(views, text, t, mean_steps, target_index)
            next_chance += 1 / len(cands)
            view = views[target_index]
            target = {w for phrase in labeller.target_words(ep.scan, a, b) for w in phrase.split() if w != "room"}
            hit, share = step_scores(view, tokens, words, target)
            hits, chance, n = hits + hit, chance + share, n + 1
    return {
        "store": str(store_path),
        "split": split,
        "steps": n,
        "grounded_top1": 100 * hits / max(n, 1),
        "chance": 100 * chance / max(n, 1),
        "next_node_top1": 100 * next_hits / max(n, 1),
        "next_node_chance": 100 * next_chance / max(n, 1),
        "mean_train_steps": round(mean_steps, 2),
        "phrase_window": phrase_window,
    }


def main() -> None:
    from pipeline.common.errors import InputError

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--store", type=Path, default=REPO / "runs" / "demo" / "latents.zarr")
    p.add_argument("--data-dir", type=Path, default=REPO / "demo")
    p.add_argument("--split", default="val_unseen")
    p.add_argument("--backbone", default="tiny", help="whose tokenizer made the store's instruction latents")
    p.add_argument("--limit", type=int, default=0, help="first N episodes (0: all)")
    p.add_argument("--match-window", type=int, default=1, help="next_node_top1 on means of N tokens (phrase_means)")
    args = p.parse_args()
    for flag, value, low in (("--limit", args.limit, 0), ("--match-window", args.match_window, 1)):
        if value < low:
            fail(f"{flag} expects >= {low}, got {value}")
    t0 = time.perf_counter()
    try:
        out = grounding(args.store, args.data_dir, args.split, args.backbone, args.limit, args.match_window)
    except InputError as e:
        fail(e)
    print(json.dumps({**out, "seconds": round(time.perf_counter() - t0, 1)}))


if __name__ == "__main__":
    main()
