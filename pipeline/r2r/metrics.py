"""R2R navigation metrics with the DUET / NavGPT-2 definitions (pure functions of paths and a distance matrix).

All distances are full-graph geodesic metres; the success threshold is 3.0 m. `path` is the predicted viewpoint
sequence with revisits and backtracking kept, `gt` the reference path.

- NE  = d(path[-1], gt[-1]);  SR = 1[NE < 3] (strict);  OSR = 1[min_v d(v, goal) < 3] over path nodes
- TL  = sum of d between consecutive path nodes (a repeated node adds 0)
- SPL = SR * L_gt / max(TL, L_gt, 0.01), with L_gt summed along gt
- nDTW = exp(-DTW(path, gt) / (3 * len(gt))) with DTW cost d (Ilharco et al., 2019);  sDTW = SR * nDTW
- CLS = PC * LS (Jain et al., 2019): PC = mean_u exp(-min_v d(u, v) / 3), EPL = PC * L_gt,
  LS = EPL / (EPL + |EPL - TL|)
Aggregates are means; SR, OSR, SPL, nDTW, sDTW, CLS in percent, TL and NE in metres.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence

import numpy as np

SUCCESS_M = 3.0
METRIC_KEYS = ("TL", "NE", "SR", "OSR", "SPL", "nDTW", "sDTW", "CLS")
PERCENT_KEYS = ("SR", "OSR", "SPL", "nDTW", "sDTW", "CLS")


def path_length(idx: Sequence[int], dist: np.ndarray) -> float:
    """Summed geodesic length between consecutive nodes (indices into `dist`)."""
    if len(idx) < 2:
        return 0.0
    a = np.asarray(idx[:-1])
    b = np.asarray(idx[1:])
    return float(dist[a, b].sum())


def dtw(path: Sequence[int], gt: Sequence[int], dist: np.ndarray) -> float:
    """Dynamic time warping cost between two node sequences with cost d(path_i, gt_j)."""
    cost = dist[np.ix_(np.asarray(path), np.asarray(gt))]  # [P, G]
    p, g = cost.shape
    acc = np.full((p + 1, g + 1), np.inf)
    acc[0, 0] = 0.0
    for i in range(1, p + 1):
        row_prev = acc[i - 1]
        row = acc[i]
        c = cost[i - 1]
        for j in range(1, g + 1):
            row[j] = c[j - 1] + min(row_prev[j], row[j - 1], row_prev[j - 1])
    return float(acc[p, g])


def episode_metrics(path: Sequence[int], gt: Sequence[int], dist: np.ndarray) -> dict[str, float]:
    """All metrics of one episode; SR/OSR/SPL/nDTW/sDTW/CLS as fractions in [0, 1]."""
    goal = gt[-1]
    ne = float(dist[path[-1], goal])
    sr = float(ne < SUCCESS_M)
    osr = float(min(dist[v, goal] for v in path) < SUCCESS_M)
    tl = path_length(path, dist)
    l_gt = path_length(gt, dist)
    spl = sr * l_gt / max(tl, l_gt, 0.01)
    ndtw = float(np.exp(-dtw(path, gt, dist) / (SUCCESS_M * len(gt))))
    pc = float(np.mean([np.exp(-min(dist[u, v] for v in path) / SUCCESS_M) for u in gt]))
    epl = pc * l_gt
    denom = epl + abs(epl - tl)
    ls = epl / denom if denom > 0 else 1.0  # both zero: a one-node reference followed exactly
    return {"TL": tl, "NE": ne, "SR": sr, "OSR": osr, "SPL": spl, "nDTW": ndtw, "sDTW": sr * ndtw, "CLS": pc * ls}


def aggregate(per_episode: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Means over episodes; success-type metrics reported in percent."""
    rows = list(per_episode)
    if not rows:
        return {k: float("nan") for k in METRIC_KEYS}
    out = {}
    for k in METRIC_KEYS:
        m = float(np.mean([r[k] for r in rows]))
        out[k] = 100.0 * m if k in PERCENT_KEYS else m
    return out
