"""The zarr v3 latent store: view latents `(n_views, 32, d)` and ragged instruction latents `(total_tokens, d)`.

Layout (one zarr group):
    views/latents        [n_views, 32, d] float16   chunks of ~2 MB
    views/scan           [n_views] str
    views/viewpoint      [n_views] str
    views/view_index     [n_views] uint8
    views/done           [n_view_chunks] uint8      1 = chunk written (one zarr chunk per flag)
    instructions/latents [total_tokens, d] float16  chunks of ~2 MB
    instructions/offsets [n_instr + 1] int64        rows of instruction i: offsets[i]:offsets[i+1]
    instructions/instr_id[n_instr] str
    instructions/text_sha256 [n_instr] str           `text_hash` of the text extracted (absent in older stores)
    instructions/done    [n_token_chunks] uint8
and the manifest in the root attributes (also written as `manifest.json` beside the store).

float16, not bfloat16: the latents are final-layer hidden states after the LLM's last norm, so their range is
small and float16's 10 mantissa bits keep 8x more precision than bfloat16's 7 at the same 2 bytes.

While an extraction is under way the root attributes hold `pending`; `LatentStore.open` refuses such a store,
so a half-written store is never read as valid. zarr's LocalStore writes every chunk atomically (temp file +
rename), so a chunk is either absent or whole; each chunk of a store made by this version ends in a CRC32C
(`pipeline.store.checksums`), so one damaged on disk is an InputError naming the array and chunk, not numbers;
so is a latent chunk missing from disk (zarr would read it as zeros). An instruction's latents are read only
for the text they were extracted from (`instruction_latents(instr_id, text)`).
"""

from __future__ import annotations

import hashlib
import json
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.common.errors import InputError
from pipeline.store.checksums import chunk_error, chunk_present, missing_chunk_error

SCHEMA_VERSION = 1
N_QUERY = 32
STORAGE_DTYPE = "float16"
CHUNK_BYTES = 2 * 1024 * 1024
MANIFEST_FILE = "manifest.json"
IDENTITY_KEYS = ("backbone", "prompts", "compute_dtype", "image_source", "schema_version")
TEXT_HASH = "instructions/text_sha256"

warnings.filterwarnings("ignore", message="Consolidated metadata is currently not part", module="zarr")
warnings.filterwarnings("ignore", message="Object at .* is not recognized as a component", module="zarr")


