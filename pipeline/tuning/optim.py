"""Optimiser pieces shared by the VLM trainings (the tiny pre-training and stage 1): pure functions.

Follows LAVIS (the official NavGPT-2 code base): AdamW with weight decay on weights only - a parameter with fewer
than 2 dimensions (norms) or named a bias gets none (`BaseTask.get_optimizer_params`); the
learning rate warms up linearly from `start_lr` and then follows a cosine to 0.
Deviation on purpose: LAVIS steps the cosine once per epoch (`LinearWarmupCosineLRScheduler`); we step it per
iteration, which is the same curve without the staircase.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch


def param_groups(named: Iterable[tuple[str, torch.nn.Parameter]], weight_decay: float) -> list[dict]:
    """Two AdamW groups: decayed weights and the rest (biases, norms, 1-d tensors)."""
    decay, no_decay = [], []
    for name, p in named:
        if not p.requires_grad:
            continue
        # LAVIS also matches "ln"/"bn" in names: those are norm parameters, all 1-d, so ndim covers them
        skip = p.ndim < 2 or "bias" in name
        (no_decay if skip else decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def warmup_cosine_lr(step: int, total_steps: int, lr: float, warmup_steps: int, start_lr: float = 1e-8) -> float:
    """Learning rate at optimiser step `step` (0-based): linear `start_lr` -> `lr` over `warmup_steps`, then a cosine
    from `lr` to 0 at `total_steps`."""
    if step < warmup_steps:
        return start_lr + (lr - start_lr) * step / max(warmup_steps, 1)
    span = max(total_steps - warmup_steps, 1)
    return 0.5 * lr * (1.0 + math.cos(math.pi * min(step - warmup_steps, span) / span))
