"""End-to-end speed of policy training and evaluation over a latent store (environment + store + model).

Measures, on a data dir and a store (by default the real R2R graphs of ../shared/data/R2R with a synthetic
store of random latents at XL width 2048, written once into --work):
- training: BC + DAgger iterations (one teacher and one sampled rollout of --batch episodes each, one
  backward, clip, fused AdamW): rollout episodes/s, decisions/s, ms/iteration;
- evaluation: greedy batched rollouts of --eval-episodes val_unseen episodes: episodes/s;
- with --model: the policy alone at the official shapes (B=8, 4 candidates, 60 tokens, 20 nodes, XL width),
  ms per training step against the official 501 ms, and achieved GFLOP/s against fp32/bf16 GEMM peaks
  (reuses benchmarks/bench_model.py).

Run: .venv/bin/python benchmarks/bench_policy.py [--width 2048] [--batch 16] [--iterations 5] [--model] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    from pipeline.common.memory import HeapTrimmer
    from pipeline.common.precision import bf16_is_fast
    from pipeline.r2r.datadir import DataDir
    from pipeline.store.latents import LatentStore
    from pipeline.store.synthetic import write_random_store
    from policy.config import PolicyConfig, TrainConfig
    from policy.env import NavEnv
    from policy.iteration import apply_gradients, batch_at, iteration_backward
    from policy.model import GASAPolicy
    from policy.predict import predict

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", type=Path, default=REPO.parent / "shared" / "data" / "R2R")
    p.add_argument("--store", type=Path, default=None, help="an existing store (else a synthetic one in --work)")
    p.add_argument("--work", type=Path, default=REPO / "benchmarks" / "_work")
    p.add_argument("--width", type=int, default=2048, help="latent width of the synthetic store")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--eval-episodes", type=int, default=64)
    p.add_argument("--eval-batch", type=int, default=None, help="episodes per evaluation rollout (default: --batch)")
    p.add_argument(
        "--dtype",
        choices=("auto", "bf16", "fp32"),
        default="auto",
        help="compute dtype (auto: bf16 where native, pipeline.common.precision)",
    )
    p.add_argument("--hidden", type=int, default=768, help="policy width (768 = official)")
    p.add_argument("--model", action="store_true", help="also run bench_model at the official shapes")
    p.add_argument(
        "--splits", default="train,val_unseen", help="splits of the synthetic store (train is needed to train)"
    )
    p.add_argument(
        "--loss-slots", type=int, default=None, help="padded graph slots per loss chunk (default: train.py's)"
    )
    p.add_argument("--cache-gb", type=float, default=None, help="store chunk cache (default: LatentStore's)")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()

    splits = args.splits.split(",")
    # the splits are in the name: a store written for other splits must not be picked up by mistake
    store = args.store or args.work / f"synthetic_{args.data_dir.name}_{args.width}_{'+'.join(splits)}"
    if args.store is None and not store.exists():
        t0 = time.perf_counter()
        write_random_store(store, args.data_dir, splits, d_model=args.width)
        print(f"wrote synthetic store {store} in {time.perf_counter() - t0:.0f} s")
    data = DataDir(args.data_dir)
    latents = (
        LatentStore(store) if args.cache_gb is None else LatentStore(store, cache_bytes=int(args.cache_gb * (1 << 30)))
    )
    env = NavEnv(data, latents)
    heads = 12 if args.hidden % 12 == 0 else 2
    pc = PolicyConfig() if args.hidden == 768 else PolicyConfig(hidden=args.hidden, heads=heads, ffn=4 * args.hidden)
    bf16 = bf16_is_fast() if args.dtype == "auto" else args.dtype == "bf16"
    cfg = TrainConfig(batch_size=args.batch, bf16=bf16, policy=pc)
    torch.manual_seed(0)
    model = GASAPolicy(pc, latents.d_model).train()
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    train_eps = data.episodes("train")
    results: dict[str, object] = {
        "store": str(store),
        "width": latents.d_model,
        "batch": args.batch,
        "bf16": cfg.bf16,
        "threads": torch.get_num_threads(),
    }
    times, episodes = [], 0
    trim = HeapTrimmer()
    slots = {} if args.loss_slots is None else {"max_slots": args.loss_slots}
    for k in range(args.iterations + 1 if args.iterations else 0):
        bs = [[train_eps[i] for i in batch_at(len(train_eps), args.batch, 2 * k + r, 0, 0)] for r in (0, 1)]
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        _, n = iteration_backward(model, env, (bs[0], bs[1]), cfg, **slots)  # the production path (policy/train.py)
        apply_gradients(model, opt, cfg.grad_clip)
        trim()  # as train.py
        if k:  # the first iteration warms the store cache and the GEMM primitive caches
            times.append(time.perf_counter() - t0)
            episodes += n
    train_s = sum(times)
    results["train_episodes_per_s"] = episodes / train_s if train_s else float("nan")
    results["train_ms_per_iteration"] = 1e3 * train_s / len(times) if times else float("nan")
    # peak so far = training's (the 3 GB target is for training; evaluation at a large batch peaks higher)
    results["train_peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    eval_eps = data.episodes("val_unseen")[: args.eval_episodes]
    eval_batch = args.eval_batch or args.batch
    results["eval_batch"] = eval_batch
    t0 = time.perf_counter()
    predict(model, env, eval_eps, batch_size=eval_batch, bf16=cfg.bf16)
    results["eval_episodes_per_s"] = len(eval_eps) / (time.perf_counter() - t0)
    results["eval_seconds"] = time.perf_counter() - t0
    results["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    print(
        f"train: {results['train_episodes_per_s']:.1f} episodes/s ({results['train_ms_per_iteration']:.0f} ms per "
        f"iteration of 2 x {args.batch} episodes); eval: {results['eval_episodes_per_s']:.1f} episodes/s "
        f"(width {latents.d_model}, {'bf16' if cfg.bf16 else 'fp32'}, {torch.get_num_threads()} threads); "
        f"{len(eval_eps)} eval episodes (batch {eval_batch}) in {results['eval_seconds']:.1f} s; peak RSS: training "
        f"{results['train_peak_rss_gb']:.2f} GB, with evaluation {results['peak_rss_gb']:.2f} GB"
    )
    if args.model:  # the policy alone at the official shapes (all of bench_model's figures, printed there)
        import bench_model

        results["model"] = bench_model.run(["math"], repeats=5, steps=6)
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
