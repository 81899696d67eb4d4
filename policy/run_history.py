"""A run directory's evaluation history and predictions, read without torch (for `navgpt2 compare`).

`metrics.jsonl` (written by `policy.train`, one line per evaluation during training):
`{"iteration": int, "loss": float, "splits": {split: {metric: value}}}`; `config.json` (`policy.checkpoint`)
holds the training config, whose `best_split` / `best_metric` chose best.safetensors; `{split}_predictions.json`
is written beside a checkpoint by `navgpt2 evaluate --checkpoint`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from pipeline.common.errors import InputError
from pipeline.common.jsonio import check_input_file, read_json
from pipeline.r2r.significance import SelectionGap, selection_gap

METRICS_FILE, CONFIG_FILE = "metrics.jsonl", "config.json"


def predictions_path(run_dir: Path, split: str) -> Path:
    return run_dir / f"{split}_predictions.json"


@dataclass(frozen=True)
class Evaluation:
    iteration: int
    splits: dict[str, dict[str, float]]  # split -> metric -> value (percent for SR, SPL, ...)


def read_history(run_dir: Path) -> list[Evaluation]:
    """Every evaluation of `run_dir/metrics.jsonl` in file order; a line that is not such an object is one
    InputError naming the line."""
    path = check_input_file(run_dir / METRICS_FILE, "a metrics.jsonl file")
    try:
        lines = path.read_bytes().decode("utf-8").splitlines()
    except UnicodeDecodeError as e:
        raise InputError(path, f"not UTF-8 text (byte {e.start})") from None
    out = []
    for k, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
            splits = {
                str(s): {str(m): float(v) for m, v in ms.items() if isinstance(v, (int, float))}
                for s, ms in row["splits"].items()
            }
            out.append(Evaluation(int(row["iteration"]), splits))
        except (ValueError, KeyError, TypeError, AttributeError):
            raise InputError(
                path, "expected {iteration, loss, splits: {split: {metric: value}}}", record=f"line {k}"
            ) from None
    return out


def chosen_on(run_dir: Path) -> tuple[str, str] | None:
    """(best_split, best_metric) that picked the run's best.safetensors, from its config.json (None without one)."""
    if not (run_dir / CONFIG_FILE).is_file():
        return None
    train = read_json(run_dir / CONFIG_FILE).get("train", {})
    split, metric = train.get("best_split"), train.get("best_metric")
    return (split, metric) if isinstance(split, str) and isinstance(metric, str) else None


def selection_gaps(
    history: list[Evaluation], select_split: str, report_split: str, metrics: tuple[str, ...]
) -> dict[str, tuple[SelectionGap, int, int]]:
    """Per metric evaluated on both splits at every evaluation: the `selection_gap` of choosing on
    `select_split` and reporting `report_split`, with the iterations of the chosen and of the best evaluation."""
    out = {}
    for m in metrics:
        rows = [e for e in history if m in e.splits.get(select_split, {}) and m in e.splits.get(report_split, {})]
        if not rows or len(rows) != len(history):
            continue
        sel = [e.splits[select_split][m] for e in rows]
        rep = [e.splits[report_split][m] for e in rows]
        if not all(map(math.isfinite, sel + rep)):
            continue
        g = selection_gap(sel, rep)
        out[m] = (g, rows[g.chosen].iteration, rows[g.best].iteration)
    return out
