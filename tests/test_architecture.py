"""The arrows of docs/architecture.md: cli -> policy -> pipeline, and transformers only inside pipeline/vlm."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO


def _imports(path: Path) -> set[str]:
    """Every module a file imports, at any depth (function-level imports included)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            out.add(node.module)
    return out


def _files(package: str) -> list[Path]:
    return sorted((REPO / package).rglob("*.py"))


@pytest.mark.parametrize("path", _files("pipeline"), ids=lambda p: str(p.relative_to(REPO)))
def test_pipeline_never_imports_policy_or_cli(path):
    bad = sorted(m for m in _imports(path) if m.split(".")[0] in ("policy", "cli", "tools", "benchmarks"))
    assert not bad, f"{path.relative_to(REPO)} imports {bad}"


def test_only_pipeline_vlm_imports_transformers():
    files = [*_files("pipeline"), *_files("policy"), REPO / "cli.py"]
    users = sorted(
        str(p.relative_to(REPO)) for p in files if any(m.split(".")[0] == "transformers" for m in _imports(p))
    )
    assert users and all(u.startswith("pipeline/vlm/") for u in users), users


def test_policy_never_imports_cli():
    bad = [str(p.relative_to(REPO)) for p in _files("policy") if any(m == "cli" for m in _imports(p))]
    assert not bad, bad


def test_importing_policy_leaves_transformers_and_the_cli_leaves_torch_unloaded():
    code = (
        "import sys, cli; heavy = 'torch' in sys.modules; "
        "import policy.train, policy.predict, policy.checkpoint, policy.reason, policy.demo; "
        "print(heavy, 'transformers' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, check=True)
    assert out.stdout.split() == ["False", "False"]
