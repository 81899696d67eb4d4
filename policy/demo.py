"""The main job (`navgpt2 demo`, `make demo`): demo world -> extract -> train the policy -> evaluate val_unseen.

Every stage is resumable and skipped when its output is complete: an existing world with the same seed is
reused, extraction only computes what the store lacks, training resumes from the run's last checkpoint.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

EXTRACT_SPLITS = ("val_unseen", "val_seen", "train")


@dataclass(frozen=True)
class DemoConfig:
    world: Path = Path("demo")  # where the demo world is written
    run: Path = Path("runs/demo")  # store (latents.zarr) and policy run (policy/) go here
    seed: int = 0  # world and training seed
    size: str = "default"  # demo world size: default | tiny | large
    workers: int = 0  # extraction: dask workers (0 = this process)
    preset: str = "demo"  # TrainConfig preset (manifests/train_<name>.json) or JSON path
    iterations: int | None = None  # override the preset's iterations


def run_demo(cfg: DemoConfig, echo=print) -> str:
    from pipeline.common.errors import check_int
    from pipeline.demo import generate_world
    from pipeline.demo.job import check_size
    from pipeline.r2r.scoring import format_table
    from pipeline.store.extract import ExtractConfig, check_compute, run_extract
    from policy.config import load_train_config
    from policy.predict import evaluate_checkpoint
    from policy.train import train_policy

    # every option is checked before the first stage writes anything
    check_size(cfg.size)
    check_int(cfg.seed, "--seed", "seed", 0)
    check_int(cfg.workers, "--workers", "workers", 0)
    store = cfg.run / "latents.zarr"
    extract_cfgs = [
        ExtractConfig(split=s, data_dir=cfg.world, store=store, workers=cfg.workers) for s in EXTRACT_SPLITS
    ]
    check_compute(extract_cfgs[0])
    flags = {"seed": cfg.seed} if cfg.iterations is None else {"seed": cfg.seed, "iterations": cfg.iterations}
    train_cfg = load_train_config(cfg.preset, flags=flags)
    times: dict[str, float] = {}
    t = time.perf_counter()
    echo(str(generate_world(cfg.world, seed=cfg.seed, size=cfg.size)))
    times["world"] = time.perf_counter() - t
    t = time.perf_counter()
    for extract_cfg in extract_cfgs:
        echo(run_extract(extract_cfg).paragraph())
    times["extract"] = time.perf_counter() - t
    t = time.perf_counter()
    summary = train_policy(train_cfg, store, cfg.world, cfg.run / "policy", resume=True)
    echo(summary.table())
    times["train"] = time.perf_counter() - t
    t = time.perf_counter()
    best = cfg.run / "policy" / "best.safetensors"
    report = evaluate_checkpoint(best, store, cfg.world, "val_unseen", out_dir=cfg.run / "policy")
    zeroed = evaluate_checkpoint(best, store, cfg.world, "val_unseen", blind=True)
    times["evaluate"] = time.perf_counter() - t
    timing = ", ".join(f"{k} {v:.0f} s" for k, v in times.items())
    head = f"val_unseen, best checkpoint ({timing}; total {sum(times.values()):.0f} s)"
    return f"{head}\n{format_table(report)}\n{views_check(report.metrics, zeroed.metrics)}"


def views_check(seen: dict[str, float], zeroed: dict[str, float]) -> str:
    """One line: the same checkpoint's SR / SPL with its views and with its view latents zeroed (`--blind` at
    evaluation only), and the difference: what the policy's decisions owe to what it sees."""
    d_sr, d_spl = seen["SR"] - zeroed["SR"], seen["SPL"] - zeroed["SPL"]
    return (
        f"views check: SR / SPL {seen['SR']:.2f} / {seen['SPL']:.2f} with the views, {zeroed['SR']:.2f} / "
        f"{zeroed['SPL']:.2f} with the view latents zeroed (same checkpoint): the views are worth {d_sr:+.2f} SR / "
        f"{d_spl:+.2f} SPL"
    )
