"""Grounding of a reasoning text, the stage-1 optimiser pieces and the NavGPT-Instruct reader: pure functions."""

import json
import math

import pytest
import torch

from pipeline.common.errors import InputError
from pipeline.r2r.navgpt_instruct import read_stage1_records
from pipeline.tuning.grounding import decision_sentence, grounding, names_any
from pipeline.tuning.optim import param_groups, warmup_cosine_lr
from pipeline.vlm.reasoner import Commitment, commitment

THOUGHT = (
    "I am in the hallway. The navigable directions lead to the kitchen to my right; a doorway behind me. "
    "Moving to my right toward the kitchen brings me closer to the red sofa, so I choose the candidate at 88 degrees."
)


def test_decision_sentence_is_the_last_one_with_a_decision_verb():
    assert decision_sentence(THOUGHT).startswith("Moving to my right toward the kitchen")
    assert decision_sentence("A sofa. A lamp.") == "A lamp."
    assert decision_sentence("") == ""


def test_grounding_decision_versus_anywhere():
    assert grounding(THOUGHT, {"kitchen"}) == (True, True)
    assert grounding(THOUGHT, {"doorway"}) == (False, True)  # listed as an option, not where it goes
    assert grounding(THOUGHT, {"bedroom", "lamp"}) == (False, False)
    assert names_any("two sofas", {"sofa"}) and not names_any("sofabed", {"sofa"})
    assert names_any("the Living Room", {"living room"})


def test_commitment_reads_candidate_at_degrees():
    degs = [-40.0, 90.0, 179.0]
    assert commitment(THOUGHT, 3, degs) == Commitment("candidate", 1, None)
    assert commitment("so I choose the candidate at -178 degrees.", 3, degs) == Commitment("candidate", 2, None)
    # nothing within 15 degrees: falls back to the direction words
    assert commitment("so I choose the candidate at 20 degrees, to my left.", 3, degs) == Commitment(
        "direction", None, "left"
    )


def test_param_groups_decay_weights_only():
    m = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.LayerNorm(4))
    decay, rest = param_groups(m.named_parameters(), 0.05)
    assert [p.shape for p in decay["params"]] == [torch.Size([4, 3])]
    assert len(rest["params"]) == 3 and rest["weight_decay"] == 0.0 and decay["weight_decay"] == 0.05


def test_warmup_cosine_lr():
    assert warmup_cosine_lr(0, 100, 1e-5, 10, 1e-8) == pytest.approx(1e-8)
    assert warmup_cosine_lr(5, 100, 1e-5, 10, 1e-8) == pytest.approx(1e-8 + 0.5 * (1e-5 - 1e-8))
    assert warmup_cosine_lr(10, 100, 1e-5, 10) == pytest.approx(1e-5)
    assert warmup_cosine_lr(55, 100, 1e-5, 10) == pytest.approx(0.5e-5)
    assert warmup_cosine_lr(100, 100, 1e-5, 10) == pytest.approx(0.0, abs=1e-12)


def _write(tmp_path, records):
    p = tmp_path / "NavGPT_val.json"
    p.write_text(json.dumps(records))
    return p


GOOD = {
    "scan": "s",
    "viewpoint": "a",
    "instruction": "go",
    "llm_thought": "I go.",
    "sample_id": "3_1",
    "candidate": {"b": {"viewID": 13, "heading": 30.0}, "c": {"viewID": 20, "heading": -90.0}},
}


def test_stage1_reader_keeps_candidate_order(tmp_path):
    (rec,) = read_stage1_records(_write(tmp_path, [GOOD]))
    assert rec.candidates == (("b", 13, 30.0), ("c", 20, -90.0)) and rec.sample_id == "3_1"
    assert rec.rel_headings_rad() == pytest.approx([math.radians(30), math.radians(-90)])


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"llm_thought": ""}, "llm_thought"),
        ({"candidate": {}}, "candidate"),
        ({"candidate": {"b": {"viewID": 36, "heading": 0}}}, "candidate.b.viewID"),
        ({"candidate": {"b": {"viewID": 3, "heading": "x"}}}, "candidate.b.heading"),
    ],
)
def test_stage1_reader_names_the_bad_field(tmp_path, change, field):
    with pytest.raises(InputError, match=f"record 0: field '{field}'"):
        read_stage1_records(_write(tmp_path, [GOOD | change]))
    with pytest.raises(InputError, match="unknown scan"):
        read_stage1_records(_write(tmp_path, [GOOD]), known_scan=lambda s: False)
