"""One step of NavGPT-2's navigational reasoning: the paper's joint prompt, instruction-aware image tokens computed
online, LLM generation, and which candidate (if any) the text commits to.

The joint prompt is exactly the paper's (`prompts.navigation_prompt`), unlike the decoupled latents of the
store: here the Q-former's text input is the instruction (paper Sec. 3.1; official `BlipPromptProcessor`), the
32 projected queries of every candidate view are spliced over its placeholders, and the frozen LLM decoder
generates with the official defaults (beam 5, repetition penalty 1.5, up to 256 new tokens, length penalty 1).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from pipeline.store.images import ViewBatch
from pipeline.vlm import prompts


@dataclass(frozen=True)
class GenerationConfig:
    num_beams: int = 5  # official NavGPT-2 default
    repetition_penalty: float = 1.5  # official default (applies to generated tokens)
    max_new_tokens: int = 256  # official default
    length_penalty: float = 1.0  # official default

    def __post_init__(self) -> None:
        if self.num_beams < 1 or self.max_new_tokens < 1 or self.repetition_penalty <= 0:
            raise ValueError(f"invalid generation settings: {self}")


class Commitment(NamedTuple):
    kind: str  # "candidate" | "direction" | "stop" | "none"
    candidate: int | None  # index in the prompt's candidate list (kind == "candidate")
    direction: str | None  # front | left | right | rear (kind == "direction")


_DECIDE = r"(?:choose|chose|select|go|move|head|take|pick|proceed|navigate|walk|turn|option|answer|next direction)"
_CAND = re.compile(r"candidate\s*(\d+)", re.IGNORECASE)
_DIRS = {
    "front": r"\b(?:front|forward|ahead|straight)\b",
    "left": r"\bleft\b",
    "right": r"\bright\b",
    "rear": r"\b(?:rear|behind|back|around)\b",
}
_STOP = re.compile(r"\b(?:stop|arrived|reached the (?:goal|destination)|destination reached)\b", re.IGNORECASE)


_CAND_AT = re.compile(r"candidate at (-?\d+(?:\.\d+)?) degrees", re.IGNORECASE)
ANGLE_TOLERANCE_DEG = 15.0  # "the candidate at 40 degrees" names the candidate within this many degrees


def commitment(text: str, n_candidates: int, rel_degrees: list[float] | None = None) -> Commitment:
    """The decision a reasoning text commits to, read the way a person grading it would.

    A candidate wins over a direction word: the first valid `Candidate k` (or, given the candidates' relative
    headings, `the candidate at D degrees`: the nearest one within 15 deg) after the last decision verb (choose,
    go, ...) that is followed by one, else the only candidate mentioned. Otherwise the first direction word after
    such a verb, else the only direction mentioned. Otherwise "stop" if the text says it stops or arrived.
    """
    verbs = [m.end() for m in re.finditer(_DECIDE, text, re.IGNORECASE)]
    cands = [(m.start(), int(m.group(1))) for m in _CAND.finditer(text) if int(m.group(1)) < n_candidates]
    if rel_degrees:
        for m in _CAND_AT.finditer(text):
            gaps = [abs(prompts.wrap_degrees(float(m.group(1)) - d)) for d in rel_degrees]
            if min(gaps) <= ANGLE_TOLERANCE_DEG:
                cands.append((m.start(), gaps.index(min(gaps))))
        cands.sort()
    dirs = sorted((m.start(), d) for d, pat in _DIRS.items() for m in re.finditer(pat, text, re.IGNORECASE))
    for kind, hits in (("candidate", cands), ("direction", dirs)):
        pick = _after_last_verb(verbs, hits)
        if pick is None and len({h for _, h in hits}) == 1:
            pick = hits[0][1]
        if pick is not None:
            return Commitment(kind, pick, None) if kind == "candidate" else Commitment(kind, None, pick)
    if _STOP.search(text):
        return Commitment("stop", None, None)
    return Commitment("none", None, None)


def _after_last_verb(verbs: list[int], hits: list[tuple[int, object]]):
    """The first hit after the latest decision verb that has a hit after it."""
    for v in reversed(verbs):
        later = [h for pos, h in hits if pos >= v]
        if later:
            return later[0]
    return None


def agreement(c: Commitment, chosen: int | None, rel_degrees: list[float]) -> str:
    """ "agree" | "disagree" | "no commitment": the text's commitment against the policy's choice (a candidate
    index of this step, or None for STOP)."""
    if c.kind == "none":
        return "no commitment"
    if c.kind == "stop":
        return "agree" if chosen is None else "disagree"
    if chosen is None:
        return "disagree"
    if c.kind == "candidate":
        return "agree" if c.candidate == chosen else "disagree"
    return "agree" if prompts.direction_word(prompts.wrap_degrees(rel_degrees[chosen])) == c.direction else "disagree"


class StepText(NamedTuple):
    prompt: str
    text: str
    rel_degrees: list[float]  # candidate headings relative to the agent, wrapped to (-180, 180]


def reason_step(
    vlm, instruction: str, views: ViewBatch, rel_headings_rad: list[float], gen: GenerationConfig
) -> StepText:
    """Generate the frozen LLM's reasoning for one step. `views`: the candidates' views, in candidate order."""
    n = len(rel_headings_rad)
    if views.vit_features is not None:
        tokens = vlm.image_tokens(None, instruction, vit_features=np.asarray(views.vit_features))
    else:
        tokens = vlm.image_tokens(vlm.preprocess(list(views.pixels)), instruction)
    if tokens.shape[0] != n:
        raise ValueError(f"{tokens.shape[0]} candidate views for {n} candidates")
    prompt = prompts.navigation_prompt(instruction, rel_headings_rad, n_query=vlm.num_query_tokens)
    text = vlm.generate(
        prompt,
        tokens,
        num_beams=gen.num_beams,
        repetition_penalty=gen.repetition_penalty,
        max_new_tokens=gen.max_new_tokens,
        length_penalty=gen.length_penalty,
    )
    return StepText(prompt, text, [prompts.wrap_degrees(math.degrees(h)) for h in rel_headings_rad])
