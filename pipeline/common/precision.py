"""Which compute dtype is fast here: bf16 autocast only where the hardware multiplies bf16 natively.

`bf16_is_fast` says yes on a CUDA device that supports bf16 and on a CPU with AMX-BF16 or AVX512-BF16; anywhere
else oneDNN emulates bf16 and it runs slower than fp32, so the defaults ask `bf16_is_fast` instead of assuming bf16.
The answer is read from the CPU's feature flags (deterministic, no timing), or from `NAVGPT2_BF16=1|0`, which
overrides it. What a run resolved is recorded in its config or store manifest, so a resumed run or a later
evaluation computes in the same dtype on any machine.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

from pipeline.common.errors import InputError

NATIVE_BF16_FLAGS = ("amx_bf16", "avx512_bf16")  # /proc/cpuinfo flags of native bf16 matmul instructions
ENV_OVERRIDE = "NAVGPT2_BF16"


@functools.cache
def _cpu_flags() -> frozenset[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:  # not Linux: no flags, so fp32 (the safe choice)
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


def cpu_has_native_bf16(flags: frozenset[str] | None = None) -> bool:
    """True when the CPU has AMX-BF16 or AVX512-BF16 (`flags` defaults to this machine's)."""
    flags = _cpu_flags() if flags is None else flags
    return any(f in flags for f in NATIVE_BF16_FLAGS)


def bf16_is_fast(device: str = "cpu") -> bool:
    """Whether bf16 autocast should be the default on `device`: the env override, else CUDA's own answer,
    else the CPU flags."""
    env = os.environ.get(ENV_OVERRIDE, "").strip()
    if env:
        if env not in ("0", "1"):
            raise InputError(ENV_OVERRIDE, f"expected 0 or 1, got {env!r}")
        return env == "1"
    if device == "cuda":
        import torch

        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    return cpu_has_native_bf16()


def default_compute_dtype(device: str = "cpu") -> str:
    """ "bf16" or "fp32": the `--dtype auto` of extraction."""
    return "bf16" if bf16_is_fast(device) else "fp32"
