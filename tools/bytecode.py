"""Compile to bytecode the installed modules navgpt2 imports, and only those (`make setup`, after
`pip install --no-compile`).

It imports what the commands and the tests use, the frozen VLM's lazily loaded transformers modules included (by
loading the shipped `tiny` backbone), and compiles exactly the imported files that live in the environment's
site-packages; anything missed is compiled in memory at import, as without it. The repository's own modules are
left alone: the user's `PYTHONDONTWRITEBYTECODE` decides for those. Why: pip would byte-compile every installed
file, most of them never imported, and where `PYTHONDONTWRITEBYTECODE` is set nothing compiles a module at import,
so without bytecode every process would recompile what it imports.

Run: python -m tools.bytecode
"""

from __future__ import annotations

import compileall
import multiprocessing
import os
import sys
import sysconfig
import time
from concurrent.futures import ProcessPoolExecutor


def import_what_navgpt2_uses() -> None:
    import dask.distributed  # noqa: F401  (distributed extraction and its tests)
    import matplotlib.pyplot  # noqa: F401
    import pytest  # noqa: F401
    import sacrebleu  # noqa: F401

    import cli  # noqa: F401  (typer, rich)
    import pipeline.store.extract  # noqa: F401
    import pipeline.tuning.stage1  # noqa: F401
    import policy.demo  # noqa: F401
    import policy.predict  # noqa: F401
    import policy.reason  # noqa: F401
    import policy.train  # noqa: F401
    from pipeline.demo import generate_world  # noqa: F401
    from pipeline.vlm.backbone import FrozenVLM
    from pipeline.vlm.presets import resolve_backbone

    FrozenVLM.load(resolve_backbone("tiny"))  # transformers imports its model, tokenizer and processor modules lazily


def site_files() -> list[str]:
    """The .py files of the imported modules that live in this environment's site-packages."""
    roots = tuple({sysconfig.get_paths()[k] for k in ("purelib", "platlib")})
    files = {getattr(m, "__file__", None) for m in list(sys.modules.values())}
    return sorted(f for f in files if isinstance(f, str) and f.endswith(".py") and f.startswith(roots))


def compile_files(files: list[str]) -> int:
    return sum(bool(compileall.compile_file(f, quiet=2)) for f in files)


def main() -> None:
    t0 = time.perf_counter()
    import_what_navgpt2_uses()
    files = site_files()
    n = max(1, min(len(os.sched_getaffinity(0)), 8))
    # spawned workers (this process has torch's thread pools; a forked child of it must not use them)
    with ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("spawn")) as pool:
        ok = sum(pool.map(compile_files, [files[i::n] for i in range(n)]))
    print(f"byte-compiled {ok} of {len(files)} imported site-packages modules in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
