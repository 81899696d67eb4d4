"""The main job (`navgpt2 demo`, `make demo`): demo world -> extract -> train the policy -> evaluate val_unseen.

Every stage is resumable and skipped when its output is complete: an existing world with the same seed is
reused, extraction only computes what the store lacks, training resumes from the run's last checkpoint.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

PRESET = Path(__file__).resolve().parents[1] / "manifests" / "train_demo.json"
EXTRACT_SPLITS = ("val_unseen", "val_seen", "train")


@dataclass(frozen=True)
class DemoConfig:
    world: Path = Path("demo")  # where the demo world is written
    run: Path = Path("runs/demo")  # store (latents.zarr) and policy run (policy/) go here
    seed: int = 0  # world and training seed
    size: str = "default"  # demo world size: default | tiny | large
    workers: int = 0  # extraction: dask workers (0 = this process)
    preset: Path = PRESET  # TrainConfig JSON
    iterations: int | None = None  # override the preset's iterations


def run_demo(cfg: DemoConfig, echo=print) -> str:
    from pipeline.demo import generate_world
    from pipeline.store.extract import ExtractConfig, run_extract
    from pipeline.r2r.scoring import format_table
    from policy.predict import evaluate_checkpoint
    from policy.train import train_policy
    from policy.config import TrainConfig

    times: dict[str, float] = {}
    t = time.perf_counter()
    echo(str(generate_world(cfg.world, seed=cfg.seed, size=cfg.size)))
    times["world"] = time.perf_counter() - t
    store = cfg.run / "latents.zarr"
    t = time.perf_counter()
    for split in EXTRACT_SPLITS:
        echo(run_extract(ExtractConfig(split=split, data_dir=cfg.world, store=store, workers=cfg.workers)).paragraph())
    times["extract"] = time.perf_counter() - t
    t = time.perf_counter()
    train_cfg = TrainConfig.from_json(cfg.preset, iterations=cfg.iterations, seed=cfg.seed)
    summary = train_policy(train_cfg, store, cfg.world, cfg.run / "policy", resume=True)
    echo(summary.table())
    times["train"] = time.perf_counter() - t
    t = time.perf_counter()
    report = evaluate_checkpoint(cfg.run / "policy" / "best.safetensors", store, cfg.world, "val_unseen",
                                 out_dir=cfg.run / "policy")  # fmt: skip
    times["evaluate"] = time.perf_counter() - t
    timing = ", ".join(f"{k} {v:.0f} s" for k, v in times.items())
    return f"val_unseen, best checkpoint ({timing}; total {sum(times.values()):.0f} s)\n{format_table(report)}"
