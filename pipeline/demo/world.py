"""`generate_world`: a procedurally generated small R2R, written atomically as a data dir.

DIR/connectivity/{scan}_connectivity.json + scans.txt, DIR/annotations/R2R_{train,val_seen,val_unseen,test}.json,
DIR/annotations/NavGPT_{train,val}.json, DIR/world/{scan}.json (the geometry the renderer draws) and
DIR/world/stats.json. Same seed and size give byte-identical files.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from pipeline.common.errors import InputError
from pipeline.demo.episodes import House, PathRecord, plausible_share, r2r_record, sample_paths
from pipeline.demo.layout import furnish, make_house
from pipeline.demo.reasoning import stage1_records
from pipeline.demo.viewpoints import connectivity_records, edges_of, place_viewpoints

log = logging.getLogger(__name__)
WORLD_VERSION = 1
SPLITS = ("train", "val_seen", "val_unseen", "test")


@dataclass(frozen=True)
class SizeSpec:
    train_houses: int  # houses of train and val_seen
    unseen_houses: int  # val_unseen houses
    test_houses: int
    train_paths: int  # per train house
    val_seen_paths: int  # per train house
    val_unseen_paths: int  # per val_unseen house
    test_paths: int  # per test house
    grid: tuple[int, int, int, int]  # rows lo, rows hi, cols lo, cols hi (inclusive)
    two_floor_p: float  # share of houses with a second floor


SIZES = {
    "default": SizeSpec(36, 6, 4, 29, 3, 30, 26, (2, 3, 3, 4), 0.6),
    "tiny": SizeSpec(3, 1, 1, 12, 4, 12, 10, (2, 2, 3, 3), 0.5),
    # For data-scaling studies of the policy (docs/experiments.md): 4x the training houses
    # and 3x the unseen ones. Houses are drawn in order from one generator, so its first 36 houses (and their
    # train / val_seen paths) are the default world's training houses.
    "large": SizeSpec(144, 18, 4, 29, 3, 30, 26, (2, 3, 3, 4), 0.6),
}


@dataclass
class WorldStats:
    seed: int
    size: str
    houses: int
    viewpoints: int
    mean_candidates: float  # navigable candidates per viewpoint
    episodes: dict[str, int] = field(default_factory=dict)  # per split, one per instruction
    paths: dict[str, int] = field(default_factory=dict)
    path_length_m: dict[str, float] = field(default_factory=dict)  # min / mean / max
    path_viewpoints: dict[str, float] = field(default_factory=dict)
    vocabulary: int = 0
    plausible_share: float = 0.0  # decision points with >= 2 candidates besides the one just left
    navgpt_records: dict[str, int] = field(default_factory=dict)
    stop_kinds: dict[str, int] = field(default_factory=dict)  # how train..test instructions end, per path
    stairs_paths: int = 0  # paths that change level
    version: int = WORLD_VERSION

    def lines(self) -> list[str]:
        return [
            f"demo world seed {self.seed} ({self.size}): {self.houses} houses, {self.viewpoints} viewpoints, "
            f"{self.mean_candidates:.2f} candidates per viewpoint",
            "episodes: " + ", ".join(f"{k} {v} ({self.paths[k]} paths)" for k, v in self.episodes.items()),
            "path length m: " + " / ".join(f"{k} {v:.2f}" for k, v in self.path_length_m.items()),
            "path viewpoints: " + " / ".join(f"{k} {v:.2f}" for k, v in self.path_viewpoints.items()),
            f"vocabulary {self.vocabulary} words; {self.plausible_share:.1%} of decision points have >= 2 "
            f"plausible candidates; NavGPT records " + ", ".join(f"{k} {v}" for k, v in self.navgpt_records.items()),
            "stops: "
            + ", ".join(f"{k} {v}" for k, v in self.stop_kinds.items())
            + f"; {self.stairs_paths} paths use stairs",
        ]

    def __str__(self) -> str:
        return "\n".join(self.lines())


def _dumps(obj) -> bytes:
    return (json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False) + "\n").encode("utf-8")


def _scan_id(rng: np.random.Generator) -> str:
    alphabet = "abcdefghijklmnopqrstuvwxyz0123456789"
    return "".join(alphabet[int(i)] for i in rng.integers(0, len(alphabet), 12))


def make_houses(seed: int, spec: SizeSpec) -> list[House]:
    rng = np.random.Generator(np.random.PCG64(seed))
    houses = []
    for h in range(spec.train_houses + spec.unseen_houses + spec.test_houses):
        rows = int(rng.integers(spec.grid[0], spec.grid[1] + 1))
        cols = int(rng.integers(spec.grid[2], spec.grid[3] + 1))
        two = h == 0 or bool(rng.random() < spec.two_floor_p)
        house = make_house(rng, two, rows, cols)
        furnish(house, rng)
        vps = place_viewpoints(house, rng)
        edges = edges_of(house, vps)
        scan = _scan_id(rng)
        world = {"scan": scan, "version": WORLD_VERSION, **house, "viewpoints": vps}
        houses.append(House(scan, world, edges))
    return houses


def _build(root: Path, seed: int, size: str) -> WorldStats:
    spec = SIZES[size]
    houses = make_houses(seed, spec)
    rng = np.random.Generator(np.random.PCG64([seed, 1]))
    n_tr, n_un = spec.train_houses, spec.unseen_houses
    records: dict[str, list[tuple[House, PathRecord]]] = {s: [] for s in SPLITS}
    next_id = 1000 * (seed % 1000)
    for i, house in enumerate(houses):
        if i < n_tr:
            counts, names = [spec.train_paths, spec.val_seen_paths], ["train", "val_seen"]
        elif i < n_tr + n_un:
            counts, names = [spec.val_unseen_paths], ["val_unseen"]
        else:
            counts, names = [spec.test_paths], ["test"]
        for name, group in zip(names, sample_paths(house, counts, rng, next_id), strict=True):
            records[name] += [(house, r) for r in group]
            next_id += len(group)
    (root / "connectivity").mkdir(parents=True)
    (root / "annotations").mkdir()
    (root / "world").mkdir()
    for house in houses:
        conn = connectivity_records(house.world["viewpoints"], house.edges)
        (root / "connectivity" / f"{house.scan}_connectivity.json").write_bytes(_dumps(conn))
        (root / "world" / f"{house.scan}.json").write_bytes(_dumps(_rounded(house.world)))
    (root / "connectivity" / "scans.txt").write_text("".join(h.scan + "\n" for h in houses))
    for split in SPLITS:
        data = [r2r_record(h, r, test=split == "test") for h, r in records[split]]
        (root / "annotations" / f"R2R_{split}.json").write_bytes(_dumps(data))
    navgpt = {
        "train": [x for h, r in records["train"] for x in stage1_records(h, [r], rng)],
        "val": [x for s in ("val_seen", "val_unseen") for h, r in records[s] for x in stage1_records(h, [r], rng, 1)],
    }
    for name, data in navgpt.items():
        (root / "annotations" / f"NavGPT_{name}.json").write_bytes(_dumps(data))
    stats = _stats(seed, size, houses, records, navgpt)
    (root / "world" / "stats.json").write_bytes(_dumps(asdict(stats)))
    return stats


def _rounded(obj):
    if isinstance(obj, float):
        return round(obj, 4)
    if isinstance(obj, dict):
        return {k: _rounded(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_rounded(v) for v in obj]
    return obj


def _stats(seed: int, size: str, houses: list[House], records: dict, navgpt: dict) -> WorldStats:
    n_vp = sum(len(h.world["viewpoints"]) for h in houses)
    n_cand = sum(len(c) for h in houses for c in h.candidates.values())
    words: set[str] = set()
    lengths, hops = [], []
    stops: dict[str, int] = {}
    stairs = 0
    for split in SPLITS:
        for h, r in records[split]:
            stops[r.segments[-1].kind] = stops.get(r.segments[-1].kind, 0) + 1
            stairs += int(np.ptp(h.positions[r.path, 2]) > 1.0)
            for text in r.instructions:
                words |= set("".join(ch if ch.isalpha() else " " for ch in text.lower()).split())
            lengths.append(r.distance_m)
            hops.append(len(r.path))
    hit = total = 0
    for house in houses:
        recs = [r for split in SPLITS for h, r in records[split] if h is house]
        a, b = plausible_share(house, recs)
        hit, total = hit + a, total + b
    summary = {"min": float(np.min(lengths)), "mean": float(np.mean(lengths)), "max": float(np.max(lengths))}
    hop_summary = {"min": float(np.min(hops)), "mean": float(np.mean(hops)), "max": float(np.max(hops))}
    return WorldStats(
        seed=seed,
        size=size,
        houses=len(houses),
        viewpoints=n_vp,
        mean_candidates=round(n_cand / n_vp, 4),
        episodes={s: sum(len(r.instructions) for _, r in records[s]) for s in SPLITS},
        paths={s: len(records[s]) for s in SPLITS},
        path_length_m={k: round(v, 4) for k, v in summary.items()},
        path_viewpoints={k: round(v, 4) for k, v in hop_summary.items()},
        vocabulary=len(words),
        plausible_share=round(hit / max(total, 1), 4),
        navgpt_records={k: len(v) for k, v in navgpt.items()},
        stop_kinds=dict(sorted(stops.items())),
        stairs_paths=stairs,
    )


def read_stats(out: Path) -> WorldStats | None:
    path = Path(out) / "world" / "stats.json"
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    return WorldStats(**data)


def generate_world(out: str | Path, seed: int = 0, size: str = "default") -> WorldStats:
    """Write the demo world into `out` (atomically); an existing world of the same seed and size is reused."""
    if size not in SIZES:
        raise ValueError(f"size must be one of {sorted(SIZES)}, got {size!r}")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        stats = read_stats(out)
        if stats is not None and stats.seed == seed and stats.size == size and stats.version == WORLD_VERSION:
            return stats
        raise InputError(out, f"exists and is not a demo world of seed {seed} size {size}; pick an empty path")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.tmp-"))
    try:
        stats = _build(tmp / "w", seed, size)
        if out.exists():
            out.rmdir()
        os.replace(tmp / "w", out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    log.info("demo world written to %s", out)
    return stats
