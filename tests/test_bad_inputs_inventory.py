"""docs/bad-inputs.md, the written inventory of every command's bad inputs, names each registered case exactly
once, and names no case that does not exist."""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

import test_cli_bad_inputs_pipeline as pipeline_cases
import test_cli_bad_inputs_policy as policy_cases

DOC = Path(__file__).resolve().parents[1] / "docs" / "bad-inputs.md"


def _named_cases() -> Counter:
    """Backticked names in the last column of the doc's tables."""
    names: Counter = Counter()
    for line in DOC.read_text().splitlines():
        if line.startswith("|") and not line.startswith("|---"):
            last = line.rstrip().rstrip("|").rsplit("|", 1)[-1]
            names.update(n for n in re.findall(r"`([a-z0-9_]+)`", last))
    return names


def test_every_case_is_in_the_inventory_once_and_every_named_case_exists():
    registered = set(pipeline_cases.CASES.cases) | set(policy_cases.CASES.cases)
    named = _named_cases()
    assert sorted(registered - set(named)) == []  # cases the page does not describe
    assert sorted(set(named) - registered) == []  # names the page gives that are no case
    assert sorted(n for n, k in named.items() if k > 1) == []


def test_the_inventory_counts_the_cases():
    n = len(pipeline_cases.CASES.cases) + len(policy_cases.CASES.cases)
    assert f"{n} cases" in DOC.read_text()
