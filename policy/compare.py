"""`navgpt2 compare`: several agents' predictions on one split, with honest uncertainty (docs/evaluation.md).

A source is a predictions file (any layout `read_predictions` accepts), a run directory holding
`{split}_predictions.json`, or a directory of such run directories (e.g. one per seed), which forms one group of
several runs. Each group's per-episode metrics are averaged over its runs; the statistics are those of
`pipeline.r2r.significance`, over clusters of episodes sharing a `path_id`. Every group is compared with the
first (B - A, C - A, ...). Output: a console table, and with `out` compare.json + compare.csv.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.common.errors import InputError, check_int
from pipeline.r2r import significance as sig
from pipeline.r2r.annotations import require_ground_truth
from pipeline.r2r.datadir import DataDir
from pipeline.r2r.metrics import METRIC_KEYS, PERCENT_KEYS
from pipeline.r2r.predictions import read_predictions
from pipeline.r2r.scoring import score_trajectories
from policy.run_history import METRICS_FILE, chosen_on, predictions_path, read_history, selection_gaps

MARKER, TABLE_CSV = "compare.json", "compare.csv"
MAX_RESAMPLES = 1_000_000  # the replicates are held in memory: [resamples, metrics] float64 per group
HIGHER_IS_BETTER = tuple(k for k in METRIC_KEYS if k in PERCENT_KEYS)


@dataclass(frozen=True)
class CompareConfig:
    sources: tuple[Path, ...]  # predictions files, run dirs, or dirs of run dirs; the first is the baseline A
    split: str = "val_unseen"  # split scored (it must have ground truth)
    data_dir: Path = Path("demo")  # R2R-layout data dir
    out: Path | None = None  # write compare.json and compare.csv here
    resamples: int = 10_000  # bootstrap resamples, and random sign patterns of the permutation test
    seed: int = 0  # resampling seed: the same seed gives the same output
    level: float = 0.95  # confidence level of the intervals
    select_split: str = "val_seen"  # the split that picks an evaluation in the selection-bias report

    def __post_init__(self) -> None:
        if len(self.sources) < 2:
            raise InputError("SOURCES", f"expected at least two predictions files or run dirs, got {len(self.sources)}")
        check_int(self.resamples, "--resamples", "resamples", 100)
        if self.resamples > MAX_RESAMPLES:
            raise InputError("--resamples", f"expected at most {MAX_RESAMPLES:,}, got {self.resamples:,}")
        check_int(self.seed, "--seed", "seed", 0)


@dataclass(frozen=True)
class Group:
    label: str  # A, B, C, ...
    source: Path
    members: tuple[Path, ...]  # predictions files, one per run
    run_dirs: tuple[Path | None, ...]  # the run dir of each member (None for a bare predictions file)


def resolve_group(label: str, source: Path, split: str) -> Group:
    """A predictions file is a group of one; a dir holding `{split}_predictions.json` is one run; else each of its
    subdirectories that holds one is a run (sorted by name). A run dir without predictions is an InputError
    naming the command that writes them."""
    if source.is_file():
        return Group(label, source, (source,), (None,))
    if not source.is_dir():
        raise InputError(source, "not found; expected a predictions file or a run directory")
    if predictions_path(source, split).is_file():
        return Group(label, source, (predictions_path(source, split),), (source,))
    subdirs = sorted(d for d in source.iterdir() if d.is_dir() and not d.name.startswith("."))
    for d in subdirs:
        if (d / "best.safetensors").exists() and not predictions_path(d, split).is_file():
            raise InputError(
                d,
                f"holds a run but no {predictions_path(d, split).name}; write it with navgpt2 evaluate "
                f"--checkpoint {d / 'best.safetensors'} --split {split}",
            )
    runs = tuple(d for d in subdirs if predictions_path(d, split).is_file())
    if not runs:
        raise InputError(
            source,
            f"holds no {predictions_path(source, split).name}, itself or in a subdirectory; write one with "
            f"navgpt2 evaluate --checkpoint RUN/best.safetensors --split {split}",
        )
    return Group(label, source, tuple(predictions_path(d, split) for d in runs), runs)


def episode_matrix(path: Path, data: DataDir, split: str) -> np.ndarray:
    """[n_episodes, n_metrics] per-episode metrics of one predictions file, in the split's episode order and
    `METRIC_KEYS` order, percent metrics in percent (so that means are the aggregates `evaluate` prints)."""
    episodes = data.episodes(split)
    trajs, _ = read_predictions(path, episodes, data.graph)
    per = score_trajectories(split, trajs, episodes, data).per_episode
    scale = np.array([100.0 if k in PERCENT_KEYS else 1.0 for k in METRIC_KEYS])
    return np.array([[per[ep.instr_id][k] for k in METRIC_KEYS] for ep in episodes]) * scale


def _ci(lo: np.ndarray, hi: np.ndarray, j: int) -> list[float]:
    return [float(lo[j]), float(hi[j])]


def compare(cfg: CompareConfig) -> dict:
    """Every number of the comparison as one JSON-ready dict (see docs/evaluation.md for the statistics)."""
    data = DataDir(cfg.data_dir)
    episodes = data.episodes(cfg.split)
    require_ground_truth(episodes, data.annotation_path(cfg.split), "compared")
    groups = [resolve_group(chr(ord("A") + k), Path(s), cfg.split) for k, s in enumerate(cfg.sources)]
    codes = sig.cluster_codes([ep.path_id for ep in episodes])
    per_run = {g.label: [episode_matrix(p, data, cfg.split) for p in g.members] for g in groups}
    values = {label: np.mean(mats, axis=0) for label, mats in per_run.items()}  # [n, k] mean over runs
    n_clusters = int(codes.max()) + 1
    out: dict = {
        "split": cfg.split,
        "episodes": len(episodes),
        "clusters": n_clusters,
        "cluster_key": "path_id",
        "resamples": cfg.resamples,
        "seed": cfg.seed,
        "level": cfg.level,
        "metrics": list(METRIC_KEYS),
        "groups": [],
        "differences": [],
        "selection": [],
    }
    for g in groups:
        sums, sizes = sig.cluster_sums(values[g.label], codes)
        reps = sig.bootstrap_means(sums, sizes, cfg.resamples, cfg.seed)
        lo, hi = sig.percentile_ci(reps, cfg.level)
        run_means = np.array([m.mean(axis=0) for m in per_run[g.label]])  # [S, k]
        metrics = {}
        for j, k in enumerate(METRIC_KEYS):
            metrics[k] = {
                "mean": float(values[g.label][:, j].mean()),
                "ci": _ci(lo, hi, j),
                "episode_se": float(reps[:, j].std(ddof=1)),
                "seed_sd": float(run_means[:, j].std(ddof=1)) if len(run_means) > 1 else None,
                "per_run": [float(v) for v in run_means[:, j]],
            }
        members = [str(p) for p in g.members]
        out["groups"].append({"label": g.label, "source": str(g.source), "runs": members, "metrics": metrics})
    base = groups[0]
    for k_pair, g in enumerate(groups[1:], 1):
        diff = values[g.label] - values[base.label]  # [n, k] paired by instr_id (the split's episode order)
        sums, sizes = sig.cluster_sums(diff, codes)
        lo, hi = sig.percentile_ci(sig.bootstrap_means(sums, sizes, cfg.resamples, cfg.seed), cfg.level)
        p = sig.paired_permutation_pvalue(sums, cfg.resamples, cfg.seed + k_pair)
        metrics = {
            k: {"diff": float(diff[:, j].mean()), "ci": _ci(lo, hi, j), "p": float(p[j])}
            for j, k in enumerate(METRIC_KEYS)
        }
        out["differences"].append({"a": base.label, "b": g.label, "metrics": metrics})
    for g in groups:
        for run in g.run_dirs:
            if run is None or not (run / METRICS_FILE).is_file() or cfg.select_split == cfg.split:
                continue
            gaps = selection_gaps(read_history(run), cfg.select_split, cfg.split, HIGHER_IS_BETTER)
            if not gaps:
                continue
            row = {"label": g.label, "run": str(run), "select_split": cfg.select_split, "chosen_on": chosen_on(run)}
            row["metrics"] = {
                m: {
                    "max": gap.max_reported,
                    "at_selected": gap.at_chosen,
                    "gap": gap.gap,
                    "selected_iteration": it_sel,
                    "max_iteration": it_max,
                }
                for m, (gap, it_sel, it_max) in gaps.items()
            }
            out["selection"].append(row)
    return out


def _f(x: float | None, width: int = 7, digits: int = 2, sign: bool = False) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return f"{'-':>{width}}"
    return f"{x:>+{width}.{digits}f}" if sign else f"{x:>{width}.{digits}f}"


def table(result: dict) -> str:
    """The console summary: the sources, one line per metric and group, and the selection-bias lines."""
    level = round(100 * result["level"])
    lines = [
        f"split {result['split']}: {result['episodes']} episodes in {result['clusters']} paths; {level}% percentile "
        f"CIs from {result['resamples']} bootstrap resamples of whole paths (seed {result['seed']})"
    ]
    lines += [
        f"  {g['label']} = {g['source']} ({len(g['runs'])} run{'s' * (len(g['runs']) > 1)})" for g in result["groups"]
    ]
    diffs = {d["b"]: d["metrics"] for d in result["differences"]}
    base = result["groups"][0]["label"]
    head = f"{'metric':<7}{'':2}{'mean':>8}  {f'{level}% CI':<16}{'ep. se':>7}{'seed sd':>8}"
    lines.append(head + f"   {'diff vs ' + base:>9}  {f'{level}% CI':<18}{'p':>7}")
    for k in result["metrics"]:
        for g in result["groups"]:
            m = g["metrics"][k]
            row = f"{k:<7}{g['label']:2}{_f(m['mean'], 8)}  [{_f(m['ci'][0], 6)}, {_f(m['ci'][1], 6)}]"
            row += f"{_f(m['episode_se'])}{_f(m['seed_sd'], 8)}"
            if g["label"] in diffs:
                d = diffs[g["label"]][k]
                row += f"   {_f(d['diff'], 9, sign=True)}  [{_f(d['ci'][0], sign=True)}, {_f(d['ci'][1], sign=True)}]"
                row += f"{_f(d['p'], 7, 4)}"
            lines.append(row)
    for s in result["selection"]:
        parts = [
            f"{m} {v['max']:.2f} at its best evaluation (it. {v['max_iteration']}) vs {v['at_selected']:.2f} at the "
            f"one {s['select_split']} picks (it. {v['selected_iteration']}), gap {v['gap']:.2f}"
            for m, v in s["metrics"].items()
            if m in ("SR", "SPL")
        ]
        picked = f"; its best.safetensors was picked on {' '.join(s['chosen_on'])}" if s["chosen_on"] else ""
        lines.append(f"selection bias, {s['label']} {s['run']}, {result['split']}: " + "; ".join(parts) + picked)
    return "\n".join(lines)


def csv_text(result: dict) -> str:
    """One row per (metric, group): the group's mean and CI, and its difference from the first group."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["metric", "group", "source", "runs", "mean", "ci_low", "ci_high", "episode_se", "seed_sd",
                "diff_vs_first", "diff_ci_low", "diff_ci_high", "p_value"])  # fmt: skip
    diffs = {d["b"]: d["metrics"] for d in result["differences"]}
    for k in result["metrics"]:
        for g in result["groups"]:
            m = g["metrics"][k]
            d = diffs.get(g["label"], {}).get(k)
            row = [k, g["label"], g["source"], len(g["runs"]), m["mean"], *m["ci"], m["episode_se"], m["seed_sd"]]
            row += [d["diff"], *d["ci"], d["p"]] if d else ["", "", "", ""]
            w.writerow(["" if v is None else v for v in row])
    return buf.getvalue()


def run_compare(cfg: CompareConfig) -> str:
    """`navgpt2 compare`: the table, and compare.json + compare.csv in `cfg.out`, a new or empty directory or an
    earlier compare output apart from the inputs (`check_out_dir`, before any scoring), swapped in whole
    (`replace_dir`)."""
    from pipeline.common.jsonio import atomic_write_bytes, atomic_write_json
    from pipeline.vlm.backbone_dir import check_out_dir, replace_dir

    if cfg.out is not None:
        check_out_dir(cfg.out, MARKER, [cfg.data_dir, *cfg.sources])
    result = compare(cfg)
    text = table(result)
    if cfg.out is not None:

        def write(tmp: Path) -> None:
            atomic_write_bytes(tmp / TABLE_CSV, csv_text(result).encode())
            atomic_write_json(tmp / MARKER, result)

        replace_dir(cfg.out, write, MARKER)
        text += f"\nwritten: {cfg.out / MARKER}, {cfg.out / TABLE_CSV}"
    return text
