"""Scoring trajectories against a split: the one place where per-episode metrics are computed and aggregated."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from pipeline.common.errors import InputError
from pipeline.r2r.annotations import Episode, require_ground_truth
from pipeline.r2r.datadir import DataDir
from pipeline.r2r.metrics import METRIC_KEYS, aggregate, episode_metrics

log = logging.getLogger(__name__)


@dataclass
class Report:
    split: str
    episodes: int
    metrics: dict[str, float]
    per_episode: dict[str, dict[str, float]]
    missing: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        out = {"split": self.split, "episodes": self.episodes, "metrics": self.metrics, "per_episode": self.per_episode}
        if self.missing:
            out["missing"] = len(self.missing)
        return out


def score_trajectories(
    split: str,
    trajectories: Mapping[str, Sequence[str]],
    episodes: Sequence[Episode],
    data: DataDir,
    missing: Sequence[str] = (),
) -> Report:
    """Metrics of every episode that has a trajectory, on full-graph geodesic distances of its scan; episodes
    without a reference route (`require_ground_truth`) are refused."""
    require_ground_truth([ep for ep in episodes if ep.instr_id in trajectories], data.annotation_path(split))
    per_episode: dict[str, dict[str, float]] = {}
    for ep in episodes:
        if ep.instr_id not in trajectories:
            continue
        g = data.graph(ep.scan)
        idx = g.index
        m = episode_metrics([idx[v] for v in trajectories[ep.instr_id]], [idx[v] for v in ep.path], g.distances)
        per_episode[ep.instr_id] = m
    return Report(split, len(per_episode), aggregate(per_episode.values()), per_episode, list(missing))


def format_table(report: Report) -> str:
    """The console summary: one header row, one value row."""
    head = f"{'split':<12}{'episodes':>9}" + "".join(f"{k:>8}" for k in METRIC_KEYS)
    row = f"{report.split:<12}{report.episodes:>9}" + "".join(f"{report.metrics[k]:>8.2f}" for k in METRIC_KEYS)
    return head + "\n" + row


def evaluate_predictions_job(predictions, data_dir, split: str, output=None, allow_partial: bool = False) -> str:
    """`navgpt2 evaluate --predictions`: score a predictions file; write the metrics JSON to `output` if given (not
    an input: `check_output_file`, refused before scoring); returns the table (and how many episodes had no prediction, with `allow_partial`)."""
    from pipeline.common.jsonio import atomic_write_json, check_output_file
    from pipeline.r2r.predictions import read_predictions

    data = DataDir(data_dir)
    if output is not None:
        check_output_file(output, [predictions], [data.connectivity_dir, data.annotations_dir])
    episodes = data.episodes(split)
    require_ground_truth(episodes, data.annotation_path(split))
    trajs, missing = read_predictions(predictions, episodes, data.graph, allow_partial=allow_partial)
    if not trajs:
        raise InputError(predictions, f"no prediction for any episode of split {split!r}; nothing to score")
    report = score_trajectories(split, trajs, episodes, data, missing)
    if output is not None:
        atomic_write_json(output, report.to_json())
    text = format_table(report)
    return text + (f"\n{len(missing)} episodes had no prediction and were not scored" if missing else "")
