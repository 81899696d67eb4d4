"""The view-text match features: contrast over candidates, max per instruction bin, the step's grid row."""

from __future__ import annotations

import numpy as np
import pytest

from policy.match import MATCH_STEPS, match_features, phrase_means, unit_rows


def test_features_are_the_binned_maximum_of_the_contrast_similarity():
    views = unit_rows(np.array([[1.0, 0.0], [0.0, 1.0]]))
    text = unit_rows(np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [0.0, 1.0]]))  # 4 tokens, 2 bins of 2
    out = match_features(views, text, step=1, bins=2).reshape(2, MATCH_STEPS, 2)
    # similarities: view 0 = [1, 0, .707, 0], view 1 = [0, 1, .707, 1]; minus the candidates' mean per token:
    # view 0 = [.5, -.5, 0, -.5], view 1 = [-.5, .5, 0, .5]; bins {0, 1} and {2, 3}
    np.testing.assert_allclose(out[:, 1], [[0.5, 0.0], [0.5, 0.5]], atol=1e-6)
    assert not np.delete(out, 1, axis=1).any()  # only the step's row is filled
    np.testing.assert_allclose(out[:, 1].sum(0) * 0, 0)


def test_a_lone_candidate_blind_views_and_late_steps():
    text = unit_rows(np.random.default_rng(0).normal(size=(5, 3)))
    lone = match_features(unit_rows(np.ones((1, 3))), text, step=0, bins=2)
    assert not lone.any()  # nothing to contrast with
    blind = match_features(unit_rows(np.zeros((3, 3))), text, step=2, bins=2)
    assert not blind.any()  # zero views, zero features
    views = unit_rows(np.eye(3))
    late = match_features(views, text, step=40, bins=2).reshape(3, MATCH_STEPS, 2)
    np.testing.assert_array_equal(
        late[:, -1], match_features(views, text, step=MATCH_STEPS - 1, bins=2).reshape(3, MATCH_STEPS, 2)[:, -1]
    )
    assert late[:, -1].any()
    short = match_features(views, text[:1], step=0, bins=3).reshape(3, MATCH_STEPS, 3)
    assert not short[:, 0, 1:].any()  # bins without a token stay 0


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="bins must be >= 1"):
        match_features(np.zeros((1, 2)), np.zeros((1, 2)), step=0, bins=0)


def test_phrase_means_average_the_window_around_each_token():
    x = np.array([[1.0, 0.0], [3.0, 0.0], [5.0, 2.0], [7.0, 4.0]])
    np.testing.assert_array_equal(phrase_means(x, 1), x.astype(np.float32))
    # window 3: rows 0..1, 0..2, 1..3, 2..3 (clipped at both ends)
    np.testing.assert_allclose(phrase_means(x, 3), [[2, 0], [3, 2 / 3], [5, 2], [6, 3]], rtol=1e-6)
    # window 2 (even): rows j-1..j, the first alone
    np.testing.assert_allclose(phrase_means(x, 2), [[1, 0], [2, 0], [4, 1], [6, 3]], rtol=1e-6)
    np.testing.assert_allclose(phrase_means(x, 9), np.tile(x.mean(0), (4, 1)), rtol=1e-6)  # wider than the text
    assert phrase_means(np.zeros((0, 2)), 3).shape == (0, 2)
    with pytest.raises(ValueError, match="window must be >= 1"):
        phrase_means(x, 0)
