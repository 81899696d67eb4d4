"""A `--data-dir`: `connectivity/{scan}_connectivity.json` (+ optional `scans.txt`) and `annotations/R2R_{split}.json`.

Laid out like the public R2R release, so real data and the demo world are read by the same code.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

from pipeline.common.errors import InputError
from pipeline.common.filenames import check_plain_name
from pipeline.r2r.annotations import Episode, read_episodes
from pipeline.r2r.connectivity import read_connectivity
from pipeline.r2r.graph import NavGraph, build_graph

SPLITS = ("train", "val_seen", "val_unseen", "test")


class DataDir:
    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.connectivity_dir = self.root / "connectivity"
        self.annotations_dir = self.root / "annotations"
        if not self.connectivity_dir.is_dir():
            raise InputError(self.root, "not a data dir: expected a connectivity/ folder inside")
        self._graphs: dict[str, NavGraph] = {}
        self._episodes: dict[str, list[Episode]] = {}

    def connectivity_path(self, scan: str) -> Path:
        return self.connectivity_dir / f"{check_plain_name(scan, '--scan', '17DRP5sb8fy')}_connectivity.json"

    @cache  # noqa: B019 - one DataDir per command; caching the listing is the point
    def scans(self) -> tuple[str, ...]:
        """Scans listed in `scans.txt` (each must have a file), else every connectivity file present."""
        listing = self.connectivity_dir / "scans.txt"
        if listing.exists():
            try:
                text = listing.read_bytes().decode("utf-8")
            except UnicodeDecodeError as e:
                raise InputError(listing, f"not UTF-8 text (byte {e.start})") from None
            except OSError as e:
                raise InputError(listing, f"cannot read file ({e.strerror})") from None
            names = tuple(s.strip() for s in text.splitlines() if s.strip())
            for line, scan in enumerate(names, 1):
                if not self.connectivity_path(scan).is_file():
                    raise InputError(
                        listing, f"scan {scan} has no file {self.connectivity_path(scan).name}", record=f"line {line}"
                    )
            return names
        return tuple(
            sorted(p.name.removesuffix("_connectivity.json") for p in self.connectivity_dir.glob("*_connectivity.json"))
        )

    def has_scan(self, scan: str) -> bool:
        if scan in self._graphs:
            return True
        try:
            return self.connectivity_path(scan).exists()  # a FIFO is refused when read
        except InputError:  # not a plain name ('../x'): no file of this data dir
            return False

    def graph(self, scan: str) -> NavGraph:
        if scan not in self._graphs:
            path = self.connectivity_path(scan)
            if not path.exists():
                raise InputError(path, f"no connectivity file for scan {scan}")
            self._graphs[scan] = build_graph(read_connectivity(path, scan))
        return self._graphs[scan]

    def graph_or_none(self, scan: str) -> NavGraph | None:
        return self.graph(scan) if self.has_scan(scan) else None

    def annotation_path(self, split: str) -> Path:
        return self.annotations_dir / f"R2R_{check_plain_name(split, '--split', 'val_unseen')}.json"

    def splits(self) -> tuple[str, ...]:
        return tuple(sorted(p.stem.removeprefix("R2R_") for p in self.annotations_dir.glob("R2R_*.json")))

    def episodes(self, split: str) -> list[Episode]:
        """All episodes of a split (one per instruction), validated against the graphs."""
        if split not in self._episodes:
            path = self.annotation_path(split)
            if not path.exists():  # a FIFO or a directory is refused by the reader, by name
                have = ", ".join(self.splits()) or "none"
                raise InputError(path, f"unknown split {split!r} (available: {have})")
            self._episodes[split] = read_episodes(path, self.graph_or_none)
        return self._episodes[split]

    def episodes_from_file(self, path: str | Path) -> list[Episode]:
        """An augmentation file (PREVALENT format) read with the same checks."""
        return read_episodes(path, self.graph_or_none)
