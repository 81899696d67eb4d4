"""Data-parallel training on one CPU: 2 processes x 1 thread (`train-policy --nproc 2`) against 1 process x 2
threads (`--set threads=2`), the same global batch over the same store, in ms per training iteration (the run's
own `ms/iteration`: evaluation excluded).

The data: the default demo world (seed 0) and a synthetic store of random latents over it (`--width`), written
once into --work; the model: the demo preset's policy width (256) reading the view latents (the demo's match
features need an aligned store), trained BC + DAgger (`--mode`) so both rollouts and the all-reduce are in the
iteration.

Run: .venv/bin/python benchmarks/bench_ddp.py [--batch 32] [--iterations 6] [--nproc 2] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _train(world: Path, store: Path, out: Path, preset: Path, *extra: str) -> float:
    """ms/iteration of one `train-policy` run, read from its summary line."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "cli", "train-policy", "--store", str(store), "--data-dir", str(world)]
    cmd += ["--out", str(out), "--preset", str(preset), *extra]
    env = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}  # the run's own choice
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    if r.returncode:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{r.stderr[-3000:]}")
    return float(re.search(r"([\d.]+) ms/iteration", r.stdout).group(1))


def main() -> None:
    from pipeline.common.config import to_dict
    from pipeline.demo import generate_world
    from pipeline.store.synthetic import write_random_store
    from policy.config import load_train_config

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=REPO / "benchmarks" / "_work")
    p.add_argument("--width", type=int, default=256, help="latent width of the synthetic store")
    p.add_argument("--batch", type=int, default=32, help="global batch (episodes per rollout)")
    p.add_argument("--iterations", type=int, default=6)
    p.add_argument("--nproc", type=int, default=2, help="processes x 1 thread against 1 process x this many threads")
    p.add_argument("--mode", default="bc+dagger")
    p.add_argument("--repeats", type=int, default=1, help="alternate the two runs this many times")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()

    world, store = args.work / "ddp_world", args.work / f"ddp_store_{args.width}"
    if not world.exists():
        generate_world(world, seed=0, size="default")
    if not store.exists():
        write_random_store(store, world, ["train", "val_unseen"], d_model=args.width, seed=0)
    cfg = load_train_config("demo")
    preset = {
        **to_dict(cfg),
        "mode": args.mode,
        "batch_size": args.batch,
        "iterations": args.iterations,
        "eval_every": args.iterations,
        "eval_splits": ["val_unseen"],
        "eval_limit": 8,
        "threads": 1,
        "policy": {**to_dict(cfg.policy), "match_bins": 0, "match_only": False, "match_window": 1},
    }
    preset.pop("bf16")  # where bf16 is native, as the demo
    path = args.work / "ddp_preset.json"
    path.write_text(json.dumps(preset))
    n = args.nproc
    rows: dict[str, list[float]] = {f"{n} processes x 1 thread": [], f"1 process x {n} threads": []}
    t0 = time.perf_counter()
    for _ in range(args.repeats):
        rows[f"{n} processes x 1 thread"].append(_train(world, store, args.work / "ddp_run", path, "--nproc", str(n)))
        rows[f"1 process x {n} threads"].append(
            _train(world, store, args.work / "ddp_run", path, "--set", f"threads={n}")
        )
    shutil.rmtree(args.work / "ddp_run", ignore_errors=True)
    best = {k: min(v) for k, v in rows.items()}
    (ddp, threads) = best.values()
    print(
        f"global batch {args.batch} x 2 rollouts ({args.mode}), {args.iterations} iterations, store width {args.width}"
    )
    for k, v in best.items():
        print(f"{k:<24} {v:8.0f} ms/iteration  (runs: {', '.join(f'{x:.0f}' for x in rows[k])})")
    print(f"speed-up of {n} processes over {n} threads: x{threads / ddp:.2f}  ({time.perf_counter() - t0:.0f} s)")
    if args.json:
        args.json.write_text(json.dumps({"ms_per_iteration": rows, "batch": args.batch, "mode": args.mode}, indent=1))


if __name__ == "__main__":
    main()
