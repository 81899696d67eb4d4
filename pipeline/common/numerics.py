"""Reproducible numerics: the same bits from the same seed on any x86-64 machine, at a cost in speed.

`NAVGPT2_NUMERICS=reproducible` (what `make demo` and the tests run) fixes the compute dtype to fp32 and pins each
CPU math library to code paths that every x86-64 machine has, with each library's documented control, set in the
environment before the library loads (`apply`, called by `import pipeline`):

- ATen's vectorised kernels: `ATEN_CPU_CAPABILITY=default` (no AVX2 / AVX-512 dispatch);
- MKL, torch's BLAS: `MKL_CBWR=COMPATIBLE,STRICT` (conditional numerical reproducibility on its SSE2 branch, the
  one branch besides AUTO that MKL honours on non-Intel processors);
- oneDNN: `ONEDNN_MAX_CPU_ISA=SSE41`;
- bf16 off (`NAVGPT2_BF16=0`, `pipeline.common.precision`);
- a fixed thread count, since it changes the last bits (ATen and the libraries split work by thread): 2 for
  training and evaluation (`OMP_NUM_THREADS=2`, unless a config sets `threads`), 1 for the frozen VLM in
  extraction (`pipeline.store.units`; a dask worker runs one thread in either mode).

`native` (the default) leaves all of them to the machine: faster, but fp32 sums round differently between CPU
kinds, the dtype follows the CPU and the thread count the cores. `record()` says which numerics a process ran
under; run directories, checkpoints and stores save it.
"""

from __future__ import annotations

import os
import sys
from typing import Any

from pipeline.common.errors import InputError

ENV = "NAVGPT2_NUMERICS"
MODES = ("native", "reproducible")
PINS = {
    "ATEN_CPU_CAPABILITY": "default",
    "MKL_CBWR": "COMPATIBLE,STRICT",
    "ONEDNN_MAX_CPU_ISA": "SSE41",
    "NAVGPT2_BF16": "0",
}
# torch's thread count in reproducible mode, set when torch has not loaded yet (a process that loaded torch
# first keeps its own, and records it); in-process extraction runs its model on one thread
THREADS = {"OMP_NUM_THREADS": "2"}


def mode() -> str:
    value = os.environ.get(ENV, "native") or "native"
    if value not in MODES:
        raise InputError(ENV, f"expected one of {', '.join(MODES)}, got {value!r}")
    return value


def apply() -> str:
    """Set the pins of the current mode in the environment; refuse to when torch loaded without them."""
    current = mode()
    if current == "reproducible":
        missing = {k: v for k, v in PINS.items() if os.environ.get(k) != v}
        if missing and "torch" in sys.modules:
            raise InputError(
                ENV, f"reproducible needs {', '.join(f'{k}={v}' for k, v in missing.items())} before torch loads"
            )
        os.environ.update(PINS)
        if "torch" not in sys.modules:
            os.environ.update(THREADS)
    return current


def record() -> dict[str, Any]:
    """The numerics this process runs under: mode, torch version, the ISA each library may use, threads."""
    import torch

    return {
        "mode": mode(),
        "torch": torch.__version__,
        "aten_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "mkl_cbwr": os.environ.get("MKL_CBWR", "AUTO"),
        "onednn_max_cpu_isa": os.environ.get("ONEDNN_MAX_CPU_ISA", "ALL"),
        "threads": torch.get_num_threads(),
    }
