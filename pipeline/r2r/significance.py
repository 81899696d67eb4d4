"""Confidence intervals and paired tests for comparing navigation agents episode by episode (pure numpy).

R2R's episodes come in clusters: the (usually 3) instructions of one path share its start, goal and route, so
their outcomes are correlated and are not independent draws. Every function here resamples or permutes whole
clusters (`cluster_codes` turns the `path_id` of each episode into a cluster index):

- `bootstrap_means` + `percentile_ci`: the nonparametric bootstrap with the percentile interval (Efron &
  Tibshirani 1993, *An Introduction to the Bootstrap*, ch. 6 and 13), resampling clusters with replacement and
  taking the mean over the episodes drawn (the cluster bootstrap, Davison & Hinkley 1997, sec. 3.8; Field & Welsh
  2007, JASA 102).
- `paired_permutation_pvalue`: the paired permutation (approximate randomisation) test of Noreen 1989, as
  recommended for NLP by Dror et al. 2018 (*The Hitchhiker's Guide to Testing Statistical Significance in NLP*,
  ACL): under "A and B are exchangeable", swapping A's and B's outcomes on all the instructions of one path at
  once leaves the distribution unchanged; exact over every swap pattern when there are few enough clusters.
- `selection_gap`: the optimism of picking the best of several evaluations on the split that is reported.
"""

from __future__ import annotations

from collections.abc import Hashable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

CHUNK = 1000  # resamples drawn per block: bounds the [chunk, clusters] count matrix, not the result


def cluster_codes(cluster_ids: Sequence[Hashable]) -> np.ndarray:
    """[n] int cluster index of each episode, numbered by first appearance."""
    index: dict[Hashable, int] = {}
    return np.array([index.setdefault(c, len(index)) for c in cluster_ids], dtype=np.int64)


def cluster_sums(values: np.ndarray, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-cluster sums [C, k] of `values` [n, k] and cluster sizes [C] (float64)."""
    values = np.asarray(values, dtype=np.float64)
    n_clusters = int(codes.max()) + 1
    sums = np.zeros((n_clusters, values.shape[1]))
    np.add.at(sums, codes, values)
    sizes = np.bincount(codes, minlength=n_clusters).astype(np.float64)
    return sums, sizes


def _count_blocks(n_clusters: int, resamples: int, seed: int) -> Iterator[np.ndarray]:
    """Blocks of at most CHUNK rows of the [R, C] draw counts (see `resample_counts`), in order."""
    rng = np.random.default_rng(seed)
    for lo in range(0, resamples, CHUNK):
        rows = min(CHUNK, resamples - lo)
        draws = rng.integers(0, n_clusters, size=(rows, n_clusters))  # [rows, C] cluster indices
        offsets = np.arange(rows)[:, None] * n_clusters
        yield np.bincount((draws + offsets).ravel(), minlength=rows * n_clusters).reshape(rows, -1).astype(float)


def resample_counts(n_clusters: int, resamples: int, seed: int) -> np.ndarray:
    """[R, C] how often each cluster is drawn in each of `resamples` draws of `n_clusters` clusters with
    replacement; the same (n_clusters, resamples, seed) gives the same counts on every machine."""
    return np.vstack(list(_count_blocks(n_clusters, resamples, seed)))


def bootstrap_means(sums: np.ndarray, sizes: np.ndarray, resamples: int, seed: int) -> np.ndarray:
    """[R, k] episode means of each resample of `resample_counts(C, resamples, seed)`: the episodes of the drawn
    clusters pooled (a cluster drawn twice counts twice), i.e. (counts @ sums) / (counts @ sizes). Calls with the
    same seed resample the same clusters, so the intervals of two agents and of their difference are paired."""
    out = np.empty((resamples, sums.shape[1]))
    for k, counts in enumerate(_count_blocks(len(sizes), resamples, seed)):
        out[k * CHUNK : k * CHUNK + len(counts)] = (counts @ sums) / (counts @ sizes)[:, None]
    return out


def percentile_ci(replicates: np.ndarray, level: float = 0.95) -> tuple[np.ndarray, np.ndarray]:
    """The percentile interval: the (1 - level) / 2 and (1 + level) / 2 quantiles of the replicates [R, k]."""
    lo, hi = np.quantile(replicates, [(1 - level) / 2, (1 + level) / 2], axis=0)
    return lo, hi


def paired_permutation_pvalue(diff_sums: np.ndarray, resamples: int, seed: int) -> np.ndarray:
    """[k] two-sided p-values of "mean(B - A) = 0" from the per-cluster sums [C, k] of the paired differences
    B - A: the share of sign patterns s in {-1, +1}^C (one sign per cluster) with |sum_c s_c D_c| >= |sum_c D_c|.

    Clusters whose difference is 0 do not change the statistic; when 2**(the others) <= `resamples` every pattern
    is enumerated (the exact p-value), else `resamples` random patterns give (1 + hits) / (1 + resamples)
    (Phipson & Smyth 2010: never 0). Identical A and B give 1.
    """
    diff_sums = np.asarray(diff_sums, dtype=np.float64)
    observed = np.abs(diff_sums.sum(axis=0))  # [k]
    tol = 1e-9 * np.maximum(1.0, observed)  # the identity pattern summed in another order must count as a hit
    out = np.empty(diff_sums.shape[1])
    sampled = []
    for j in range(diff_sums.shape[1]):
        d = diff_sums[diff_sums[:, j] != 0.0, j]
        if 2 ** len(d) > resamples:
            sampled.append(j)
            continue
        bits = (np.arange(2 ** len(d))[:, None] >> np.arange(len(d))) & 1  # [2^m, m] every pattern once
        out[j] = float(np.mean(np.abs((1.0 - 2.0 * bits) @ d) >= observed[j] - tol[j]))
    if sampled:  # one set of random patterns for every such metric, drawn in blocks
        rng, hits = np.random.default_rng(seed), np.zeros(len(sampled))
        for lo in range(0, resamples, CHUNK):
            signs = rng.choice(np.array([-1.0, 1.0]), size=(min(CHUNK, resamples - lo), diff_sums.shape[0]))
            hits += np.sum(np.abs(signs @ diff_sums[:, sampled]) >= observed[sampled] - tol[sampled], axis=0)
        out[sampled] = (1 + hits) / (1 + resamples)
    return out


@dataclass(frozen=True)
class SelectionGap:
    chosen: int  # index of the evaluation the selection split picks (the first of equal ones)
    best: int  # index of the evaluation with the highest reported value (the first of equal ones)
    at_chosen: float  # reported value at the chosen evaluation: an honest estimate
    max_reported: float  # the highest reported value: what picking on the reported split claims
    gap: float  # max_reported - at_chosen, >= 0: the optimism of choosing on the reported split


def selection_gap(select: Sequence[float], report: Sequence[float]) -> SelectionGap:
    """Choose the evaluation that maximises `select` (e.g. val_seen SPL) and compare its `report` value (e.g.
    val_unseen SPL) with the maximum of `report` over all evaluations (one value per evaluation, same order)."""
    if len(select) != len(report) or not len(select):
        raise ValueError(f"expected two equally long non-empty sequences, got {len(select)} and {len(report)}")
    chosen, best = int(np.argmax(select)), int(np.argmax(report))
    at, top = float(report[chosen]), float(report[best])
    return SelectionGap(chosen, best, at, top, top - at)
