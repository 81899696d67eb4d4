"""The speed cost of reproducible numerics (`pipeline.common.numerics`), side by side in one run.

For each mode a fresh process (the pins must be set before torch loads) times a 1024^3 fp32 GEMM and
`--iterations` iterations of the demo preset's training on an existing demo store, with the dtype each mode
resolves (native: bf16 where the CPU has it); prints ms per iteration, GFLOP/s and the ratios.

Run: .venv/bin/python benchmarks/bench_numerics.py --data-dir demo --store runs/demo/latents.zarr [--iterations 20]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

CHILD = """
import json, sys, time
from pipeline.common import numerics
numerics.apply()
import torch
from pipeline.common.config import override
from policy.config import load_train_config
from policy.train import train_policy

a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
for _ in range(3):
    a @ b
t = time.perf_counter()
for _ in range(10):
    a @ b
gemm = 2 * 1024**3 * 10 / (time.perf_counter() - t) / 1e9
data, store, out, iterations = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
cfg = override(load_train_config("demo"), {"iterations": iterations, "eval_every": iterations, "eval_limit": 1})
summary = train_policy(cfg, store, data, out, progress=False)
print(json.dumps({**numerics.record(), "bf16": cfg.bf16, "gemm_gflops": gemm, "ms_per_iteration": summary.ms_per_iteration}))
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data-dir", type=Path, default=REPO / "demo")
    p.add_argument("--store", type=Path, default=REPO / "runs" / "demo" / "latents.zarr")
    p.add_argument("--iterations", type=int, default=20)
    args = p.parse_args()
    rows = {}
    for mode in ("native", "reproducible"):
        with tempfile.TemporaryDirectory() as tmp:
            env = {**os.environ, "NAVGPT2_NUMERICS": mode, "PYTHONPATH": str(REPO)}
            for name in ("ATEN_CPU_CAPABILITY", "MKL_CBWR", "ONEDNN_MAX_CPU_ISA", "NAVGPT2_BF16"):
                env.pop(name, None)
            argv = [str(args.data_dir), str(args.store), str(Path(tmp) / "run"), str(args.iterations)]
            out = subprocess.run([sys.executable, "-c", CHILD, *argv], env=env, capture_output=True, text=True)
            if out.returncode:
                sys.exit(out.stderr)
            rows[mode] = json.loads(out.stdout.strip().splitlines()[-1])
            print(mode, json.dumps(rows[mode]))
    n, r = rows["native"], rows["reproducible"]
    print(
        f"reproducible / native: GEMM {r['gemm_gflops'] / n['gemm_gflops']:.2f}x the GFLOP/s, "
        f"training {r['ms_per_iteration'] / n['ms_per_iteration']:.2f}x the ms per iteration"
    )


if __name__ == "__main__":
    main()
