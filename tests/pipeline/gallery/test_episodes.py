from pathlib import Path

import pytest

from pipeline.gallery.episodes import Divergence, agent_labels, describe, first_divergence


def test_an_identical_route_does_not_diverge_and_turning_in_place_is_not_a_move():
    assert first_divergence(["a", "b", "b", "c"], ["a", "b", "c"]) is None
    assert describe(None) == "follows the reference exactly"


def test_a_route_that_takes_another_edge_leaves_at_the_last_shared_viewpoint():
    div = first_divergence(["a", "b", "x", "c"], ["a", "b", "c"])
    assert div == Divergence(1, "b", "leaves")
    assert describe(div) == "leaves the reference after 1 move"
    assert describe(first_divergence(["a", "x"], ["a", "b"])) == "leaves the reference at the start"
    assert describe(Divergence(3, "d", "leaves")) == "leaves the reference after 3 moves"


def test_stopping_early_and_going_past_the_goal():
    assert first_divergence(["a", "b"], ["a", "b", "c"]) == Divergence(1, "b", "stops short")
    assert first_divergence(["a", "b", "c", "d"], ["a", "b", "c"]) == Divergence(2, "c", "goes past")
    assert first_divergence(["a"], ["a", "b"]) == Divergence(0, "a", "stops short")


def test_routes_from_different_starts_are_refused():
    with pytest.raises(ValueError, match="different viewpoints"):
        first_divergence(["x", "b"], ["a", "b"])


def test_labels_are_file_names_with_parents_only_where_names_clash(tmp_path):
    a, b, c = (
        tmp_path / "seed0/run/val_predictions.json",
        tmp_path / "seed1/run/val_predictions.json",
        tmp_path / "x.json",
    )
    assert agent_labels([a, b, c]) == ["seed0/run/val_predictions.json", "seed1/run/val_predictions.json", "x.json"]
    assert agent_labels([Path("p.json")]) == ["p.json"]
