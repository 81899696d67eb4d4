"""The paper's joint navigation prompt, checked against hand-written strings."""

import math

import pytest

from pipeline.vlm import prompts


@pytest.mark.parametrize(
    ("deg", "word"),
    [
        (0, "front"),
        (45, "front"),
        (-45, "front"),
        (45.01, "right"),
        (135, "right"),
        (-135, "left"),
        (-45.01, "left"),
        (135.01, "rear"),
        (-135.01, "rear"),
        (180, "rear"),
    ],
)
def test_direction_words_use_the_official_thresholds(deg, word):
    assert prompts.direction_word(deg) == word


def test_wrap_degrees_to_half_open_interval():
    assert prompts.wrap_degrees(-300.0) == pytest.approx(60.0)
    assert prompts.wrap_degrees(540.0) == pytest.approx(180.0)
    assert prompts.wrap_degrees(-180.0) == pytest.approx(180.0)
    assert prompts.wrap_degrees(190.0) == pytest.approx(-170.0)


def test_navigation_prompt_hand_written():
    slot = "[IMG]" + "<image>" * 2 + "[/IMG]"
    got = prompts.navigation_prompt(
        "Go to the kitchen.", [0.0, math.radians(-300.0), math.radians(-90.0), math.radians(170.0)], n_query=2
    )
    want = (
        "You are navigating in an indoor environment given the instruction: [INST]Go to the kitchen.[/INST];\n\n"
        "The navigable locations are listed below: {"
        f"'Candidate 0, facing 0.00 degrees, front': '{slot}', "
        f"'Candidate 1, facing 60.00 degrees, right': '{slot}', "
        f"'Candidate 2, facing -90.00 degrees, left': '{slot}', "
        f"'Candidate 3, facing 170.00 degrees, rear': '{slot}'"
        "};\n\nPlease choose the next direction."
    )
    assert got == want


def test_placeholders_are_32_per_candidate():
    p = prompts.navigation_prompt("walk", [0.1, 1.0, 2.0])
    assert p.count(prompts.IMAGE_PLACEHOLDER) == 32 * 3
    assert p.count("[IMG]") == p.count("[/IMG]") == 3


def test_stage1_prompt_has_no_markers():
    p = prompts.stage1_prompt("walk {ahead}", [0.0], n_query=1)
    assert "[INST]" not in p and "walk {ahead}" in p and "\n" not in p
