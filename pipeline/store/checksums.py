"""Chunk checksums: every chunk of a new store ends in a CRC32C of its compressed bytes, checked on every read.

A flipped or truncated chunk then fails to decode instead of reading back as numbers. `chunk_error` is the one
line a reader raises for such a chunk (`missing_chunk_error` for a latent chunk absent from disk, which zarr would
read as zeros); `verify_store` (`navgpt2 extract --verify`) re-reads every chunk of a store, lists the damaged
ones (unreadable or absent) and marks their units not done, so the next `navgpt2 extract` rewrites exactly those.
Stores written before checksums (no `crc32c` codec in an array's metadata) still read; damage that their
compressor does not notice reads back as numbers there.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.common.errors import InputError

DONE_ARRAYS = {"views/latents": "views/done", "instructions/latents": "instructions/done"}


def compressors() -> list:
    """zarr's default compressor (zstd level 0) followed by the CRC32C checksum, for every array of a new store."""
    from zarr.codecs import Crc32cCodec, ZstdCodec

    return [ZstdCodec(level=0, checksum=False), Crc32cCodec()]


def has_checksums(arr) -> bool:
    return any(type(c).__name__ == "Crc32cCodec" for c in arr.metadata.codecs)


def chunk_error(store: str | Path, arr, coords: tuple[int, ...], exc: Exception) -> InputError:
    """`<store>/<array>: chunk (i, j): checksum mismatch ...` (or `corrupt ...` for a store without checksums)."""
    what = "checksum mismatch" if "checksum" in str(exc) else f"corrupt ({type(exc).__name__})"
    return InputError(
        f"{store}/{arr.path}",
        f"chunk {tuple(coords)}: {what}; run `navgpt2 extract --verify --store {store}`, then re-run extract",
    )


def chunk_present(store: str | Path, arr, coords: tuple[int, ...]) -> bool:
    """Whether the chunk's file exists in a local store. zarr reads an absent chunk as the fill value (zeros), so
    for the latent arrays, whose every chunk a finished extraction wrote, an absent one is damage."""
    return (Path(store) / arr.path / arr.metadata.encode_chunk_key(coords)).is_file()


def missing_chunk_error(store: str | Path, arr, coords: tuple[int, ...]) -> InputError:
    return InputError(
        f"{store}/{arr.path}",
        f"chunk {tuple(coords)}: missing; run `navgpt2 extract --verify --store {store}`, then re-run extract",
    )


def chunk_coords(arr) -> list[tuple[int, ...]]:
    grid = [-(-s // c) for s, c in zip(arr.shape, arr.chunks, strict=True)]
    return list(itertools.product(*(range(n) for n in grid)))


def read_chunk(arr, coords: tuple[int, ...]):
    sel = tuple(slice(i * c, (i + 1) * c) for i, c in zip(coords, arr.chunks, strict=True))
    return arr[sel]


@dataclass
class VerifyReport:
    store: Path
    chunks: int = 0  # chunks read
    damaged: list[str] = field(default_factory=list)  # one line per damaged chunk
    marked: int = 0  # units marked not done (rewritten by the next extract)
    unrepairable: int = 0  # damaged key chunks: extract cannot recompute them

    def paragraph(self) -> str:
        head = f"verify {self.store}: {self.chunks} chunks read, {len(self.damaged)} damaged"
        if not self.damaged:
            return head + "."
        tail = f"; {self.marked} units marked not done: re-run `navgpt2 extract` (any split) to rewrite them"
        if self.unrepairable:
            tail += f"; {self.unrepairable} key chunks cannot be recomputed: re-extract into a new --store"
        return "\n".join([*self.damaged, head + tail + "."])


def verify_store(store: Path) -> VerifyReport:
    """Re-read every chunk of every array; mark the units of damaged latent and `done` chunks not done (flag 0)."""
    import zarr

    from pipeline.store.lock import store_lock

    store = Path(store)
    if not (store / "zarr.json").is_file():
        raise InputError(store, "not a zarr store (no zarr.json)")
    with store_lock(store):
        if (store / "_pending.json").exists():
            raise InputError(store, "an extraction into this store was interrupted; re-run it before --verify")
        group = zarr.open_group(store, mode="r+", use_consolidated=False)
        report = VerifyReport(store)
        to_mark: dict[str, set[int]] = {"views/done": set(), "instructions/done": set()}
        for name, arr in _arrays(group):
            for coords in chunk_coords(arr):
                report.chunks += 1
                damage = _damage(store, name, arr, coords)
                if damage is None:
                    continue
                report.damaged.append(damage)
                if name in DONE_ARRAYS:
                    to_mark[DONE_ARRAYS[name]].add(coords[0])
                elif name in to_mark:
                    to_mark[name].add(coords[0])
                else:
                    report.unrepairable += 1
        for name, chunks in to_mark.items():
            for c in sorted(chunks):
                group[name][c] = 0  # a whole chunk (one flag per chunk): written without reading the old one
            report.marked += len(chunks)
        return report


def _damage(store: Path, name: str, arr, coords: tuple[int, ...]) -> str | None:
    """What is wrong with one chunk (absent from a latent array, or unreadable), else None."""
    if name in DONE_ARRAYS and not chunk_present(store, arr, coords):
        return str(missing_chunk_error(store, arr, coords)).split(";")[0]
    try:
        read_chunk(arr, coords)
    except Exception as e:  # a codec raises ValueError, zstd its own types
        return str(chunk_error(store, arr, coords, e)).split(";")[0]
    return None


def _arrays(group) -> list[tuple[str, object]]:
    return [(f"{g}/{n}", a) for g in ("views", "instructions") for n, a in group[g].arrays()]
