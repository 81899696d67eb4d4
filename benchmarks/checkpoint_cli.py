"""The shared command line of the per-checkpoint diagnostics (`greedy_decisions.py`, `vision_only.py`,
`expert_labels.py`).

`main(doc, report)` parses `CHECKPOINT... [--store] [--data-dir] [--split] [--batch] [--limit]`, calls
`report(checkpoint, store, data_dir, split, batch, limit) -> dict` per checkpoint and prints one JSON line each
(with the seconds it took). Bad input is one `error:` line and exit 2, as everywhere in navgpt2 (`fail`, which
the other benchmarks call too).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

REPO = Path(__file__).resolve().parents[1]


def fail(message: object) -> NoReturn:
    """Bad input: one `error:` line on stderr and exit code 2, no traceback."""
    print(f"error: {message}", file=sys.stderr)
    sys.exit(2)


def main(doc: str, report: Callable[[Path, Path, Path, str, int, int], dict]) -> None:
    from pipeline.common.errors import InputError

    p = argparse.ArgumentParser(description=doc.splitlines()[0])
    p.add_argument("checkpoints", type=Path, nargs="+")
    p.add_argument("--store", type=Path, default=REPO / "runs" / "demo" / "latents.zarr")
    p.add_argument("--data-dir", type=Path, default=REPO / "demo")
    p.add_argument("--split", default="val_unseen")
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--limit", type=int, default=0, help="first N episodes (0: all)")
    args = p.parse_args()
    if args.batch < 1 or args.limit < 0:
        fail(f"--batch expects >= 1 and --limit >= 0, got {args.batch} and {args.limit}")
    for ck in args.checkpoints:
        t0 = time.perf_counter()
        try:
            out = report(ck, args.store, args.data_dir, args.split, args.batch, args.limit)
        except InputError as e:
            fail(e)
        print(json.dumps({**out, "seconds": round(time.perf_counter() - t0, 1)}), flush=True)
