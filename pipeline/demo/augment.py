"""`write_augmentation`: more training episodes for an existing demo world, in the PREVALENT augmentation format.

NavGPT-2 / DUET train the policy with the PREVALENT augmentation file (`--aug prevalent_aug.json`: speaker-
generated instructions for extra paths in the *training* houses) mixed 1:1 with R2R train. The demo's
equivalent draws extra paths in its training houses with the generator's own sampler and instruction grammar
(a separate RNG stream, so the world's files are untouched) and writes DIR/annotations/R2R_aug.json, so that
`navgpt2 extract --split aug` caches its instructions (its houses' views are already in a train store) and
`navgpt2 train-policy --aug DIR/annotations/R2R_aug.json` mixes it in. Paths that are val_seen paths are left
out, so val_seen stays unseen as episodes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.common.errors import InputError
from pipeline.common.jsonio import atomic_write_bytes
from pipeline.demo.episodes import r2r_record, sample_paths
from pipeline.demo.world import SIZES, make_houses, read_stats

AUG_SPLIT = "aug"
AUG_ID_BASE = 500_000  # path ids after the world's own (which count up from 1000 * (seed % 1000))


def write_augmentation(data_dir: str | Path, paths_per_house: int) -> tuple[Path, int]:
    """Write DIR/annotations/R2R_aug.json: `paths_per_house` new paths (3 instructions each) per training house.
    Deterministic in the world's seed; returns the file's path and its number of paths."""
    root = Path(data_dir)
    stats = read_stats(root)
    if stats is None:
        raise InputError(
            root / "world" / "stats.json", "not a demo world (no world/stats.json); run `navgpt2 demo-world` first"
        )
    if paths_per_house < 1:
        raise InputError("--aug-paths", f"expected a positive number of paths per house, got {paths_per_house}")
    spec = SIZES[stats.size]
    val_seen = json.loads((root / "annotations" / "R2R_val_seen.json").read_text())
    held_out = {(r["scan"], tuple(r["path"])) for r in val_seen}
    rng = np.random.Generator(np.random.PCG64([stats.seed, 2]))
    next_id = 1000 * (stats.seed % 1000) + AUG_ID_BASE
    records = []
    for house in make_houses(stats.seed, spec)[: spec.train_houses]:
        (group,) = sample_paths(house, [paths_per_house], rng, next_id)
        next_id += len(group)
        ids = [v["id"] for v in house.world["viewpoints"]]
        records += [r2r_record(house, r) for r in group if (house.scan, tuple(ids[i] for i in r.path)) not in held_out]
    out = root / "annotations" / f"R2R_{AUG_SPLIT}.json"
    atomic_write_bytes(out, json.dumps(records, indent=None, separators=(",", ":")).encode())
    return out, len(records)
