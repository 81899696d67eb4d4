"""Speed of `navgpt2 visualize`: episode pictures per second with reused figures against a new figure per picture,
and the whole job (pictures, pages, atomic writes).

    python benchmarks/bench_gallery.py                                  # real R2R val_unseen if ../shared/data has it
    python benchmarks/bench_gallery.py --data-dir demo --episodes 300

Two agents per episode: the reference routes themselves and a seeded random walk (2-7 moves), written as
predictions files in a temporary directory. The pictures are drawn in scan order, as the job draws them, once
with `MapPainter()` (figures reused per scan and floors) and once with `MapPainter(cache=0)` (a new figure per
picture), alternately `--repeat` times, best kept. Prints the CPU (`lscpu`), the load (`uptime`), CPU and wall
seconds per episode and the ratio.
"""

from __future__ import annotations

import argparse
import json
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _predictions(data, split: str, tmp: Path) -> tuple[Path, Path]:
    rng = random.Random(0)
    ref, walk = [], []
    for ep in data.episodes(split):
        g = data.graph(ep.scan)
        ref.append({"instr_id": ep.instr_id, "trajectory": list(ep.path)})
        route = [ep.start]
        for _ in range(rng.randint(2, 7)):
            nbrs = g.neighbours[g.index[route[-1]]]
            if not nbrs:
                break
            route.append(g.viewpoints[rng.choice(nbrs)])
        walk.append({"instr_id": ep.instr_id, "trajectory": route})
    a, b = tmp / "reference.json", tmp / "random_walk.json"
    a.write_text(json.dumps(ref))
    b.write_text(json.dumps(walk))
    return a, b


def _draw(views, data, cache: int) -> tuple[float, float]:
    from pipeline.gallery.maps import MapPainter

    painter = MapPainter(cache=cache)
    wall, cpu = time.perf_counter(), time.process_time()
    for v in sorted(views, key=lambda v: v.scan):
        painter.png(v, data.graph(v.scan))
    return time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    shared = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "R2R"
    parser.add_argument("--data-dir", type=Path, default=shared if shared.exists() else Path("demo"))
    parser.add_argument("--split", default="val_unseen")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--repeat", type=int, default=2)
    args = parser.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    from pipeline.gallery.job import VisualizeConfig, load_views, visualize
    from pipeline.r2r.datadir import DataDir

    lscpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout.splitlines()
    cpu = next((ln.split(":", 1)[1].strip() for ln in lscpu if ln.startswith("Model name")), "unknown")
    print(f"CPU: {cpu}; load before: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}")
    data = DataDir(args.data_dir)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        a, b = _predictions(data, args.split, tmp)
        cfg = VisualizeConfig((a, b), args.split, args.data_dir, tmp / "gallery", limit=args.episodes)
        views, _, _ = load_views(cfg, data)
        n = len(views)
        scans = len({v.scan for v in views})
        print(f"{n} episodes of {args.split} in {scans} scans, 2 agents, {args.data_dir}")
        _draw(views[:5], data, 8)  # imports and font caches
        best = {"reused figures": (float("inf"),) * 2, "a figure per picture": (float("inf"),) * 2}
        for _ in range(args.repeat):
            for name, cache in (("reused figures", 8), ("a figure per picture", 0)):
                wall, cpu_s = _draw(views, data, cache)
                best[name] = min(best[name], (wall, cpu_s))
        for name, (wall, cpu_s) in best.items():
            print(f"  {name:<22} {1000 * cpu_s / n:7.1f} ms CPU / episode  {n / wall:6.1f} episodes/s wall")
        ratio = best["a figure per picture"][1] / best["reused figures"][1]
        print(f"  reuse speed-up (CPU time): {ratio:.2f}x")
        wall, cpu_s = time.perf_counter(), time.process_time()
        summary = visualize(cfg)
        wall, cpu_s = time.perf_counter() - wall, time.process_time() - cpu_s
        print(f"  whole job: {summary}")
        print(f"  whole job: {1000 * cpu_s / n:.1f} ms CPU / episode, {n / wall:.1f} episodes/s wall")
    print(f"load after: {subprocess.run(['uptime'], capture_output=True, text=True).stdout.strip()}")


if __name__ == "__main__":
    main()
