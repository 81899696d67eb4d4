"""`make setup` compiles only what navgpt2 imports (tools/bytecode.py)."""

import sys
import sysconfig
from pathlib import Path

from tools import bytecode


def test_site_files_are_the_imported_site_packages_sources():
    import numpy  # noqa: F401  (imported from site-packages in every test run)

    files = bytecode.site_files()
    roots = {sysconfig.get_paths()[k] for k in ("purelib", "platlib")}
    assert str(Path(sys.modules["numpy"].__file__)) in files
    assert all(f.endswith(".py") and f.startswith(tuple(roots)) for f in files)
    repo = Path(bytecode.__file__).parents[1]
    own = (str(repo / "pipeline"), str(repo / "policy"), str(repo / "cli.py"))
    assert not any(f.startswith(own) for f in files)  # the repository's own modules are left alone


def test_compile_files_writes_bytecode(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("X = 1\n")
    assert bytecode.compile_files([str(src)]) == 1
    assert list((tmp_path / "__pycache__").glob("m.*.pyc"))
