"""Diagnostic: how a checkpoint's greedy episodes end, to tell a lost STOP from a longer search.

For each checkpoint, greedy rollouts (as `navgpt2 evaluate`) over a split, reporting per episode: decisions made,
whether the last one was the predicted STOP (else the episode ran out of steps or of unvisited nodes and the agent
went to the visited node of highest stop probability, the official end rule), and viewpoints moved through per
decision (a chosen ghost node several hops away is reached along the partial-graph shortest path; the end rule's
move counts too), and where it ends: on the goal itself or elsewhere inside R2R's 3 m success radius.
docs/experiments.md, "BC + DAgger against BC", reads BC against BC + DAgger with it.

Run: .venv/bin/python benchmarks/greedy_decisions.py --store runs/demo/latents.zarr --data-dir demo \
         RUN_A/best.safetensors RUN_B/best.safetensors
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def episode_ends(log, n_episodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Per episode of one rollout's DecisionLog: (decisions made, was the last one STOP)."""
    ep = np.asarray(log.episode)
    decisions = np.bincount(ep, minlength=n_episodes)
    last = np.full(n_episodes, -1)
    last[ep] = np.arange(len(ep))  # later decisions overwrite earlier ones
    stopped = np.array([s >= 0 and log.chosen[s] is None for s in last])
    return decisions, stopped


def decisions_report(checkpoint: Path, store_path: Path, data_dir: Path, split: str, batch: int, limit: int) -> dict:
    import torch

    from pipeline.r2r.metrics import SUCCESS_M
    from policy.predict import open_checkpoint
    from policy.rollout import rollout

    model, meta, _, episodes, env = open_checkpoint(checkpoint, store_path, data_dir, split, limit=limit)
    episodes = sorted(episodes, key=lambda e: e.scan)
    dec, stop, hops, goal_m = [], [], [], []
    with torch.no_grad():
        for k in range(0, len(episodes), batch):
            part = episodes[k : k + batch]
            res = rollout(model, env, part, "argmax", max_steps=meta.train.max_steps, bf16=meta.train.bf16)
            d, s = episode_ends(res.log, len(part))
            dec.append(d)
            stop.append(s)
            # viewpoints moved through per decision: the trajectory (every hop, the start included) over decisions
            hops.append([(len(t["trajectory"]) - 1) / max(n, 1) for t, n in zip(res.trajectories(), d, strict=True)])
            goal_m.append([st.graph.distance(st.viewpoint, st.episode.goal) for st in res.states])
    dec, stop, hops, goal_m = map(np.concatenate, (dec, stop, hops, goal_m))
    return {
        "checkpoint": str(checkpoint),
        "split": split,
        "episodes": len(dec),
        "decisions_per_episode": round(float(dec.mean()), 2),
        "stopped_pct": round(100 * float(stop.mean()), 1),
        "hit_max_steps_pct": round(100 * float((dec >= meta.train.max_steps).mean()), 1),
        "hops_per_decision": round(float(hops.mean()), 3),
        "ends_on_goal_pct": round(100 * float((goal_m == 0).mean()), 1),
        "ends_within_3m_pct": round(100 * float((goal_m < SUCCESS_M).mean()), 1),
    }


if __name__ == "__main__":
    from benchmarks.checkpoint_cli import main

    main(__doc__, decisions_report)
