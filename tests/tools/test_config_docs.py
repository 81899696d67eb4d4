"""docs/training.md is what `python -m tools.config_docs` writes from the configs as they are."""

from tools.config_docs import DOC, render


def test_training_doc_is_fresh():
    assert DOC.read_text() == render(), "docs/training.md is stale: run `python -m tools.config_docs`"
