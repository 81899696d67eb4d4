"""Reasoning-action agreement: what a reasoning text commits to, and generation settings reaching `generate`."""

import numpy as np
import pytest

from pipeline.store.images import ViewBatch
from pipeline.vlm.reasoner import Commitment, GenerationConfig, agreement, commitment, reason_step


@pytest.mark.parametrize(
    ("text", "want"),
    [
        (
            "Candidate 0 shows a bedroom and Candidate 2 a kitchen, so I will go to Candidate 2.",
            Commitment("candidate", 2, None),
        ),
        ("I choose Candidate 1 because Candidate 3 leads back to the hallway.", Commitment("candidate", 1, None)),
        ("Candidate 9 is not listed; the kitchen is ahead, so I move forward.", Commitment("direction", None, "front")),
        ("There is a sofa. Turn left into the dining room.", Commitment("direction", None, "left")),
        ("I have reached the destination and will stop here.", Commitment("stop", None, None)),
        ("a a a the the", Commitment("none", None, None)),
    ],
)
def test_commitment(text, want):
    assert commitment(text, n_candidates=4) == want


def test_agreement_compares_index_direction_and_stop():
    degs = [0.0, 90.0, -100.0]
    assert agreement(Commitment("candidate", 1, None), 1, degs) == "agree"
    assert agreement(Commitment("candidate", 1, None), 2, degs) == "disagree"
    assert agreement(Commitment("direction", None, "left"), 2, degs) == "agree"
    assert agreement(Commitment("direction", None, "left"), 0, degs) == "disagree"
    assert agreement(Commitment("stop", None, None), None, degs) == "agree"
    assert agreement(Commitment("candidate", 0, None), None, degs) == "disagree"
    assert agreement(Commitment("none", None, None), 0, degs) == "no commitment"


def test_generation_settings_and_placeholders_reach_generate(tiny_backbone):
    from pipeline.vlm.backbone import FrozenVLM

    vlm = FrozenVLM.load(tiny_backbone)
    seen = {}
    real = vlm.model.language_model.generate

    def spy(**kw):
        seen.update(kw)
        return real(**kw)

    vlm.model.language_model.generate = spy
    rng = np.random.default_rng(0)
    views = ViewBatch(rng.integers(0, 255, (3, 120, 160, 3), dtype=np.uint8), None)
    gen = GenerationConfig(num_beams=2, repetition_penalty=1.2, max_new_tokens=5, length_penalty=0.5)
    out = reason_step(vlm, "walk to the sofa", views, [0.0, 1.6, -5.2], gen)
    assert (seen["num_beams"], seen["repetition_penalty"], seen["max_new_tokens"], seen["length_penalty"]) == (
        2,
        1.2,
        5,
        0.5,
    )
    assert seen["inputs_embeds"].shape[1] > 96  # 3 x 32 image tokens spliced into the prompt
    assert out.prompt.count("<image>") == 96
    assert out.rel_degrees[2] == pytest.approx(-5.2 * 180 / np.pi + 360)
    assert isinstance(out.text, str)
