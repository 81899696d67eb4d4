"""Read overhead of the CRC32C chunk checksums: every view-latent chunk of a store, read with and without them.

    python benchmarks/bench_checksums.py                              # extracts the demo world's val_unseen first
    python benchmarks/bench_checksums.py --store runs/demo/latents.zarr

The store's view latents are copied into two arrays with the same chunks, one with zstd alone and one with zstd +
crc32c (what `navgpt2 extract` writes), in a temporary directory; each is read chunk by chunk, alternately, and the
best of `--repeat` passes is kept. Prints the CPU (`lscpu`), both times and their ratio.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _demo_store(tmp: Path) -> Path:
    from pipeline.demo import generate_world
    from pipeline.store.extract import ExtractConfig, run_extract

    world, store = tmp / "world", tmp / "demo.zarr"
    generate_world(world, seed=0)
    run_extract(ExtractConfig(split="val_unseen", data_dir=world, store=store, images="demo"))
    return store


def _read_all(arr) -> float:
    t0 = time.perf_counter()
    cs = arr.chunks[0]
    for c in range(-(-arr.shape[0] // cs)):
        np.asarray(arr[c * cs : (c + 1) * cs])
    return time.perf_counter() - t0


def main() -> None:
    import zarr
    from zarr.codecs import ZstdCodec

    from pipeline.store.checksums import compressors

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, default=None, help="a finished latent store (default: extract the demo's)")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    cpu = next((ln.split(":", 1)[1].strip() for ln in subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines() if ln.startswith("Model name")), "unknown")  # fmt: skip
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        store = args.store or _demo_store(tmp)
        src = zarr.open_group(store, mode="r")["views/latents"]
        values = src[:]
        g = zarr.open_group(tmp / "bench.zarr", mode="w")
        arrays = {}
        for name, comp in (("plain", [ZstdCodec(level=0, checksum=False)]), ("crc32c", compressors())):
            arrays[name] = g.create_array(
                name, shape=values.shape, chunks=src.chunks, dtype=values.dtype, compressors=comp
            )
            arrays[name][:] = values
        best = {name: float("inf") for name in arrays}
        for _ in range(args.repeat):
            for name, arr in arrays.items():
                best[name] = min(best[name], _read_all(arr))
    n_chunks = -(-values.shape[0] // src.chunks[0])
    print(f"cpu: {cpu}")
    print(
        f"store: {store if args.store else 'demo val_unseen'}: {values.shape[0]} views, {n_chunks} chunks of {values.nbytes / n_chunks / 1e6:.1f} MB"
    )
    print(
        f"read every view chunk, best of {args.repeat}: zstd {best['plain'] * 1e3:.1f} ms, zstd + crc32c {best['crc32c'] * 1e3:.1f} ms"
    )
    print(f"ratio crc32c / plain: {best['crc32c'] / best['plain']:.3f}")


if __name__ == "__main__":
    main()
