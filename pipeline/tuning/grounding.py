"""Is a reasoning text grounded in where the agent goes? Pure functions of text (no model, no world).

The issue's grounding score: the share of steps whose reasoning names the room type (or an object) that the chosen
candidate leads to. Naming it *anywhere* is nearly free for a text that lists every option ("the directions lead
to the kitchen ...; the hallway ..."), so the score we report first asks it of the decision sentence - the last
sentence with a decision verb (the one that says where the agent goes), or the last sentence - and we report the
anywhere variant beside it.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from typing import NamedTuple

_SENTENCES = re.compile(r"[^.!?]+[.!?]?")
_DECISION = re.compile(
    r"\b(?:choose|chose|select|go|going|move|moving|head|heading|take|pick|proceed|walk|enter|toward|towards)\b",
    re.IGNORECASE,
)


class Grounding(NamedTuple):
    decision: bool  # the decision sentence names the destination (or an object seen that way)
    anywhere: bool  # the text names it somewhere


def decision_sentence(text: str) -> str:
    sentences = [s.strip() for s in _SENTENCES.findall(text) if s.strip()]
    if not sentences:
        return ""
    return next((s for s in reversed(sentences) if _DECISION.search(s)), sentences[-1])


def names_any(text: str, words: Iterable[str]) -> bool:
    """Whole-word, case-insensitive match of any of `words` (multi-word names allowed)."""
    return any(re.search(rf"\b{re.escape(w)}s?\b", text, re.IGNORECASE) for w in words if w)


def grounding(text: str, words: Iterable[str]) -> Grounding:
    words = list(words)
    return Grounding(names_any(decision_sentence(text), words), names_any(text, words))
