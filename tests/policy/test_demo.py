"""The main job's views check: one line with both evaluations and their difference."""

from __future__ import annotations

from policy.demo import views_check


def test_views_check_states_both_scores_and_the_difference():
    line = views_check({"SR": 57.59, "SPL": 50.5}, {"SR": 36.7, "SPL": 33.25})
    assert "57.59 / 50.50 with the views" in line
    assert "36.70 / 33.25 with the view latents zeroed" in line
    assert line.endswith("worth +20.89 SR / +17.25 SPL")
    assert views_check({"SR": 40.0, "SPL": 30.0}, {"SR": 41.0, "SPL": 30.0}).endswith("-1.00 SR / +0.00 SPL")
