"""Diagnostic: how far a checkpoint navigates by the views and the instruction alone.

For each checkpoint, greedy rollouts over a split twice, as `navgpt2 evaluate` and with every location and
position feature zeroed (`policy.rollout.rollout(mask_geometry=True)`: no headings, elevations, distances or hop
counts; the graph's topology stays). A policy that follows the instruction's directions and the location
features and ignores the views drops to chance without them; one that grounds the instruction's words in the
views keeps part of its SR. README, "Proxy-task pre-training", reads the `sap_warmup` runs with it.

Run: .venv/bin/python benchmarks/vision_only.py --store runs/demo/latents.zarr --data-dir demo RUN/best.safetensors
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def vision_only_report(checkpoint: Path, store_path: Path, data_dir: Path, split: str, batch: int, limit: int) -> dict:
    from pipeline.datadir import DataDir
    from pipeline.store import LatentStore
    from policy.checkpoint import load_policy
    from policy.env import NavEnv
    from policy.evaluate_policy import predict, score_predictions

    latents = LatentStore(store_path)
    latents.require_split(split)
    model, meta = load_policy(checkpoint, latents)
    data = DataDir(data_dir)
    episodes = data.episodes(split)[: limit or None]
    env = NavEnv(data, latents, blind=meta.train.blind)
    out: dict = {"checkpoint": str(checkpoint), "split": split, "episodes": len(episodes)}
    for name, masked in (("as_trained", False), ("geometry_masked", True)):
        preds = predict(model, env, episodes, batch_size=batch, bf16=meta.train.bf16, max_steps=meta.train.max_steps,
                        mask_geometry=masked)  # fmt: skip
        m = score_predictions(split, preds, episodes, data).metrics
        out[name] = {k: round(m[k], 2) for k in ("SR", "SPL", "TL", "NE")}
    return out


def main() -> None:
    from pipeline.errors import InputError

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoints", type=Path, nargs="+")
    p.add_argument("--store", type=Path, default=REPO / "runs" / "demo" / "latents.zarr")
    p.add_argument("--data-dir", type=Path, default=REPO / "demo")
    p.add_argument("--split", default="val_unseen")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--limit", type=int, default=0, help="first N episodes (0: all)")
    args = p.parse_args()
    if args.batch < 1 or args.limit < 0:
        print(f"error: --batch expects >= 1 and --limit >= 0, got {args.batch} and {args.limit}", file=sys.stderr)
        sys.exit(2)
    for ck in args.checkpoints:
        t0 = time.perf_counter()
        try:
            out = vision_only_report(ck, args.store, args.data_dir, args.split, args.batch, args.limit)
        except InputError as e:
            print(f"error: {e}", file=sys.stderr)
            sys.exit(2)
        print(json.dumps({**out, "seconds": round(time.perf_counter() - t0, 1)}), flush=True)


if __name__ == "__main__":
    main()