def view_chunk_rows(d_model: int) -> int:
    return max(1, CHUNK_BYTES // (N_QUERY * d_model * 2))


def token_chunk_rows(d_model: int) -> int:
    return max(16, CHUNK_BYTES // (d_model * 2))


def text_hash(text: str) -> str:
    """The 16 hex digits of an instruction text's SHA-256 that the store keeps beside its instr_id."""
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def identity_hash(manifest: dict[str, Any]) -> str:
    """What makes two stores interchangeable for a policy: backbone, prompts, dtype, image source, schema."""
    ident = {k: manifest.get(k) for k in IDENTITY_KEYS}
    return hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]


def _zarr():
    import zarr

    return zarr


class LatentStore:
    """Read-only access to a finished store, with a bounded LRU cache of decompressed chunks.

    `cache_bytes` (512 MB by default) bounds the cache. Training draws episodes from every scan, so no cache of a
    sensible size holds its working set; evaluation batches episodes scan by scan (`policy.predict.predict`), so
    its working set is a scan or two.
    """

    def __init__(self, path: str | Path, cache_bytes: int = 1 << 29) -> None:
        zarr = _zarr()
        self.path = Path(path)
        if not (self.path / "zarr.json").is_file():
            raise InputError(self.path, "not a zarr store (no zarr.json): run `navgpt2 extract` to create one")
        try:
            self.group = zarr.open_group(self.path, mode="r")
            attrs = dict(self.group.attrs)
        except Exception as e:  # zarr raises many types for corrupt metadata
            raise InputError(self.path, f"unreadable zarr store ({type(e).__name__}: {e})") from None
        if "pending" in attrs or (self.path / "_pending.json").exists():  # the file outlives the attribute
            raise InputError(
                self.path,
                "an extraction into this store was interrupted; re-run the same `navgpt2 extract` command to finish it",
            )
        self.manifest: dict[str, Any] = attrs.get("manifest") or {}
        if not self.manifest:  # created, then the first extraction was interrupted before its plan was written
            raise InputError(self.path, "holds no finished extraction (interrupted); re-run `navgpt2 extract`")
        if self.manifest.get("schema_version") != SCHEMA_VERSION:
            raise InputError(
                self.path,
                f"store schema {self.manifest.get('schema_version')!r}, expected {SCHEMA_VERSION}",
                field="schema_version",
            )
        try:
            self._views = self.group["views/latents"]
            self._tokens = self.group["instructions/latents"]
            scans = self.group["views/scan"][:]
            vps = self.group["views/viewpoint"][:]
            ixs = self.group["views/view_index"][:]
            self.offsets = self.group["instructions/offsets"][:]
            ids = self.group["instructions/instr_id"][:]
        except KeyError as e:
            raise InputError(self.path, f"store is missing array {e}") from None
        self.d_model = int(self._views.shape[2])
        self.n_query = int(self._views.shape[1])  # latent tokens per view
        self.view_row = {(str(s), str(v), int(i)): r for r, (s, v, i) in enumerate(zip(scans, vps, ixs, strict=True))}
        self.instr_row = {str(x): r for r, x in enumerate(ids)}
        self.text_hashes = [str(h) for h in self.group[TEXT_HASH][:]] if TEXT_HASH in self.group else None
        if self.text_hashes is not None and len(self.text_hashes) != len(ids):
            raise InputError(self.path, f"{TEXT_HASH} has {len(self.text_hashes)} rows, instr_id {len(ids)}")
        self.identity = identity_hash(self.manifest)
        self._cache: OrderedDict[tuple[str, int], np.ndarray] = OrderedDict()
        self._cache_bytes = cache_bytes
        self._cached = 0

    @property
    def n_views(self) -> int:
        return int(self._views.shape[0])

    @property
    def splits(self) -> list[str]:
        return list(self.manifest.get("splits", []))

    def require_split(self, split: str) -> None:
        if split not in self.splits:
            raise InputError(
                self.path,
                f"store has no latents for split {split!r} (has {', '.join(self.splits) or 'none'}); run `navgpt2 extract --split {split}`",
            )

    def _chunk(self, name: str, arr, c: int) -> np.ndarray:
        key = (name, c)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        cs = arr.chunks[0]
        coords = (c,) + (0,) * (arr.ndim - 1)
        if not chunk_present(self.path, arr, coords):
            raise missing_chunk_error(self.path, arr, coords)
        try:
            block = np.asarray(arr[c * cs : (c + 1) * cs])
        except Exception as e:  # a checksum mismatch (ValueError) or an undecodable chunk of an older store
            raise chunk_error(self.path, arr, (c,) + (0,) * (arr.ndim - 1), e) from None
        self._cache[key] = block
        self._cached += block.nbytes
        while self._cached > self._cache_bytes and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self._cached -= old.nbytes
        return block

    def _rows(self, name: str, arr, rows: np.ndarray) -> np.ndarray:
        cs = arr.chunks[0]
        out = np.empty((len(rows), *arr.shape[1:]), dtype=arr.dtype)
        for c in np.unique(rows // cs):
            sel = np.flatnonzero(rows // cs == c)
            out[sel] = self._chunk(name, arr, int(c))[rows[sel] - c * cs]
        return out

    def view_latents(self, rows) -> np.ndarray:
        """[n, 32, d] float16 for store rows (see `view_row`)."""
        return self._rows("views", self._views, np.asarray(rows, dtype=np.int64))

    def instruction_latents(self, instr_id: str, text: str | None = None) -> np.ndarray:
        """[L, d] float16: the instruction's tokens strictly between [INST] and [/INST]. Given `text` (the
        episode's instruction), refuses latents extracted from another text; a store without text hashes (made
        before them) cannot tell and reads as before."""
        r = self.instr_row.get(instr_id)
        if r is None:
            raise InputError(
                self.path, f"no instruction latents for {instr_id}; extract its split first", record=instr_id
            )
        if text is not None and self.text_hashes is not None and self.text_hashes[r] not in ("", text_hash(text)):
            raise InputError(
                self.path,
                "latents were extracted from another text of this instruction (the annotation changed); "
                "re-extract the split into a new --store",
                record=instr_id,
            )
        a, b = int(self.offsets[r]), int(self.offsets[r + 1])
        return self._rows("tokens", self._tokens, np.arange(a, b))
