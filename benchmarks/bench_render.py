"""Skybox rendering (pipeline/mp3d): accuracy against MatterSim's reference renders, throughput of the 36 views of a
viewpoint at 640x480 and 224x224 with the JPEG decode included (split into decode, lookup and gather), and
`navgpt2 extract --images mp3d:` end to end with the tiny backbone on the reference skyboxes.

    python benchmarks/bench_render.py [--repeat 3] [--no-accuracy] [--no-extract]

Reads ../shared/data/mattersim_render and ../shared/data/R2R. Prints the machine's CPU and load with every figure.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_model import machine  # noqa: E402  (the benchmarks' one machine line)

from pipeline.mp3d import cubemap  # noqa: E402
from pipeline.mp3d.render import CHUNK, Camera, SkyboxRenderer, discretized_rays  # noqa: E402
from pipeline.mp3d.skybox import load_skybox  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
REF = SHARED / "mattersim_render"


def accuracy() -> None:
    from pipeline.mp3d.reference import compare_reference

    results = compare_reference(REF, SHARED / "R2R")
    errs = np.array([(e.mae, e.psnr_db, e.within2, e.worst) for _, e in results])
    print(f"accuracy over {len(results)} reference views (ours vs MatterSim, 0-255):")
    for name, col in (("MAE", 0), ("PSNR dB", 1), ("within 2 (%)", 2), ("worst pixel", 3)):
        v = errs[:, col] * (100 if col == 2 else 1)
        print(f"  {name:13s} min {v.min():9.4f}  median {np.median(v):9.4f}  max {v.max():9.4f}")
    for rec, e in results:
        print(
            f"    {rec['file'].removeprefix('renders/'):66s} MAE {e.mae:.4f} within2 {100 * e.within2:.5f}% worst {e.worst}"
        )


def throughput(repeat: int) -> None:
    meta = json.loads((REF / "views.json").read_text())
    scans = REF / "skyboxes"
    renderer = SkyboxRenderer(scans, SHARED / "R2R")
    keys = [(s["scan"], s["viewpoint"]) for s in meta["skyboxes"]]
    for w, h in ((640, 480), (224, 224)):
        cam = Camera(w, h)
        discretized_rays.cache_clear()
        t0 = time.perf_counter()
        rays = discretized_rays(cam)  # [36, 3, H * W], once per (size, VFOV)
        t_rays = time.perf_counter() - t0
        t_dec = t_look = t_gather = 0.0
        n = 0
        cpu0 = time.process_time()
        for _ in range(repeat):
            for scan, vp in keys:
                t0 = time.perf_counter()
                sky = load_skybox(scans, scan, vp)
                t1 = time.perf_counter()
                rot = renderer.rotation(scan, vp)
                texels = cubemap.pack_texels(sky)
                views, t_l, t_g = [], 0.0, 0.0
                for r in rays:  # as render_views does it, timing the lookup and the gather apart
                    out = np.empty((r.shape[1], 3), np.uint8)
                    for a in range(0, r.shape[1], CHUNK):
                        ta = time.perf_counter()
                        lk = cubemap.cube_lookup(r[:, a : a + CHUNK], rot, sky.shape[0])
                        tb = time.perf_counter()
                        out[a : a + CHUNK] = cubemap.sample(texels, lk)
                        t_l, t_g = t_l + tb - ta, t_g + time.perf_counter() - tb
                    views.append(out)
                t2 = t1 + t_l
                t3 = t2 + t_g
                t_dec, t_look, t_gather, n = t_dec + t1 - t0, t_look + t2 - t1, t_gather + t3 - t2, n + 1
                assert len(views) == 36
        total = (t_dec + t_look + t_gather) / n
        cpu = (time.process_time() - cpu0) / n  # CPU seconds per viewpoint: what a core would take unshared
        print(
            f"{w}x{h}: {1 / total:.2f} viewpoints/s ({36 / total:.0f} views/s) over {n} viewpoint renders, "
            f"{cpu:.2f} CPU s per viewpoint ({1 / cpu:.2f} viewpoints/s per busy core); per "
            f"viewpoint {1e3 * total:.0f} ms = decode {1e3 * t_dec / n:.0f} + lookup {1e3 * t_look / n:.0f} + "
            f"gather {1e3 * t_gather / n:.0f} ms; rays once {1e3 * t_rays:.0f} ms; {machine()}"
        )


def extract(repeat_paths: int = 1) -> None:
    """`navgpt2 extract --images mp3d:` with tiny on a split of 2-viewpoint paths from each reference viewpoint; the
    neighbours' skyboxes are copies of the reference JPEG (same decode and rendering cost)."""
    from pipeline.r2r.datadir import DataDir
    from pipeline.store.extract import ExtractConfig, run_extract, split_views

    meta = json.loads((REF / "views.json").read_text())
    real = DataDir(SHARED / "R2R")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "data" / "connectivity").mkdir(parents=True)
        (tmp / "data" / "annotations").mkdir()
        episodes = []
        for k, s in enumerate(meta["skyboxes"]):
            shutil.copy(real.connectivity_path(s["scan"]), tmp / "data" / "connectivity")
            g = real.graph(s["scan"])
            i = g.index[s["viewpoint"]]
            for j, nb in enumerate(g.neighbours[i][: 3 * repeat_paths]):
                path = [s["viewpoint"], g.viewpoints[nb]]
                text = "walk forward and stop at the door"
                episodes.append(
                    {
                        "distance": 1.0,
                        "scan": s["scan"],
                        "path_id": 10 * k + j,
                        "path": path,
                        "heading": 0.0,
                        "instructions": [text],
                    }
                )
        (tmp / "data" / "annotations" / "R2R_bench.json").write_text(json.dumps(episodes))
        data = DataDir(tmp / "data")
        views = split_views(data, "bench")
        for scan, vp in sorted({(s, v) for s, v, _ in views}):
            src = next(s for s in meta["skyboxes"] if s["scan"] == scan)
            dst = tmp / "scans" / scan / "matterport_skybox_images" / f"{vp}_skybox_small.jpg"
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(REF / src["file"], dst)
        cfg = ExtractConfig("bench", tmp / "data", tmp / "store.zarr", images=f"mp3d:{tmp / 'scans'}", dtype="fp32")
        s = run_extract(cfg)
        n_vp = len({(a, b) for a, b, _ in views})
        print(
            f"extract --images mp3d: (tiny, fp32): {s.new_views} views of {n_vp} viewpoints in {s.seconds:.1f} s = "
            f"{s.new_views / s.seconds:.1f} views/s, {n_vp / s.seconds:.2f} viewpoints/s (job total, model load "
            f"included); {machine()}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3, help="renders of each reference viewpoint per size")
    ap.add_argument("--no-accuracy", action="store_true")
    ap.add_argument("--no-extract", action="store_true")
    args = ap.parse_args()
    print(machine())
    if not args.no_accuracy:
        accuracy()
    throughput(args.repeat)
    if not args.no_extract:
        extract()


if __name__ == "__main__":
    main()
