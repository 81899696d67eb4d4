"""Where torch computes: "cpu" or "cuda", and the one refusal of a CUDA device this machine lacks.

Shared by extraction (`ExtractConfig.device`), training (`TrainConfig.device`) and `evaluate --device`, so the
three refuse a missing GPU with the same line. Imports torch only when asked for a device.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from pipeline.common.errors import InputError

if TYPE_CHECKING:
    import torch

DEVICES = ("cpu", "cuda")
NO_CUDA = "is cuda, but torch sees no CUDA device here (a CPU build, or no GPU)"


def require_device(device: str, option: str = "--set device") -> torch.device:
    """`device` as a torch.device; an unknown name, or cuda where torch sees no CUDA device, is the one-line
    InputError naming `option` (exit 2 at the CLI)."""
    import torch

    if device not in DEVICES:
        raise InputError(option, f"expected one of {', '.join(DEVICES)}, got {device!r}")
    if device == "cuda" and not torch.cuda.is_available():
        raise InputError(option, NO_CUDA)
    return torch.device(device)
