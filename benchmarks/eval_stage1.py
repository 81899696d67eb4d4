"""Stage-1 quality of backbones on the validation reasoning records (not a timing): BLEU-4 against the ground-truth
`llm_thought` and, on demo worlds, the grounding score (decision sentence / anywhere) against where each record's
agent goes. Same code as `tune-qformer`'s per-epoch validation.

Run: .venv/bin/python benchmarks/eval_stage1.py --data-dir demo --backbone tiny-random --backbone tiny \
         --backbone runs/stage1/backbone [--limit 0] [--beams 1] [--repetition-penalty 1.0]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> None:
    from pipeline.r2r.datadir import DataDir
    from pipeline.r2r.navgpt_instruct import read_stage1_records
    from pipeline.store.units import make_source
    from pipeline.tuning.stage1 import (
        VAL_FILES,
        ViewFeatures,
        bleu4,
        find_records_file,
        generate,
        grounding_scores,
        record_targets,
    )
    from pipeline.vlm.backbone import FrozenVLM
    from pipeline.vlm.presets import resolve_backbone

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-dir", type=Path, default=Path("demo"))
    ap.add_argument("--backbone", action="append", required=True)
    ap.add_argument("--limit", type=int, default=0, help="validation records (0 = all)")
    ap.add_argument("--beams", type=int, default=1)
    ap.add_argument("--repetition-penalty", type=float, default=1.0)
    ap.add_argument("--max-new-tokens", type=int, default=160)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    data = DataDir(args.data_dir)
    val = read_stage1_records(find_records_file(args.data_dir, VAL_FILES), data.has_scan)
    val = val[: args.limit] if args.limit else val
    targets = record_targets(data, val)
    results = {}
    for name in args.backbone:
        t = time.perf_counter()
        vlm = FrozenVLM.load(resolve_backbone(name), name=name)
        texts = generate(
            vlm,
            val,
            ViewFeatures(vlm, make_source("demo", args.data_dir)),
            args.beams,
            args.max_new_tokens,
            args.repetition_penalty,
        )
        g = grounding_scores(args.data_dir, val, texts, targets)
        results[name] = {
            "bleu4": bleu4(texts, [r.thought for r in val]),
            "grounding": g,
            "example": texts[0],
            "seconds": round(time.perf_counter() - t, 1),
        }
        gs = f"grounding {g['decision']:.1f}% decision / {g['anywhere']:.1f}% anywhere" if g else "no grounding labels"
        print(f"{name}: {len(val)} records, BLEU-4 {results[name]['bleu4']:.2f}, {gs} ({results[name]['seconds']} s)")
        print(f"  e.g. {texts[0][:300]}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
