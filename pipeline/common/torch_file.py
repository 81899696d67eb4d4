"""Reading a `torch.save` file of another code base, safely: `torch.load(weights_only=True)` or a one-line refusal."""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import torch

from pipeline.common.errors import InputError
from pipeline.common.jsonio import check_input_file


def _first_line(e: BaseException) -> str:
    return (str(e).strip().splitlines() or [""])[0][:160]


def load_torch_file(path: str | Path, expected: str) -> Any:
    """The object in a torch checkpoint file, on CPU, unpickled with `weights_only=True` (tensors, dicts, lists,
    numbers, strings): a pickle that needs code to run is refused, never run. A missing, truncated or non-torch
    file is an InputError (one line) naming `path`; `expected` says what it should have been."""
    path = check_input_file(path, expected)
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as e:
        text = str(e).split("WeightsUnpickler error:", 1)  # torch's reason follows this label
        detail = (text[1].strip().splitlines() or [""])[0] if len(text) == 2 else _first_line(e)
        if "Unsupported global" in str(e):  # the restricted unpickler met a callable: code it will not run
            raise InputError(path, f"refused: a pickle that needs code execution to load ({detail[:160]})") from None
        raise InputError(path, f"not a torch checkpoint (UnpicklingError: {detail[:160]})") from None
    except Exception as e:  # RuntimeError / EOFError / ValueError: truncated or not a torch zip
        raise InputError(path, f"not a torch checkpoint ({type(e).__name__}: {_first_line(e)})") from None
