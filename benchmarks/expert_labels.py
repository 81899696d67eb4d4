"""Diagnostic: where DUET's expert and the "walked" expert (`TrainConfig.expert_cost`) label a DAgger rollout
differently, and what each label costs the agent.

For each checkpoint, the DAgger rollout training runs (`expl_sample`: greedy, a random action on 40% of the
decisions, the episode ends on the predicted STOP) over a split, twice from the same torch seed, labelled once
with each cost. The labels do not steer an `expl_sample` rollout, so both visit the same states (checked); per
decision it compares the two labels and, for each, the metres the agent would walk to the labelled node on its
partial map plus the full-graph metres from there to the goal: what following the label costs. docs/experiments.md,
"BC + DAgger against BC", reads it.

Run: .venv/bin/python benchmarks/expert_labels.py --store STORE --data-dir demo --split train --limit 512 \
         RUN/best.safetensors
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def label_costs(log, states) -> np.ndarray:
    """[decisions] metres of each decision's label: walked on the partial map to the node, then full-graph to the
    goal (0 for STOP at the goal). The map only grows, so the final map's indices are the decision-time ones."""
    out = np.zeros(len(log))
    for s, (i, label) in enumerate(zip(log.episode, log.labels, strict=True)):
        if label == 0:
            continue
        st = states[i]
        walk = log.dists[s][st.gmap.index[log.viewpoint[s]], label - 1]
        out[s] = walk + st.graph.distance(st.gmap.nodes[label - 1], st.episode.goal)
    return out


def labels_report(checkpoint: Path, store_path: Path, data_dir: Path, split: str, batch: int, limit: int) -> dict:
    import torch

    from policy.predict import open_checkpoint
    from policy.rollout import rollout

    model, meta, _, episodes, env = open_checkpoint(checkpoint, store_path, data_dir, split, limit=limit)
    kw = {"max_steps": meta.train.max_steps, "bf16": meta.train.bf16, "with_loss": False,
          "expl_max_ratio": meta.train.expl_max_ratio}  # fmt: skip
    full_c, walked_c, differ, stop = [], [], [], []
    with torch.no_grad():
        for k in range(0, len(episodes), batch):
            part = episodes[k : k + batch]
            runs = []
            for cost in ("full", "walked"):
                torch.manual_seed(k)  # the same exploration draws for both labellings
                runs.append(rollout(model, env, part, "expl_sample", expert_cost=cost, **kw))
            full, walked = runs
            assert full.log.chosen == walked.log.chosen, "the labels steered the rollout"
            full_c.append(label_costs(full.log, full.states))
            walked_c.append(label_costs(walked.log, walked.states))
            differ.append(np.asarray(full.log.labels) != np.asarray(walked.log.labels))
            stop.append(np.asarray(full.log.labels) == 0)
    full_c, walked_c, differ, stop = map(np.concatenate, (full_c, walked_c, differ, stop))
    return {"checkpoint": str(checkpoint), "split": split, "episodes": len(episodes), "decisions": len(differ),
            "stop_labels_pct": round(100 * float(stop.mean()), 1),
            "labels_differ_pct": round(100 * float(differ.mean()), 1),
            "full_label_cost_m": round(float(full_c.mean()), 2), "walked_label_cost_m": round(float(walked_c.mean()), 2),
            "extra_m_where_they_differ": round(float((full_c - walked_c)[differ].mean()), 2) if differ.any() else 0.0}  # fmt: skip


if __name__ == "__main__":
    from benchmarks.checkpoint_cli import main

    main(__doc__, labels_report)
