"""The comparison statistics against hand-computed cases and the properties a reader relies on."""

import math

import numpy as np
import pytest

from pipeline.r2r import significance as sig


def _replicates(values, cluster_ids, resamples=10_000, seed=0):
    codes = sig.cluster_codes(cluster_ids)
    sums, sizes = sig.cluster_sums(np.asarray(values, float)[:, None], codes)
    return sig.bootstrap_means(sums, sizes, resamples, seed)[:, 0]


def test_cluster_codes_number_by_first_appearance():
    assert sig.cluster_codes(["7", "7", "3", "7", "9", "3"]).tolist() == [0, 0, 1, 0, 2, 1]


def test_cluster_sums_and_sizes():
    sums, sizes = sig.cluster_sums(np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]), np.array([0, 1, 0]))
    assert sums.tolist() == [[6.0, 8.0], [3.0, 4.0]]
    assert sizes.tolist() == [2.0, 1.0]


def test_resample_counts_draw_every_cluster_count_and_repeat_with_the_seed():
    a = sig.resample_counts(7, 2500, seed=3)  # crosses a CHUNK boundary
    assert a.shape == (2500, 7) and (a.sum(axis=1) == 7).all()
    assert np.array_equal(a, sig.resample_counts(7, 2500, seed=3))
    assert not np.array_equal(a, sig.resample_counts(7, 2500, seed=4))
    assert a.mean() == pytest.approx(1.0, abs=0.02)  # each cluster drawn once per resample on average


def test_bootstrap_means_are_the_means_of_the_resample_counts():
    values = np.arange(12, dtype=float).reshape(6, 2)
    sums, sizes = sig.cluster_sums(values, np.array([0, 0, 1, 2, 2, 2]))
    counts = sig.resample_counts(3, 2500, seed=5)
    expected = (counts @ sums) / (counts @ sizes)[:, None]
    assert np.allclose(sig.bootstrap_means(sums, sizes, 2500, seed=5), expected)


def test_bootstrap_resamples_whole_clusters():
    """Cluster p holds three 0s, cluster q one 1: a resample is pp, pq or qq with probabilities 1/4, 1/2, 1/4 and
    its mean 0, 1/4 or 1; resampling episodes instead would also give 1/2, 1/3, ..."""
    reps = _replicates([0, 0, 0, 1], ["p", "p", "p", "q"], resamples=20_000)
    values, counts = np.unique(np.round(reps, 12), return_counts=True)
    assert values.tolist() == [0.0, 0.25, 1.0]
    assert (counts / counts.sum()) == pytest.approx([0.25, 0.5, 0.25], abs=0.015)


def test_correlated_clusters_widen_the_interval_by_sqrt_of_their_size():
    """300 paths of 3 identical outcomes (half 1, half 0): the cluster bootstrap SE is sqrt(0.25 / 300), the
    SE of 300 independent draws; treating the 900 episodes as independent would claim sqrt(0.25 / 900)."""
    values = np.repeat(np.arange(300) % 2, 3).astype(float)
    paths = np.repeat(np.arange(300), 3)
    clustered = _replicates(values, paths).std(ddof=1)
    naive = _replicates(values, np.arange(900)).std(ddof=1)
    assert clustered == pytest.approx(math.sqrt(0.25 / 300), rel=0.05)
    assert naive == pytest.approx(math.sqrt(0.25 / 900), rel=0.05)
    assert clustered / naive == pytest.approx(math.sqrt(3), rel=0.08)


def test_percentile_ci_of_constant_values_is_the_point_and_contains_the_mean():
    lo, hi = sig.percentile_ci(_replicates([0.4] * 9, [0, 0, 0, 1, 1, 1, 2, 2, 2])[:, None])
    assert lo[0] == pytest.approx(0.4) and hi[0] == pytest.approx(0.4)
    rng = np.random.default_rng(0)
    values = rng.random(600)
    lo, hi = sig.percentile_ci(_replicates(values, np.repeat(np.arange(200), 3))[:, None])
    assert lo[0] < values.mean() < hi[0]
    assert hi[0] - lo[0] == pytest.approx(2 * 1.96 * values.std() / math.sqrt(600), rel=0.25)


def test_percentile_ci_is_the_quantiles():
    lo, hi = sig.percentile_ci(np.arange(101, dtype=float)[:, None], level=0.9)
    assert (lo[0], hi[0]) == pytest.approx((5.0, 95.0))


@pytest.mark.parametrize(
    "diffs, p",
    [
        ([1, 1, 1], 2 / 8),  # only all + and all - reach |3|
        ([1, 2, 3], 2 / 8),
        ([1, -1, 1], 1.0),  # every pattern reaches |1|
        ([3, 1, 1, 1], 2 / 16),  # |±3 ±1 ±1 ±1| >= 6 only for all + or all -
        ([3, -1, 1], 6 / 8),  # |±3 ±1 ±1| >= 3 unless the 1s oppose the 3: 3+1+1, 3+1-1, 3-1+1 and mirrors
        ([0, 0, 0], 1.0),  # identical runs
        ([0, 5, 0], 1.0),  # one informative cluster is no evidence
    ],
)
def test_exact_permutation_pvalues(diffs, p):
    assert sig.paired_permutation_pvalue(np.array(diffs, float)[:, None], 10_000, 0)[0] == pytest.approx(p)


def test_permutation_pvalue_clearly_better_and_identical():
    rng = np.random.default_rng(1)
    better = rng.normal(1.0, 1.0, size=(200, 1))  # B ahead on most of 200 paths
    same = np.zeros((200, 1))
    p = sig.paired_permutation_pvalue(np.hstack([better, same]), 2000, 0)
    assert p[0] == pytest.approx(1 / 2001)  # no random pattern reaches it: the floor (1 + 0) / (1 + R)
    assert p[1] == 1.0


def test_random_permutation_pvalue_approaches_the_exact_one():
    d = np.array([[2.0], [1.0], [1.5], [-0.5], [1.0], [0.5], [-1.0], [2.0], [0.5], [1.0], [-0.5], [1.5]])
    exact = sig.paired_permutation_pvalue(d, 5000, 0)[0]  # 2**12 = 4096 patterns: enumerated
    sampled = sig.paired_permutation_pvalue(d, 4000, 0)[0]  # 4000 < 4096: random patterns
    assert exact == pytest.approx(
        np.mean(np.abs((1 - 2 * ((np.arange(4096)[:, None] >> np.arange(12)) & 1)) @ d[:, 0]) >= d.sum() - 1e-9)
    )
    assert sampled == pytest.approx(exact, abs=0.02)
    assert sampled == sig.paired_permutation_pvalue(d, 4000, 0)[0]  # same seed, same p


def test_selection_gap():
    g = sig.selection_gap([10.0, 30.0, 20.0], [40.0, 35.0, 50.0])
    assert (g.chosen, g.best, g.at_chosen, g.max_reported, g.gap) == (1, 2, 35.0, 50.0, 15.0)
    tie = sig.selection_gap([1.0, 1.0], [5.0, 5.0])  # the first of equal evaluations, no gap
    assert (tie.chosen, tie.best, tie.gap) == (0, 0, 0.0)
    with pytest.raises(ValueError):
        sig.selection_gap([1.0], [1.0, 2.0])
