"""Greedy XL evaluation throughput against the same-run fp32 GEMM peak, and a byte check of its predictions.

On the real R2R graphs (../shared/data/R2R) with a synthetic val_unseen store of random latents at XL width 2048
(written once into --work), a freshly initialised default policy (seed 0) rolls out the first --episodes
val_unseen episodes greedily (`policy.predict.predict`, batch --batch). Printed:
- episodes/s and decisions/s;
- the matmul FLOPs of the evaluation (`torch.utils.flop_counter.FlopCounterMode`: mm, addmm, bmm, ...), as a
  rate over the whole evaluation's wall time and as a share of the 2048^3 GEMM peak measured before and after;
- from `torch.profiler`, the share of wall time spent inside the matmul kernels, and the rate inside them;
- the sha256 of the predictions JSON: `--expect HASH` fails (exit 1) when it differs, `--write F` keeps the file.
The FLOP count and the profile are separate runs of the same evaluation, so neither slows the timed one.

Run: .venv/bin/python benchmarks/bench_eval.py [--episodes 256] [--batch 64] [--threads N] [--expect SHA]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent))
REPO = Path(__file__).resolve().parents[1]
MATMULS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::matmul", "aten::linear", "aten::baddbmm")


def main() -> None:
    from bench_model import gemm_gflops, machine

    from pipeline.r2r.datadir import DataDir
    from pipeline.store.latents import LatentStore
    from pipeline.store.synthetic import write_random_store
    from policy.config import PolicyConfig
    from policy.env import NavEnv
    from policy.model import GASAPolicy
    from policy.predict import predict

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", type=Path, default=REPO.parent / "shared" / "data" / "R2R")
    p.add_argument("--work", type=Path, default=REPO / "benchmarks" / "_work")
    p.add_argument("--episodes", type=int, default=256)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch's default)")
    p.add_argument("--expect", default=None, help="sha256 the predictions JSON must have")
    p.add_argument("--write", type=Path, default=None, help="write the predictions JSON here")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    store = args.work / f"synthetic_{args.data_dir.name}_2048_val_unseen"
    if not store.exists():
        t0 = time.perf_counter()
        write_random_store(store, args.data_dir, ["val_unseen"], d_model=2048)
        print(f"wrote synthetic store {store} in {time.perf_counter() - t0:.0f} s")
    data = DataDir(args.data_dir)
    env = NavEnv(data, LatentStore(store))
    eps = data.episodes("val_unseen")[: args.episodes]
    torch.manual_seed(0)
    model = GASAPolicy(PolicyConfig(), 2048).eval()

    def evaluate() -> list[dict]:
        return predict(model, env, eps, batch_size=args.batch, bf16=False)

    evaluate()  # warms the store cache and the GEMM primitive caches
    peak = gemm_gflops(torch.float32)
    t0 = time.perf_counter()
    preds = evaluate()
    seconds = time.perf_counter() - t0
    peak_after = gemm_gflops(torch.float32)
    with FlopCounterMode(display=False) as counter:
        evaluate()
    flops = counter.get_total_flops()
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        evaluate()
    events = prof.key_averages()
    total_us = sum(e.self_cpu_time_total for e in events)
    mm_us = sum(e.self_cpu_time_total for e in events if e.key in MATMULS)
    blob = json.dumps(preds, sort_keys=True).encode()
    sha = hashlib.sha256(blob).hexdigest()
    decisions = sum(len(t["trajectory"]) for t in preds)  # path length, an upper bound of the decisions
    rate = flops / seconds / 1e9
    peak = max(peak, peak_after)  # the attainable rate: a shared machine's moves
    print(
        f"{machine()}; torch {torch.__version__}, {torch.get_num_threads()} threads; fp32 GEMM 2048^3 peak "
        f"{peak:.0f} GFLOP/s (the higher of before and after)"
    )
    print(
        f"greedy XL evaluation: {len(eps)} val_unseen episodes, batch {args.batch}, in {seconds:.1f} s = "
        f"{len(eps) / seconds:.2f} episodes/s ({decisions} trajectory points)"
    )
    print(f"matmul FLOPs {flops / 1e9:.0f} G -> {rate:.0f} GFLOP/s over the wall time = {rate / peak:.0%} of the peak")
    print(
        f"profile: {mm_us / total_us:.0%} of op time in matmuls, {flops / (mm_us / 1e6) / 1e9:.0f} GFLOP/s inside "
        f"them = {flops / (mm_us / 1e6) / 1e9 / peak:.0%} of the peak"
    )
    print(f"predictions sha256 {sha}")
    if args.write is not None:
        args.write.write_bytes(blob)
    if args.expect is not None and sha != args.expect:
        sys.exit(f"error: predictions differ from the expected sha256 {args.expect}")


if __name__ == "__main__":
    main()
