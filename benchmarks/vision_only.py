"""Diagnostic: how far a checkpoint navigates by the views and the instruction alone.

For each checkpoint, greedy rollouts over a split twice, plainly (with the geometry) and with every location and
position feature zeroed (`policy.rollout.rollout(mask_geometry=True)`: no headings, elevations, distances or hop
counts; the graph's topology stays). A policy that follows the instruction's directions and the location
features and ignores the views drops to chance without them; one that grounds the instruction's words in the
views keeps part of its SR. A third pass acts on the mean of the two log-probabilities (`geometry_ensemble`),
the test-time use of a policy trained with `--geometry-dropout`; `solved_both_ways` / `solved_either_way` say how
far the first two passes agree on which episodes they solve. README, "Proxy-task pre-training", reads the `sap_warmup` runs with it.

Run: .venv/bin/python benchmarks/vision_only.py --store runs/demo/latents.zarr --data-dir demo RUN/best.safetensors
"""

from __future__ import annotations

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def vision_only_report(checkpoint: Path, store_path: Path, data_dir: Path, split: str, batch: int, limit: int) -> dict:
    from policy.predict import open_checkpoint, predict, score_predictions

    model, meta, data, episodes, env = open_checkpoint(checkpoint, store_path, data_dir, split, limit=limit)
    out: dict = {"checkpoint": str(checkpoint), "split": split, "episodes": len(episodes)}
    success: dict[str, dict[str, bool]] = {}
    for name, masked, ensemble in (("plain", False, False), ("geometry_masked", True, False),
                                   ("geometry_ensemble", False, True)):  # fmt: skip
        preds = predict(model, env, episodes, batch_size=batch, bf16=meta.train.bf16, max_steps=meta.train.max_steps,
                        mask_geometry=masked, geometry_ensemble=ensemble)  # fmt: skip
        report = score_predictions(split, preds, episodes, data)
        out[name] = {k: round(report.metrics[k], 2) for k in ("SR", "SPL", "TL", "NE")}
        success[name] = {i: bool(e["SR"]) for i, e in report.per_episode.items()}
    # how much the two readings agree: % of episodes solved both ways and at least one way
    a, b = success["plain"], success["geometry_masked"]
    out["solved_both_ways"] = round(100 * sum(a[i] and b[i] for i in a) / max(len(a), 1), 2)
    out["solved_either_way"] = round(100 * sum(a[i] or b[i] for i in a) / max(len(a), 1), 2)
    return out


if __name__ == "__main__":
    from benchmarks.checkpoint_cli import main

    main(__doc__, vision_only_report)
